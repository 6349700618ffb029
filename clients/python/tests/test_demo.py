"""The demo: RootSIFT on the bundled images, drawing, and (with the shipped weights) a full run."""
import pathlib

import cv2
import numpy as np
import pytest

from conftest import REPO, Server
from makegnn_client import MatchResult
from makegnn_client.demo import draw_matches, main, rootsift_features

DEMO = REPO / "clients" / "python" / "demo"
WEIGHTS = REPO / "weights" / "makegnn_rootsift.safetensors"


def test_rootsift_features_on_bundled_image():
    gray = cv2.imread(str(DEMO / "coffee.jpg"), cv2.IMREAD_GRAYSCALE)
    assert gray.shape == (400, 600)
    k, d, resp = rootsift_features(gray, max_keypoints=500)
    assert k.shape == (500, 2) and d.shape == (500, 128) and resp.shape == (500,)
    assert np.all(np.diff(resp) <= 0)  # strongest first
    np.testing.assert_allclose((d ** 2).sum(1), 1.0, rtol=1e-4)  # RootSIFT rows have unit L2 norm
    assert d.min() >= 0
    assert np.all((k >= 0) & (k <= [600, 400]))


def test_draw_matches_synthetic():
    a = np.zeros((100, 120, 3), np.uint8)
    b = np.zeros((80, 90), np.uint8)
    k0 = np.array([[10, 10], [50, 50], [100, 90]], np.float32)
    k1 = np.array([[20, 20], [60, 40]], np.float32)
    r = MatchResult("", np.array([1, -1, 0], np.int32), np.array([2, 0], np.int32),
                    np.array([0.9, 0, 0.3], np.float32), np.array([0.3, 0.9], np.float32),
                    np.ones(3, np.float32), np.ones(2, np.float32),
                    sampled=[(np.array([0, 2], np.uint32), np.array([0, 1], np.uint32))])
    img = draw_matches(a, b, k0, k1, r, "title")
    assert img.shape[1] == 120 + 10 + 90 and img.shape[0] > 100 and img.dtype == np.uint8
    assert img[34:134, :120].any()  # something drawn over the black image


@pytest.mark.skipif(not WEIGHTS.exists(), reason=f"{WEIGHTS} not present")
def test_demo_end_to_end(tmp_path):
    s = Server("--workers", "1", "--threads-per-worker", "1", weights=WEIGHTS)
    try:
        out = tmp_path / "m.png"
        assert main([str(DEMO / "coffee.jpg"), str(DEMO / "coffee_warped.jpg"), "--address", s.address,
                     "--out", str(out), "--max-keypoints", "512"]) == 0
        img = cv2.imread(str(out))
        assert img is not None and img.shape[1] == 600 + 10 + 600
    finally:
        s.stop()

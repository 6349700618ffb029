"""Fixtures shared by train/'s tests (``python -m pytest -q train``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


@pytest.fixture(scope="session")
def photos(tmp_path_factory):
    """One synthetic textured 'photo' (smoothed noise: plenty of SIFT extrema)."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (900, 1200, 3), dtype=np.uint8), (0, 0), 2.0)
    path = str(tmp_path_factory.mktemp("photos") / "texture.png")
    cv2.imwrite(path, img)
    return [path]

"""SIFT geometry (sizes, orientations) through the client, against a real `makegnn serve` on the
tiny fixture model with a rescorer in its metadata."""
import math

import numpy as np
import pytest

from conftest import REPO, Server, synthetic_pair
from makegnn_client import InvalidArgumentError, encode_image, keypoint_geometry
from makegnn_client.hloc import MaKeGNNMatcher

RESCORED = REPO / "tests" / "fixtures" / "tiny_makegnn_rescored.safetensors"


@pytest.fixture(scope="module")
def rescoring_server():
    s = Server("--workers", "1", "--threads-per-worker", "1", weights=RESCORED)
    yield s
    s.stop()


def geometry(n, extra, turn=0.4, seed=1):
    """Sizes and orientations of a synthetic pair: the true matches i <-> i turned by `turn` and
    grown by 1.5x, the distractors random."""
    rng = np.random.default_rng(seed)
    z0 = (4 + 4 * rng.random(n)).astype(np.float32)
    o0 = (2 * math.pi * rng.random(n)).astype(np.float32)
    z1 = np.concatenate([1.5 * z0, 4 + 4 * rng.random(extra)]).astype(np.float32)
    o1 = np.concatenate([np.mod(o0 + turn, 2 * math.pi), 2 * math.pi * rng.random(extra)]).astype(np.float32)
    return z0, o0, z1, o1


def test_rescoring_server_rescores_pairs_with_geometry(rescoring_server):
    from makegnn_client import Client

    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=64, extra=16)
    z0, o0, z1, o1 = geometry(64, 16)
    with Client(rescoring_server.address, timeout=20) as c:
        info = c.model_info()
        assert info.rescorer and 0 < info.default_rescored_threshold < 1
        plain = c.match(k0, d0, s0, k1, d1, s1)
        assert not plain.rescored
        r = c.match(k0, d0, s0, k1, d1, s1, sizes0=z0, orientations0=o0, sizes1=z1, orientations1=o1)
        assert r.rescored
        # every rescored match is one of the network's candidates, scored anew
        i = np.flatnonzero(r.matches0 >= 0)
        assert len(i) > 0 and not np.array_equal(r.scores0, plain.scores0)
        assert np.all(r.scores0[i] > info.default_rescored_threshold)
        off = c.match(k0, d0, s0, k1, d1, s1, sizes0=z0, orientations0=o0, sizes1=z1, orientations1=o1,
                      rescore=False)
        assert not off.rescored and np.array_equal(off.matches0, plain.matches0)
        # a match whose orientation disagrees with the pair's rotation loses probability
        bad = o1.copy()
        bad[:8] = np.mod(bad[:8] + 2.5, 2 * math.pi)
        worse = c.match(k0, d0, s0, k1, d1, s1, sizes0=z0, orientations0=o0, sizes1=z1, orientations1=bad,
                        threshold=0.0)
        fine = c.match(k0, d0, s0, k1, d1, s1, sizes0=z0, orientations0=o0, sizes1=z1, orientations1=o1,
                       threshold=0.0)
        assert worse.rescored and fine.rescored
        assert np.all(worse.scores0[:8] < fine.scores0[:8])
        # one-to-many: a reference without geometry is matched without rescoring
        results = c.match_one_to_many((k0, d0, s0, None, z0, o0), [(k1, d1, s1, None, z1, o1), (k1, d1, s1)])
        assert [x.rescored for x in results] == [True, False]
        assert np.array_equal(results[0].matches0, r.matches0)
        with pytest.raises(InvalidArgumentError, match="options.rescore"):
            c.match(k0, d0, s0, k1, d1, s1, rescore=True)
        with pytest.raises(InvalidArgumentError, match="image1.sizes"):
            z = z1.copy()
            z[2] = -1.0
            c.match(k0, d0, s0, k1, d1, s1, sizes0=z0, orientations0=o0, sizes1=z, orientations1=o1)


def test_hloc_matcher_sends_geometry(rescoring_server):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=64, extra=16)
    z0, o0, z1, o1 = geometry(64, 16)
    data = {"keypoints0": k0, "keypoints1": k1, "descriptors0": d0.T, "descriptors1": d1.T,
            "image_size0": np.array(s0), "image_size1": np.array(s1),
            "sizes0": z0, "orientations0": o0, "sizes1": z1, "orientations1": o1}
    m = MaKeGNNMatcher({"address": rescoring_server.address})
    off = MaKeGNNMatcher({"address": rescoring_server.address, "send_geometry": False})
    try:
        a, b = m(data), off(data)
    finally:
        m.close()
        off.close()
    assert not np.array_equal(a["matching_scores0"], b["matching_scores0"])


def test_encode_image_checks_geometry():
    k = np.zeros((3, 2), np.float32)
    d = np.zeros((3, 4), np.float32)
    img = encode_image(k, d, (10, 10), sizes=[1, 2, 3], orientations=[0, 1, 2])
    assert list(img.sizes) == [1, 2, 3] and list(img.orientations) == [0, 1, 2]
    with pytest.raises(ValueError, match="together"):
        encode_image(k, d, (10, 10), sizes=[1, 2, 3])
    with pytest.raises(ValueError, match="2 orientations for 3"):
        encode_image(k, d, (10, 10), sizes=[1, 2, 3], orientations=[0, 1])


def test_keypoint_geometry_conventions():
    cv2 = pytest.importorskip("cv2")
    kps = [cv2.KeyPoint(5.0, 6.0, 8.0, 90.0), cv2.KeyPoint(1.0, 2.0, 3.0, 0.0)]
    z, o = keypoint_geometry(kps)
    np.testing.assert_allclose(z, [8.0, 3.0])
    np.testing.assert_allclose(o, [math.pi / 2, 0.0], atol=1e-6)
    # COLMAP: (x, y, scale, orientation) and the affine shape of the same keypoints
    col = np.array([[5.0, 6.0, 4.0, math.pi / 2], [1.0, 2.0, 1.5, 0.0]])
    z4, o4 = keypoint_geometry(col, "colmap")
    a = np.array([[5.0, 6.0, 0.0, -4.0, 4.0, 0.0], [1.0, 2.0, 1.5, 0.0, 0.0, 1.5]])
    z6, o6 = keypoint_geometry(a, "colmap")
    np.testing.assert_allclose(z4, [8.0, 3.0])
    np.testing.assert_allclose(z6, [8.0, 3.0], rtol=1e-6)
    np.testing.assert_allclose(o6, o4, atol=1e-6)
    # an affine-adapted shape: COLMAP's scale is the mean of its column norms (2 and 6 here)
    t = 0.3
    aniso = np.array([[0.0, 0.0, 2 * math.cos(t), -6 * math.sin(t), 2 * math.sin(t), 6 * math.cos(t)]])
    za, oa = keypoint_geometry(aniso, "colmap")
    np.testing.assert_allclose(za, [8.0], rtol=1e-6)
    np.testing.assert_allclose(oa, [t], atol=1e-6)
    with pytest.raises(ValueError, match="no orientation"):
        keypoint_geometry([cv2.KeyPoint(1.0, 2.0, 3.0, -1.0)])

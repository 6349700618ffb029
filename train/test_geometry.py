"""geometry_consistency.py's local rotation and scale of a homography, and its angle helpers."""
import math

import numpy as np

import geometry_consistency as G


def test_local_similarity_of_a_similarity_is_its_rotation_and_scale():
    a, s = math.radians(30.0), 1.5
    H = np.array([[s * math.cos(a), -s * math.sin(a), 12.0],
                  [s * math.sin(a), s * math.cos(a), -7.0],
                  [0.0, 0.0, 1.0]])
    pts = np.array([[0.0, 0.0], [100.0, 50.0], [600.0, 400.0]], np.float32)
    rot, scale = G.local_similarity(H, pts)
    assert np.allclose(rot, a)
    assert np.allclose(scale, math.log2(s))


def test_local_similarity_matches_a_numerical_jacobian():
    H = np.array([[0.9, 0.2, 30.0], [-0.15, 1.1, 10.0], [2e-4, -3e-4, 1.0]])
    p = np.array([[320.0, 240.0]])

    def warp(q):
        v = H @ np.array([q[0], q[1], 1.0])
        return v[:2] / v[2]
    eps = 1e-4
    J = np.stack([(warp(p[0] + [eps, 0]) - warp(p[0] - [eps, 0])) / (2 * eps),
                  (warp(p[0] + [0, eps]) - warp(p[0] - [0, eps])) / (2 * eps)], 1)
    rot, scale = G.local_similarity(H, p)
    assert math.isclose(rot[0], math.atan2(J[1, 0] - J[0, 1], J[0, 0] + J[1, 1]), abs_tol=1e-6)
    assert math.isclose(scale[0], 0.5 * math.log2(abs(np.linalg.det(J))), abs_tol=1e-6)


def test_wrap_and_circular_median():
    assert np.allclose(G.wrap(np.array([3 * math.pi / 2, -3 * math.pi / 2, 0.5])),
                       [-math.pi / 2, math.pi / 2, 0.5])
    # angles clustered across the +-pi seam: the median is in the cluster, not near 0
    a = np.array([math.pi - 0.1, -math.pi + 0.05, math.pi - 0.02, 0.3])
    m = G.circular_median(a)
    assert abs(G.wrap(np.array([m - math.pi]))[0]) < 0.11

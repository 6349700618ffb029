"""geometry_consistency.py's local rotation and scale of a homography; rescore.py's angle
helpers, consistency features and rescorer."""
import json
import math

import numpy as np
import pytest

import geometry_consistency as G
import rescore as R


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
    assert np.allclose(R.wrap(np.array([3 * math.pi / 2, -3 * math.pi / 2, 0.5])),
                       [-math.pi / 2, math.pi / 2, 0.5])
    # angles clustered across the +-pi seam: the median is in the cluster, not near 0
    a = np.array([math.pi - 0.1, -math.pi + 0.05, math.pi - 0.02, 0.3])
    m = R.circular_median(a)
    assert abs(R.wrap(np.array([m - math.pi]))[0]) < 0.11


def test_consistency_features_measure_against_the_pairs_own_consensus():
    rng = np.random.default_rng(0)
    m = 40
    size0 = rng.uniform(2, 20, m)
    ori0 = rng.uniform(0, 2 * math.pi, m)
    # a pair turned by 170 degrees and scaled by 2: every match agrees, except the last one,
    # which is off by 90 degrees and by a factor 4 in size, and has a weak score
    size1, ori1 = 2 * size0, ori0 + math.radians(170)
    size1[-1] *= 4
    ori1[-1] += math.pi / 2
    score = np.full(m, 0.9)
    score[-1] = 0.3
    x = R.consistency_features(score, size0, size1, ori0, ori1)
    assert x.shape == (m, 5)
    assert np.allclose(x[:-1, 3:], 0, atol=1e-9)
    assert math.isclose(x[-1, 3], math.pi / 2, rel_tol=1e-9)
    assert math.isclose(x[-1, 4], 2.0, rel_tol=1e-9)
    assert np.allclose(x[:, 1], np.log2(size0)) and np.allclose(x[:, 2], np.log2(size1))
    assert math.isclose(x[0, 0], math.log(0.9 / 0.1), rel_tol=1e-9)


def test_rescorer_fits_round_trips_and_rescores_only_candidates():
    rng = np.random.default_rng(1)
    n = 2000
    x = rng.normal(size=(n, 5))
    correct = (x[:, 0] - 2 * x[:, 3] + rng.normal(scale=0.5, size=n)) > 0
    r = R.fit(x, correct, [0, 1, 2, 3, 4])
    assert r.w[0] > 0 and r.w[3] < 0 and abs(r.w[1]) < abs(r.w[3])
    again = R.Rescorer.loads(r.dumps())
    assert again == r and np.allclose(again(x), r(x))
    m0 = np.array([1, -1, 0, 2])
    s0 = np.array([0.9, 0.0, 0.1, 0.6], np.float32)
    f = {"kscale": np.array([4.0, 5.0, 6.0, 7.0]), "kori": np.array([0.1, 0.2, 0.3, 0.4])}
    p = R.rescore_pair(r, m0, s0, f, f)
    assert p[1] == 0 and p[2] == 0  # unmatched, and below rescore.FLOOR
    assert 0 < p[0] < 1 and 0 < p[3] < 1


def test_attach_writes_the_rescorer_and_keeps_the_tensors(tmp_path):
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    src, out, js = tmp_path / "w.safetensors", tmp_path / "r.safetensors", tmp_path / "r.json"
    tensors = {"a": torch.arange(6, dtype=torch.float16).reshape(2, 3), "b": torch.ones(4)}
    save_file(tensors, str(src), metadata={"format": "makegnn", "model_version": "v1"})
    r = R.Rescorer([0, 3], [0.0, 0.3], [1.0, 0.5], [1.5, -0.7], 0.2, threshold=0.3)
    js.write_text(r.dumps())
    R.attach(str(src), str(js), str(out), version="v1-rescored")
    with safe_open(str(out), "pt") as f:
        meta = f.metadata()
        assert meta["format"] == "makegnn" and meta["model_version"] == "v1-rescored"
        assert R.Rescorer.loads(meta["rescorer"]) == r
        for k, v in tensors.items():
            t = f.get_tensor(k)
            assert t.dtype == v.dtype and torch.equal(t, v)


def test_loads_refuses_features_that_do_not_name_the_columns():
    r = R.Rescorer([0, 3], [0.0, 0.3], [1.0, 0.5], [1.5, -0.7], 0.2, threshold=0.3)
    d = json.loads(r.dumps())
    assert d["features"] == ["logit", "orientation_error"]
    d["features"] = ["logit", "scale_error"]
    with pytest.raises(ValueError):
        R.Rescorer.loads(json.dumps(d))
    for cols in ([0, 5], [-1, 3], [0.0, 3], None):
        with pytest.raises(ValueError):
            R.Rescorer.loads(json.dumps(json.loads(r.dumps()) | {"cols": cols}))


def test_pose_threshold_grid_rule_and_write(tmp_path):
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    import pose_threshold as P

    assert P.grid("0.2:0.3:0.05") == [0.2, 0.25, 0.3] and P.grid("0.4,0.8") == [0.4, 0.8]
    good, bad = {"err": 0.5, "err_magsac": 0.5}, {"err": 2.5, "err_magsac": 2.5}
    table = {0.2: [bad, bad], 0.4: [good, bad], 0.6: [good, bad], 0.8: [bad, good]}
    assert P.choose(table) == 0.4  # the best mean AUC, ties to the lower threshold
    src, out = tmp_path / "w.safetensors", tmp_path / "o.safetensors"
    r = R.Rescorer([0, 3], [0.0, 0.3], [1.0, 0.5], [1.5, -0.7], 0.2, threshold=0.3)
    tensors = {"a": torch.arange(6, dtype=torch.float16)}
    save_file(tensors, str(src), metadata={"match_threshold": "0.38", "rescorer": r.dumps()})
    P.write(str(src), str(out), 0.45, 0.8, "v2")
    with safe_open(str(out), "pt") as f:
        meta = f.metadata()
        assert torch.equal(f.get_tensor("a"), tensors["a"])
    assert meta["match_threshold"] == "0.45" and meta["model_version"] == "v2"
    assert R.Rescorer.loads(meta["rescorer"]) == R.Rescorer(
        [0, 3], [0.0, 0.3], [1.0, 0.5], [1.5, -0.7], 0.2, threshold=0.8)

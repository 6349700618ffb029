"""Tests of eval.py's operating points (run by .ci/run: ``python -m pytest -q train``)."""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import eval as E  # noqa: E402


def test_recall_at_precision_interpolates_between_grid_points():
    prec = np.array([0.8, 0.85, 0.95, 0.97])
    rec = np.array([0.5, 0.45, 0.35, 0.30])
    # 0.9 lies half way between 0.85 and 0.95: recall half way between 0.45 and 0.35
    assert abs(E.recall_at_precision(prec, rec, 0.9) - 0.40) < 1e-12
    assert E.recall_at_precision(prec, rec, 0.8) == 0.5
    assert np.isnan(E.recall_at_precision(prec, rec, 0.99))


def test_precision_at_recall_interpolates_between_grid_points():
    prec = np.array([0.8, 0.85, 0.95, 0.97])
    rec = np.array([0.5, 0.45, 0.35, 0.30])
    assert abs(E.precision_at_recall(prec, rec, 0.40) - 0.90) < 1e-12
    assert E.precision_at_recall(prec, rec, 0.30) == 0.97
    assert E.precision_at_recall(prec, rec, 0.10) == 0.97
    assert np.isnan(E.precision_at_recall(prec, rec, 0.6))


def _pair(n: int = 40) -> dict:
    """An identity homography: keypoint i of image 0 is keypoint i of image 1."""
    rng = np.random.default_rng(0)
    k = (rng.random((n, 2)) * [600, 440] + 20).astype(np.float32)
    f = {"kpts": k, "size": (640, 480)}
    return {"f0": f, "f1": dict(f), "H": np.eye(3)}


def test_threshold_counts_matches_homography_metrics_at_every_threshold():
    pair = _pair()
    n = len(pair["f0"]["kpts"])
    rng = np.random.default_rng(1)
    m0 = np.arange(n)
    wrong = rng.random(n) < 0.3  # a shifted partner: wrong (the points are far apart)
    m0[wrong] = (np.nonzero(wrong)[0] + 1) % n
    m0[rng.random(n) < 0.1] = -1
    s0 = np.where(m0 >= 0, rng.random(n), 0.0).astype(np.float32)
    prec, rec = E.threshold_counts(pair, m0, s0)
    assert prec.shape == rec.shape == E.CURVE_GRID.shape
    for k in (0, 25, 50, 90):
        t = E.CURVE_GRID[k]
        kept = np.where(s0 > t, m0, -1)
        ok = kept >= 0
        want_p = (kept[ok] == np.nonzero(ok)[0]).mean() if ok.any() else 0.0
        want_r = (kept == np.arange(n)).sum() / n
        assert abs(prec[k] - want_p) < 1e-12
        assert abs(rec[k] - want_r) < 1e-12
    assert np.all(np.diff(rec) <= 0)


def _res(prec_a, rec_a, base_rec):
    n = len(base_rec)
    rows = [{"precision": 0.0, "err": 1.0, "err_magsac": 1.0} for _ in range(n)]
    return {
        ("h", E.RATIO_BASELINE): {"rows": [{"recall": r} for r in base_rec], "kind": "H",
                                  "scored": False},
        ("h", "a"): {"rows": rows, "kind": "H", "scored": True, "file": True,
                     "curve": (prec_a, rec_a)},
    }


def test_operating_points_and_model_deltas():
    n, g = 20, len(E.CURVE_GRID)
    # every pair: precision rises 0.8 -> 1.0 and recall falls 0.6 -> 0.2 with the threshold
    prec = np.tile(np.linspace(0.8, 1.0, g), (n, 1))
    rec = np.tile(np.linspace(0.6, 0.2, g), (n, 1))
    res = _res(prec, rec, np.full(n, 0.3))
    table = E.operating_points(res)
    # precision 0.9 is reached half way along: recall 0.4, 10 points above the ratio test's 0.3
    assert "| h | a | 20 | 40.0 [40.0, 40.0] | +10.0 [+10.0, +10.0] P(>0) 1.00 |" in table
    res[("h", "b")] = dict(res[("h", "a")], curve=(prec, rec - 0.05))
    deltas = E.model_deltas(res)
    assert "| h | b | a | 20 | -5.0 [-5.0, -5.0] P(>0) 0.00 |" in deltas


def test_holdout_clean_is_the_same_warps_with_the_training_noise(photos, monkeypatch, tmp_path):
    """--holdout-clean: the held-out warps' geometry with the training pairs' noise, cached apart
    from the full-noise set so neither is read for the other."""
    monkeypatch.setattr(E.D, "holdout_photos", lambda: photos)
    monkeypatch.setattr(E.D, "PAIRS_DIR", str(tmp_path / "pairs"))
    full = E.holdout_set(3, 96, seed=7)
    clean = E.holdout_set(3, 96, seed=7, clean=True)
    assert sorted(os.listdir(tmp_path / "pairs")) == ["eval_holdout_n96_s7_c3.pt",
                                                      "eval_holdout_n96_s7_c3_clean.pt"]
    differ = 0
    for i, (f, c) in enumerate(zip(full, clean)):
        assert f["name"] == c["name"] and np.array_equal(f["H"], c["H"])
        want = E.D.make_pair(photos, i, 7, 96, pad=False, clean=True)
        assert np.array_equal(c["f0"]["desc"], want["desc0"])
        assert np.array_equal(c["f1"]["kpts"], want["kpts1"])
        differ += not np.array_equal(f["f1"]["desc"], c["f1"]["desc"])
    assert differ >= 1  # the two noises give other features
    # a second call reads each set back from its own cache file: it makes no pair
    def no_pairs(*args, **kwargs):
        raise AssertionError("holdout_set made a pair instead of reading its cache")

    monkeypatch.setattr(E.D, "make_pair", no_pairs)
    again = E.holdout_set(3, 96, seed=7, clean=True)
    assert all(np.array_equal(a["f1"]["desc"], c["f1"]["desc"]) for a, c in zip(again, clean))


def test_rescored_matcher_reuses_the_files_forward_and_keeps_its_threshold():
    import rescore as R
    calls = []

    def base(f0, f1):
        calls.append(1)
        return np.array([1, -1, 0]), np.array([0.9, 0.0, 0.1], np.float32)
    memo = E.memoised(E.Matcher(base, scored=True))
    r = R.Rescorer(cols=[0], mu=[0.0], sd=[1.0], w=[1.0], b=0.0, threshold=0.3)
    resc = E.rescored_matcher(memo, r, r.threshold)
    f = {"kpts": np.zeros((3, 2), np.float32), "kscale": np.array([4.0, 5.0, 6.0]),
         "kori": np.zeros(3)}
    m0, s0 = memo(f, f)
    m1, p = resc(f, f)
    assert len(calls) == 1  # the rescored variant answered from the file's forward pass
    assert resc.threshold == 0.3 and resc.scored
    # match 0 (score 0.9) is rescored to sigmoid(logit 0.9) = 0.9; match 2 is below the floor
    assert m1.tolist() == [1, -1, -1]
    assert abs(p[0] - 0.9) < 1e-6 and p[2] == 0

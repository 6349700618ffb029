"""Evaluate MaKeGNN weights against NN + ratio test and mutual NN on the same RootSIFT features.

    python train/eval.py --weights train/runs/makegnn/latest.safetensors \
        --md train/runs/makegnn/eval.md --plot train/runs/makegnn/eval.png

Sets (reported separately): (a) ``holdout``: random-homography warps of the held-out photos
(data.HOLDOUT, fixed seed, --holdout-pairs pairs, 1024 keypoints, no padding); (b) ``graf``:
Oxford graffiti 1 -> 3 (H1to3p.xml); (c) ``tum``: the 58 TUM fr3 office pairs with poses.
Metrics as in SuperGlue's evaluation: precision (homography: reprojection error < 3 px; pose:
symmetric epipolar distance < 5e-4 in normalised coordinates), recall of the GT matches
(homography sets), matching score = correct matches / keypoints of image 0, homography AUC of the
mean corner error at 1/3/5/10 px (cv2.findHomography, 3 px, RANSAC and USAC-MAGSAC, OpenCV RNG
seeded 0 per call), pose AUC of max(angle error R, angle error t) at 5/10/20 degrees (essential
matrix, RANSAC and USAC-MAGSAC, 1 px / mean focal, conf 0.99999). Models are also reported at the
--sweep match thresholds, and every model minus every baseline with a 95% paired-bootstrap
interval over pairs (``paired_deltas``); on homography sets each model's recall at precision
90 and precision at the ratio test's recall, read off a threshold grid (``operating_points``);
with several ``--weights``, each file minus each earlier one (``model_deltas``).
``--ransac-full`` adds a RANSAC that runs all its iterations (``RANSAC_FULL``: the adaptive stop
gives a matcher with few outliers few hypotheses).
``--weights`` takes safetensors files or training checkpoints, optionally as LABEL=PATH, repeated.
"""

from __future__ import annotations

import argparse
from collections import Counter
import os
import sys
import time

import cv2
import numpy as np
import torch

torch.set_num_threads(1)
cv2.setNumThreads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data as D  # noqa: E402
import rescore as R  # noqa: E402
from export import default_threshold, file_metadata, load_model  # noqa: E402
from model import DEFAULT_THRESHOLD, Config, MaKeGNN  # noqa: E402

DEV = os.path.join(D.DATA_ROOT, "dev")
# every AUC is reported per estimator: result key -> OpenCV method
ESTIMATORS = [("err", "RANSAC", cv2.RANSAC, None), ("err_magsac", "USAC-MAGSAC", cv2.USAC_MAGSAC, None)]
# --ransac-full: RANSAC that runs all its iterations. At the evaluation's confidence (0.9999
# homographies, 0.99999 poses) RANSAC stops after about log(1e-4) / log(1 - w^s) samples for an
# inlier share w, so a matcher with few outliers is estimated from a few dozen hypotheses and a
# matcher with many from hundreds: this estimator tells the matches apart from that stopping rule.
RANSAC_FULL = ("err_ransac_full", "RANSAC, all iterations", cv2.RANSAC, 1.0 - 1e-15)
# bands (px, symmetric reprojection error) the wrong matches of a homography set are counted in:
# near misses (3-10 px) pass a 3 px RANSAC as inliers more easily than far outliers
WRONG_BANDS = [D.MATCH_PX, 5.0, 10.0, 30.0, np.inf]


# ----------------------------------------------------------------------------- models / matchers

def load_any(path: str) -> MaKeGNN:
    if path.endswith(".safetensors"):
        return load_model(path)
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = MaKeGNN(Config(**ck["config"]))
    model.load_state_dict(ck["model"])
    return model.eval()


class Matcher:
    """A matching method: ``fn(f0, f1) -> (matches0, scores0)``. ``scored`` methods (the models)
    return a score per match, so they can be re-thresholded (``--sweep``); the baselines return
    ``None`` scores and are reported as they are."""

    def __init__(self, fn, scored: bool):
        self.fn, self.scored = fn, scored

    def __call__(self, f0, f1):
        return self.fn(f0, f1)


def model_matcher(model: MaKeGNN, ratio: float, threshold: float, prune: float = 0.0,
                  exit_confidence: float = 0.0) -> Matcher:
    def match(f0, f1):
        if len(f0["kpts"]) == 0 or len(f1["kpts"]) == 0:
            return np.full(len(f0["kpts"]), -1), np.zeros(len(f0["kpts"]), np.float32)
        d = {"kpts0": torch.from_numpy(f0["kpts"])[None], "kpts1": torch.from_numpy(f1["kpts"])[None],
             "desc0": torch.from_numpy(f0["desc"])[None], "desc1": torch.from_numpy(f1["desc"])[None],
             "scores0": torch.from_numpy(f0["scores"])[None],
             "scores1": torch.from_numpy(f1["scores"])[None],
             "size0": torch.tensor([f0["size"]], dtype=torch.float32),
             "size1": torch.tensor([f1["size"]], dtype=torch.float32)}
        for i, f in enumerate((f0, f1)):  # SIFT sizes and orientations, where the set has them
            for key in ("kscale", "kori"):
                if key in f:
                    d[f"{key}{i}"] = torch.from_numpy(np.asarray(f[key], np.float32))[None]
        with torch.no_grad():
            out = model(d, ratio=ratio, threshold=threshold, prune=prune,
                        exit_confidence=exit_confidence)
            layers_run.append(out.get("layers_run", len(model.bcas)))
        return out["matches0"][0].numpy(), out["mscores0"][0].numpy()
    layers_run: list[int] = []
    m = Matcher(match, scored=True)
    m.layers_run = layers_run
    return m


def memoised(m: Matcher) -> Matcher:
    """``m`` answering a pair it has seen (the same feature dicts) from memory, so that a
    rescored variant reuses its forward passes."""
    cache: dict = {}

    def match(f0, f1):
        key = (id(f0), id(f1))
        if key not in cache:
            cache[key] = (f0, f1, m(f0, f1))  # the dicts kept alive, so their ids stay theirs
        return cache[key][2]
    out = Matcher(match, m.scored)
    out.__dict__.update({k: v for k, v in m.__dict__.items() if k not in ("fn", "scored")})
    return out


def rescored_matcher(base: Matcher, rescorer, threshold: float) -> Matcher:
    """``base``'s mutual matches above ``rescore.FLOOR``, scored by ``rescorer``
    (``rescore.Rescorer``: geometric consistency from the features' SIFT sizes and
    orientations), kept above ``threshold`` (the rescorer's own, ``Matcher.threshold``)."""
    def match(f0, f1):
        m0, s0 = base(f0, f1)
        p = R.rescore_pair(rescorer, m0, s0, f0, f1)
        return np.where(p > 0, m0, -1), p
    out = Matcher(match, scored=True)
    out.threshold = threshold
    return out


def served_matcher(client, geometry: bool = True) -> Matcher:
    """A running `makegnn serve` (``makegnn_client.Client``) as a method: the features' SIFT
    sizes and orientations are sent (unless ``geometry`` is false), so a file with a rescorer is
    rescored as served. Every mutual candidate comes back with its score (request threshold 0),
    re-thresholded per table at the server's default (``Matcher.threshold``: the rescored one
    when the file has a rescorer and geometry is sent)."""
    info = client.model_info()

    def match(f0, f1):
        geometry = {}
        if send and "kscale" in f0 and "kscale" in f1:
            geometry = dict(sizes0=f0["kscale"], orientations0=f0["kori"],
                            sizes1=f1["kscale"], orientations1=f1["kori"])
        r = client.match(f0["kpts"], f0["desc"], f0["size"], f1["kpts"], f1["desc"], f1["size"],
                         threshold=0.0, **geometry)
        out.rescored.append(r.rescored)
        return r.matches0.astype(np.int64), r.scores0
    send = geometry
    out = Matcher(match, scored=True)
    out.threshold = (info.default_rescored_threshold if info.rescorer and send
                     else info.default_threshold)
    out.info, out.rescored = info, []
    return out


def nn_match(desc0: np.ndarray, desc1: np.ndarray, ratio: float | None,
             mutual: bool) -> np.ndarray:
    """Nearest neighbour of each row of desc0 in desc1 (unit RootSIFT rows, len(desc1) >= 2),
    kept if it passes the ratio test and / or is mutual; -1 otherwise."""
    sim = desc0 @ desc1.T  # unit vectors: dist^2 = 2 - 2 sim
    dist = np.sqrt(np.maximum(2 - 2 * sim, 0))
    part = np.argpartition(dist, 1, axis=1)[:, :2]
    d2 = np.take_along_axis(dist, part, 1)
    o = np.argsort(d2, 1)
    nn = np.take_along_axis(part, o[:, :1], 1)[:, 0]
    d_sorted = np.take_along_axis(d2, o, 1)
    ok = np.ones(len(nn), bool)
    if ratio is not None:
        ok &= d_sorted[:, 0] < ratio * d_sorted[:, 1]
    if mutual:
        nn1 = dist.argmin(0)
        ok &= nn1[nn] == np.arange(len(nn))
    return np.where(ok, nn, -1)


def nn_matcher(ratio: float | None, mutual: bool) -> Matcher:
    def match(f0, f1):
        if len(f0["kpts"]) == 0 or len(f1["kpts"]) < 2:
            return np.full(len(f0["kpts"]), -1), None
        return nn_match(f0["desc"], f1["desc"], ratio, mutual), None
    return Matcher(match, scored=False)


# ----------------------------------------------------------------------------- data

def feats(gray: np.ndarray, n: int) -> dict:
    k, d, r, z, o = D.extract_full(gray, n)
    s = r / max(float(r.max()), 1e-12) if len(r) else r
    return {"kpts": k, "desc": d, "scores": s.astype(np.float32),
            "size": (gray.shape[1], gray.shape[0]), "kscale": z, "kori": o}


def holdout_set(count: int, n: int, seed: int = 100, clean: bool = False) -> list[dict]:
    """The held-out warps: full-strength photometric noise, or with ``clean`` the training
    pairs' milder noise (the same geometry and other augmentations; a diagnostic set)."""
    cache = f"{D.PAIRS_DIR}/eval_holdout_n{n}_s{seed}_c{count}{'_clean' if clean else ''}.pt"
    if os.path.exists(cache):
        out = torch.load(cache, weights_only=False)
        if all("kscale" in p["f0"] for p in out):  # a cache from before sizes were kept: remake
            return out
    photos = D.holdout_photos()
    out = []
    for i in range(count):
        p = D.make_pair(photos, i, seed, n, pad=False, clean=clean)
        out.append({f"f{j}": {"kpts": p[f"kpts{j}"], "desc": p[f"desc{j}"],
                              "scores": p[f"scores{j}"], "size": (D.WIDTH, D.HEIGHT),
                              "kscale": p[f"kscale{j}"], "kori": p[f"kori{j}"]} for j in (0, 1)}
                   | {"H": p["H"], "name": f"{p['photo']}#{i}"})
    os.makedirs(os.path.dirname(cache), exist_ok=True)
    torch.save(out, cache)
    return out


def graf_set(n: int) -> list[dict]:
    fs = cv2.FileStorage(os.path.join(DEV, "graf", "H1to3p.xml"), cv2.FILE_STORAGE_READ)
    H = fs.getNode("H13").mat().astype(np.float64)
    g0 = cv2.imread(os.path.join(DEV, "graf", "graf1.png"), cv2.IMREAD_GRAYSCALE)
    g1 = cv2.imread(os.path.join(DEV, "graf", "graf3.png"), cv2.IMREAD_GRAYSCALE)
    return [{"f0": feats(g0, n), "f1": feats(g1, n), "H": H, "name": "graf1-3"}]


def tum_set(n: int) -> list[dict]:
    root = os.path.join(DEV, "tum_fr3_office")
    out, cache = [], {}
    for line in open(os.path.join(root, "pairs_with_pseudo_gt_colmap_sift.txt")):
        t = line.split()
        if len(t) < 38:
            continue
        vals = np.array(t[4:], np.float64)
        K0, K1, T = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:34].reshape(4, 4)
        for name in t[:2]:
            if name not in cache:
                cache[name] = feats(cv2.imread(os.path.join(root, name), cv2.IMREAD_GRAYSCALE), n)
        out.append({"f0": cache[t[0]], "f1": cache[t[1]], "K0": K0, "K1": K1, "T": T,
                    "name": f"{t[0]} {t[1]}"})
    return out


# ----------------------------------------------------------------------------- metrics

def auc(errors, thresholds):
    errors = np.sort(np.asarray(errors, np.float64))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    res = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        res.append(np.trapezoid(r, x=e) / t)
    return res


def match_errors(k0: np.ndarray, k1: np.ndarray, H: np.ndarray,
                 m0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The matches of ``m0`` (-1: none) as indices (i, j) and their symmetric reprojection error
    under H (px): max(|H k0_i - k1_j|, |H^-1 k1_j - k0_i|). A match is correct below MATCH_PX."""
    i = np.nonzero(m0 >= 0)[0]
    j = m0[i]
    if not len(i):
        return i, j, np.zeros(0)
    p0, p1 = k0[i].astype(np.float64), k1[j].astype(np.float64)
    a, _ = D.warp_points(H, p0)
    b, _ = D.warp_points(np.linalg.inv(H), p1)
    return i, j, np.maximum(np.linalg.norm(a - p1, axis=1), np.linalg.norm(b - p0, axis=1))


def gt_matches(pair: dict) -> np.ndarray:
    """A homography pair's ground-truth matches of image 0 (``data.ground_truth`` over every
    keypoint), computed once per pair dict and kept in it as ``gt0``: every metric of every method
    and threshold reads the same array."""
    if "gt0" not in pair:
        k0, k1 = pair["f0"]["kpts"], pair["f1"]["kpts"]
        pair["gt0"] = D.ground_truth(k0, k1, pair["H"], pair["f1"]["size"], pair["f0"]["size"],
                                     np.ones(len(k0), bool), np.ones(len(k1), bool))[0]
    return pair["gt0"]


def mean_auc(rows: list[dict]) -> float:
    """The mean of the RANSAC and USAC-MAGSAC AUC@3px of homography rows (``homography_metrics``
    output): the figure pose thresholds are calibrated on."""
    return float(np.mean([auc([r[k] for r in rows], [3.0])[0] for k in ("err", "err_magsac")]))


def auc_difference(a: list[dict], b: list[dict], key: str, boot: np.ndarray) -> str:
    """AUC@3px of the corner errors ``key`` of rows ``a`` minus rows ``b`` (paired by pair), with
    the 95% interval over the resampled pair indices ``boot``."""
    ea, eb = np.array([r[key] for r in a]), np.array([r[key] for r in b])
    est = auc(ea, [3.0])[0] - auc(eb, [3.0])[0]
    bs = np.array([auc(ea[ix], [3.0])[0] - auc(eb[ix], [3.0])[0] for ix in boot])
    return _interval(est, bs, signed=True)


def homography_metrics(pair: dict, m0: np.ndarray) -> dict:
    k0, k1, H = pair["f0"]["kpts"], pair["f1"]["kpts"], pair["H"]
    i, j, err = match_errors(k0, k1, H, m0)
    p0, p1 = k0[i].astype(np.float64), k1[j].astype(np.float64)
    correct = err < D.MATCH_PX
    wrong_bands = np.histogram(err[~correct], WRONG_BANDS)[0]
    gt0 = gt_matches(pair)
    n_gt = int((gt0 >= 0).sum())
    recall = float(((m0 == gt0) & (gt0 >= 0)).sum()) / max(1, n_gt)
    w, h = pair["f0"]["size"]
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    errs = {}
    for key, _, method, conf in ESTIMATORS:
        cerr = np.inf
        if len(i) >= 4:
            cv2.setRNGSeed(0)
            Hest, _ = cv2.findHomography(p0, p1, method, 3.0, maxIters=10000,
                                         confidence=conf or 0.9999)
            if Hest is not None:
                a, _ = D.warp_points(Hest, corners)
                b, _ = D.warp_points(H, corners)
                cerr = float(np.linalg.norm(a - b, axis=1).mean())
        errs[key] = cerr
    return {"matches": len(i), "precision": float(correct.mean()) if len(i) else 0.0,
            "recall": recall, "ms": float(correct.sum()) / max(1, len(k0)),
            "correct": int(correct.sum()), "wrong_bands": wrong_bands, "n_gt": n_gt,
            "found": np.nonzero((m0 == gt0) & (gt0 >= 0))[0], **errs}


def to_norm(p, K):
    return (p - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def epipolar_error(n0, n1, T):
    t, R = T[:3, 3], T[:3, :3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    x0 = np.c_[n0, np.ones(len(n0))]
    x1 = np.c_[n1, np.ones(len(n1))]
    Ep0 = x0 @ E.T
    p1Ep0 = np.sum(x1 * Ep0, -1)
    Etp1 = x1 @ E
    d = p1Ep0 ** 2 * (1.0 / (Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2) + 1.0 / (Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2))
    return d


def angle_error_mat(R1, R2):
    c = np.clip((np.trace(R1.T @ R2) - 1) / 2, -1.0, 1.0)
    return np.rad2deg(np.abs(np.arccos(c)))


def angle_error_vec(v1, v2):
    n = np.linalg.norm(v1) * np.linalg.norm(v2)
    return np.rad2deg(np.arccos(np.clip(np.dot(v1, v2) / n, -1.0, 1.0)))


def estimate_pose(n0, n1, K0, K1, thresh=1.0, conf=0.99999, method=cv2.RANSAC):
    if len(n0) < 5:
        return None
    f = np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        cv2.setRNGSeed(0)
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thresh / f, prob=conf,
                                       method=method)
    except cv2.error:  # degenerate sample (e.g. all matches on a line)
        return None
    if E is None:
        return None
    best, ret = 0, None
    for _E in np.split(E, len(E) / 3):
        nin, R, t, _ = cv2.recoverPose(_E, n0, n1, np.eye(3), 1e9, mask=mask)
        if nin > best:
            best, ret = nin, (R, t[:, 0])
    return ret


def pose_metrics(pair: dict, m0: np.ndarray) -> dict:
    k0, k1 = pair["f0"]["kpts"], pair["f1"]["kpts"]
    i = np.nonzero(m0 >= 0)[0]
    n0 = to_norm(k0[i].astype(np.float64), pair["K0"])
    n1 = to_norm(k1[m0[i]].astype(np.float64), pair["K1"])
    T = pair["T"]
    correct = epipolar_error(n0, n1, T) < 5e-4 if len(i) else np.zeros(0, bool)
    errs = {}
    for key, _, method, conf in ESTIMATORS:
        ret = estimate_pose(n0, n1, pair["K0"], pair["K1"], method=method,
                            conf=conf or 0.99999)
        err = np.inf
        if ret is not None:
            R, t = ret
            et = angle_error_vec(t, T[:3, 3])
            et = min(et, 180 - et)
            err = max(angle_error_mat(R, T[:3, :3]), et)
        errs[key] = err
    return {"matches": len(i), "precision": float(correct.mean()) if len(i) else 0.0,
            "recall": float("nan"), "ms": float(correct.sum()) / max(1, len(k0)), **errs}


# ----------------------------------------------------------------------------- operating points

# thresholds at which the operating-point curves are read (match scores are in (0, 1)); the
# models run at a match threshold of 0, so every threshold of the grid comes from one pass
CURVE_GRID = np.round(np.arange(0.0, 1.0, 0.01), 2)
TARGET_PRECISION = 0.9
RATIO_BASELINE = "NN + ratio 0.8"


def threshold_counts(pair: dict, m0: np.ndarray, s0: np.ndarray) -> tuple[np.ndarray, ...]:
    """A homography pair's precision and recall (as ``homography_metrics`` defines them) of the
    matches whose score exceeds t, for every t of CURVE_GRID."""
    k0, k1, H = pair["f0"]["kpts"], pair["f1"]["kpts"], pair["H"]
    i, j, err = match_errors(k0, k1, H, m0)
    gt0 = gt_matches(pair)
    passed = s0[i][None, :] > CURVE_GRID[:, None]
    matches = passed.sum(1)
    correct = (passed & (err < D.MATCH_PX)[None, :]).sum(1)
    found = (passed & (gt0[i] == j)[None, :]).sum(1)
    prec = np.where(matches > 0, correct / np.maximum(matches, 1), 0.0)
    return prec, found / max(1, int((gt0 >= 0).sum()))


def recall_at_precision(prec: np.ndarray, rec: np.ndarray, target: float) -> float:
    """On mean curves over CURVE_GRID (rising threshold): the recall where the precision first
    reaches ``target``, linear between grid points; nan if it never does."""
    ok = prec >= target
    if not ok.any():
        return float("nan")
    k = int(np.argmax(ok))
    if k == 0:
        return float(rec[0])
    w = (target - prec[k - 1]) / (prec[k] - prec[k - 1])
    return float(rec[k - 1] + w * (rec[k] - rec[k - 1]))


def precision_at_recall(prec: np.ndarray, rec: np.ndarray, target: float) -> float:
    """On mean curves over CURVE_GRID: the precision where the recall (falling as the threshold
    rises) comes down to ``target``, linear between grid points; nan if it is below it at t=0."""
    ok = rec >= target
    if not ok.any():
        return float("nan")
    k = int(np.nonzero(ok)[0][-1])
    if k == len(rec) - 1 or rec[k] == rec[k + 1]:
        return float(prec[k])
    w = (rec[k] - target) / (rec[k] - rec[k + 1])
    return float(prec[k] + w * (prec[k + 1] - prec[k]))


def _interval(est: float, boot: np.ndarray, signed: bool = False) -> str:
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    f = "+.1f" if signed else ".1f"
    cell = f"{100 * est:{f}} [{100 * lo:{f}}, {100 * hi:{f}}]"
    return cell + (f" P(>0) {np.mean(boot > 0):.2f}" if signed else "")


def operating_points(res, resamples: int = 2000, seed: int = 0) -> str:
    """Homography sets: each model's recall at precision 90 and its precision at the ratio
    test's recall (read off the threshold grid, so they do not depend on one match threshold),
    its recall at precision 90 minus the ratio test's recall (above zero: precision >= 90 at a
    recall above the ratio test's), each with a 95% paired-bootstrap interval over pairs."""
    rng = np.random.default_rng(seed)
    lines = ["| set | model | pairs | recall at precision 90 | minus the ratio test's recall | "
             "precision at the ratio test's recall |", "|---|---|---|---|---|---|"]
    for (s, m), r in res.items():
        if "curve" not in r or (s, RATIO_BASELINE) not in res or len(r["rows"]) < 10:
            continue
        prec, rec = r["curve"]
        base = np.array([x["recall"] for x in res[(s, RATIO_BASELINE)]["rows"]])
        n = len(base)
        idx = rng.integers(0, n, (resamples, n))

        def point(sel):
            p, c, b = prec[sel].mean(0), rec[sel].mean(0), base[sel].mean()
            r90 = recall_at_precision(p, c, TARGET_PRECISION)
            return r90, r90 - b, precision_at_recall(p, c, b)
        est = point(slice(None))
        boot = np.array([point(i) for i in idx])
        lines.append(f"| {s} | {m} | {n} | {_interval(est[0], boot[:, 0])} | "
                     f"{_interval(est[1], boot[:, 1], signed=True)} | "
                     f"{_interval(est[2], boot[:, 2])} |")
    return "\n".join(lines)


def model_deltas(res, resamples: int = 2000, seed: int = 0) -> str:
    """Every weights file minus every one listed before it, on the same pairs, with 95%
    paired-bootstrap intervals: precision and each estimator's AUC at the match threshold (as
    ``paired_deltas``) and, on homography sets, recall at precision 90 and precision at the
    ratio test's recall (``operating_points``)."""
    rng = np.random.default_rng(seed)
    lines = ["| set | model | minus | pairs | recall at precision 90 | precision at the ratio "
             "test's recall | precision | " + "".join(f"AUC {label} | "
                                                      for _, label, _, _ in ESTIMATORS),
             "|---|---|---|---|---|---|---|" + "---|" * len(ESTIMATORS)]
    for s in dict.fromkeys(s for s, _ in res):
        models = [m for (s2, m), r in res.items() if s2 == s and r.get("file")]
        for a_i, a in enumerate(models):
            for b in models[:a_i]:
                ra, rb = res[(s, a)], res[(s, b)]
                n = len(ra["rows"])
                if n < 10:
                    continue
                idx = rng.integers(0, n, (resamples, n))
                th = [3] if ra["kind"] == "H" else [10]
                ops = ["-", "-"]
                if "curve" in ra and (s, RATIO_BASELINE) in res:
                    base = np.array([x["recall"] for x in res[(s, RATIO_BASELINE)]["rows"]])

                    def diff(sel):
                        pa, ca = ra["curve"][0][sel].mean(0), ra["curve"][1][sel].mean(0)
                        pb, cb = rb["curve"][0][sel].mean(0), rb["curve"][1][sel].mean(0)
                        t = base[sel].mean()
                        return (recall_at_precision(pa, ca, TARGET_PRECISION)
                                - recall_at_precision(pb, cb, TARGET_PRECISION),
                                precision_at_recall(pa, ca, t) - precision_at_recall(pb, cb, t))
                    est = diff(slice(None))
                    boot = np.array([diff(i) for i in idx])
                    ops = [_interval(est[k], boot[:, k], signed=True) for k in range(2)]
                lines.append(f"| {s} | {a} | {b} | {n} | " + " | ".join(
                    ops + _delta_cells(ra, rb, idx, th)) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main

def run(sets, methods, threshold: float, sweep: list[float]):
    """Metrics per (set, method) at the match threshold; for the models also at every sweep
    threshold, from the same forward pass (a match survives threshold t iff its score > t: the
    mutual check does not depend on t), as (set, "method @ t")."""
    res, swept = {}, {}
    for sname, (pairs, kind) in sets.items():
        metrics = homography_metrics if kind == "H" else pose_metrics
        for mname, fn in methods.items():
            t = time.time()
            outs = [fn(p["f0"], p["f1"]) for p in pairs]
            dt = (time.time() - t) / len(pairs)

            def at(th):  # the matches whose score passes th (all of them for the baselines)
                return {"rows": [metrics(p, np.where(s0 > th, m0, -1) if fn.scored else m0)
                                 for p, (m0, s0) in zip(pairs, outs)],
                        "s_per_pair": dt, "kind": kind, "scored": fn.scored}

            res[(sname, mname)] = at(getattr(fn, "threshold", threshold))
            if fn.scored and kind == "H":
                counts = [threshold_counts(p, m0, s0) for p, (m0, s0) in zip(pairs, outs)]
                res[(sname, mname)]["curve"] = (np.array([c[0] for c in counts]),
                                                np.array([c[1] for c in counts]))
            res[(sname, mname)]["file"] = getattr(fn, "file", False)
            if fn.scored:
                for th in sweep:
                    swept[(sname, f"{mname} @ {th:g}")] = at(th)
            print(f"{sname:8s} {mname:24s} {dt:.3f} s/pair", flush=True)
    return res, swept


def summarise(res):
    lines = ["| set | method | pairs | matches | precision | recall | matching score | "
             + "".join(f"AUC ({label}) | " for _, label, _, _ in ESTIMATORS) + "s/pair |",
             "|---|---|---|---|---|---|---|" + "---|" * len(ESTIMATORS) + "---|"]
    for (s, m), r in res.items():
        rows = r["rows"]
        th, unit = ([1, 3, 5, 10], " (@1/3/5/10 px)") if r["kind"] == "H" else \
            ([5, 10, 20], " (@5/10/20 deg)")
        astr = " | ".join(" / ".join(f"{100 * x:.1f}" for x in auc([x[key] for x in rows], th))
                          + unit for key, _, _, _ in ESTIMATORS)
        rec = np.mean([x["recall"] for x in rows])
        lines.append(f"| {s} | {m} | {len(rows)} | {np.mean([x['matches'] for x in rows]):.0f} | "
                     f"{100 * np.mean([x['precision'] for x in rows]):.1f} | "
                     f"{'-' if np.isnan(rec) else f'{100 * rec:.1f}'} | "
                     f"{100 * np.mean([x['ms'] for x in rows]):.1f} | {astr} | {r['s_per_pair']:.3f} |")
    return "\n".join(lines)


def error_bands(res) -> str:
    """Homography sets: correct and wrong matches per pair, the wrong ones by reprojection error
    (WRONG_BANDS), and the share of pairs each estimator gets within 1 and 3 px mean corner
    error: what the AUC@3px differences are made of."""
    lines = ["| set | method | correct / pair | wrong / pair: 3-5 px | 5-10 px | 10-30 px | >= 30 px | "
             + "".join(f"pairs < 1 / < 3 px ({label}) | " for _, label, _, _ in ESTIMATORS),
             "|---|---|---|---|---|---|---|" + "---|" * len(ESTIMATORS)]
    for (s, m), r in res.items():
        if r["kind"] != "H":
            continue
        rows = r["rows"]
        w = np.mean([x["wrong_bands"] for x in rows], 0)
        est = " | ".join(" / ".join(f"{100 * np.mean([x[key] < t for x in rows]):.0f}%"
                                    for t in (1, 3)) for key, _, _, _ in ESTIMATORS)
        lines.append(f"| {s} | {m} | {np.mean([x['correct'] for x in rows]):.1f} | "
                     + " | ".join(f"{v:.1f}" for v in w) + f" | {est} |")
    return "\n".join(lines)


def hard_pairs(res, baseline: str = "mutual NN") -> str:
    """Homography sets: precision and recall by quartile of the pair's ground-truth
    correspondences (the hard quarter first), precision pooled over all matches, and of the GT
    correspondences each method finds, how many ``baseline`` finds too and how many it misses
    (what the method adds to the descriptors' own matches)."""
    lines = ["| set | method | precision by GT quartile (fewest first) | recall by GT quartile | "
             f"precision pooled | found / pair | of them {baseline}'s too | found that "
             f"{baseline} misses | {baseline}'s that it misses |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (s, m), r in res.items():
        if r["kind"] != "H" or (s, baseline) not in res:
            continue
        rows, base = r["rows"], res[(s, baseline)]["rows"]
        gt = np.array([x["n_gt"] for x in rows])
        q = np.digitize(gt, np.quantile(gt, [0.25, 0.5, 0.75]))
        prec = np.array([x["precision"] for x in rows])
        rec = np.array([x["recall"] for x in rows])
        both = [len(np.intersect1d(x["found"], b["found"])) for x, b in zip(rows, base)]
        found = np.mean([len(x["found"]) for x in rows])
        pooled = sum(x["correct"] for x in rows) / max(1, sum(x["matches"] for x in rows))
        lines.append(
            f"| {s} | {m} | " + " / ".join(f"{100 * prec[q == b].mean():.1f}" for b in range(4))
            + " | " + " / ".join(f"{100 * rec[q == b].mean():.1f}" for b in range(4))
            + f" | {100 * pooled:.1f} | {found:.1f} | {np.mean(both):.1f} | "
            f"{found - np.mean(both):.1f} | "
            f"{np.mean([len(b['found']) for b in base]) - np.mean(both):.1f} |")
    return "\n".join(lines)


def _delta_cells(rm, rb, idx, th) -> list[str]:
    """Method rm minus method rb on the same pairs: precision and each estimator's AUC at th, with
    the paired-bootstrap interval over the resamples idx."""
    cells = []
    for key in ["precision", *[k for k, _, _, _ in ESTIMATORS]]:
        a = np.array([x[key] for x in rm["rows"]], np.float64)
        c = np.array([x[key] for x in rb["rows"]], np.float64)
        if key == "precision":
            est = a.mean() - c.mean()
            boot = a[idx].mean(1) - c[idx].mean(1)
        else:
            est = auc(a, th)[0] - auc(c, th)[0]
            boot = np.array([auc(a[r], th)[0] - auc(c[r], th)[0] for r in idx])
        lo, hi = np.percentile(boot, [2.5, 97.5])
        cells.append(f"{100 * est:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] "
                     f"P(>0) {np.mean(boot > 0):.2f}")
    return cells


def paired_deltas(res, swept, resamples: int = 2000, seed: int = 0,
                  pruned: dict | None = None) -> str:
    """Model minus baseline on the same pairs, with 95% paired-bootstrap intervals (pairs
    resampled with replacement, the same resample for both methods; percentile interval) for
    precision and the AUC at 3 px (homographies) or 10 degrees (poses), each estimator. Sets with
    fewer than 10 pairs are left out. P(>0) is the share of resamples where the model is ahead.
    ``pruned`` maps a pruned model's label to its full model's: those rows compare the two."""
    rng = np.random.default_rng(seed)
    lines = ["| set | model | baseline | pairs | precision | "
             + "".join(f"AUC {label} | " for _, label, _, _ in ESTIMATORS),
             "|---|---|---|---|---|" + "---|" * len(ESTIMATORS)]
    models = {**{k: v for k, v in res.items() if v["scored"]}, **swept}
    for (s, b), rb in res.items():
        if rb["scored"] or len(rb["rows"]) < 10:
            continue
        n = len(rb["rows"])
        idx = rng.integers(0, n, (resamples, n))
        th = [3] if rb["kind"] == "H" else [10]
        for (s2, m), rm in models.items():
            if s2 != s:
                continue
            lines.append(f"| {s} | {m} | {b} | {n} | " + " | ".join(_delta_cells(rm, rb, idx, th))
                         + " |")
    for (s, m), rm in res.items():
        full = (pruned or {}).get(m)
        if full is None or (s, full) not in res or len(rm["rows"]) < 10:
            continue
        n = len(rm["rows"])
        idx = rng.integers(0, n, (resamples, n))
        th = [3] if rm["kind"] == "H" else [10]
        lines.append(f"| {s} | {m} | {full} | {n} | "
                     + " | ".join(_delta_cells(rm, res[(s, full)], idx, th)) + " |")
    return "\n".join(lines)


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(dict.fromkeys(s for s, _ in res))
    fig, axes = plt.subplots(1, len(sets), figsize=(5 * len(sets), 4))
    axes = np.atleast_1d(axes)
    for ax, s in zip(axes, sets):
        for (s2, m), r in res.items():
            if s2 != s:
                continue
            e = np.sort(np.array([x["err"] for x in r["rows"]]))
            ax.step(e, (np.arange(len(e)) + 1) / len(e), where="post", label=m)
        hom = res[(s, next(m for s2, m in res if s2 == s))]["kind"] == "H"
        ax.set_xlim(0, 10 if hom else 20)
        ax.set_ylim(0, 1)
        ax.set_xlabel("mean corner error (px)" if hom else "pose error (deg)")
        ax.set_ylabel("fraction of pairs")
        ax.set_title(s)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", action="append", default=[], help="[LABEL=]PATH, repeatable")
    ap.add_argument("--md", default="eval.md")
    ap.add_argument("--plot", default=None, help="the plot (default: --md's path with .png)")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--holdout-pairs", type=int, default=100)
    ap.add_argument("--holdout-clean", action="store_true",
                    help="the held-out warps with the training pairs' milder noise (diagnostic)")
    ap.add_argument("--sets", default="holdout,graf,tum")
    ap.add_argument("--ratio", type=float, default=128 / 2000,
                    help="BCAS sampling ratio (default: the service's, 128/2000; at 1024 "
                    "keypoints that samples 66 points, as training's 128/1000 does at 512)")
    ap.add_argument("--threshold", type=float, default=None,
                    help="match threshold (default: the weights files' `match_threshold`, which "
                    "must agree, else 0.2, as the service does)")
    ap.add_argument("--sweep", default="0.1,0.3,0.5,0.7",
                    help="further match thresholds reported for the models (same forward pass)")
    ap.add_argument("--prune", default="",
                    help="pruning thresholds (docs/model.md \"Pruning\"), e.g. 0.05,0.1: each "
                    "weights file also runs pruned at each, compared with itself unpruned")
    ap.add_argument("--exit", default="",
                    help="early-exit shares (docs/model.md \"Early exit\"), e.g. 0.8,0.9: each "
                    "weights file also runs with each, compared with itself without")
    ap.add_argument("--exit-prune", default="",
                    help="early exit and pruning together, SHARE/THRESHOLD pairs, e.g. 0.3/0.1")
    ap.add_argument("--rescorer", default=None, metavar="JSON",
                    help="also run each weights file's matches rescored for geometric "
                    "consistency (rescore.py; geometry_consistency.py --write-rescorer), at the "
                    "rescorer's calibrated threshold, compared with the file itself; by default "
                    "a file's own rescorer (its `rescorer` metadata) is run so")
    ap.add_argument("--ransac-full", action="store_true",
                    help="also estimate with a RANSAC that runs all its iterations (RANSAC_FULL)")
    ap.add_argument("--server", action="append", default=[], metavar="ADDR",
                    help="also a running `makegnn serve` (the Rust engine), at its defaults, with "
                    "SIFT sizes and orientations sent; needs the Python client")
    args = ap.parse_args()
    if args.ransac_full:
        ESTIMATORS.append(RANSAC_FULL)
    sweep = [float(x) for x in args.sweep.split(",") if x]
    t = time.time()
    want = args.sets.split(",")
    sets = {}
    if "holdout" in want:
        sets["holdout"] = (holdout_set(args.holdout_pairs, args.n, clean=args.holdout_clean), "H")
    if "graf" in want:
        sets["graf"] = (graf_set(args.n), "H")
    if "tum" in want:
        sets["tum"] = (tum_set(args.n), "P")
    print(f"features: {time.time() - t:.1f}s", flush=True)
    methods = {"NN + ratio 0.8": nn_matcher(0.8, False), "mutual NN": nn_matcher(None, True)}
    specs = [w.split("=", 1) if "=" in w else (os.path.basename(w), w) for w in args.weights]
    if args.threshold is None:
        own = {default_threshold(path) for _, path in specs
               if path.endswith(".safetensors")} or {DEFAULT_THRESHOLD}
        if len(own) > 1:
            sys.exit(f"the weights files ask for different match thresholds {sorted(own)}: "
                     "pass --threshold")
        args.threshold = own.pop()
    for addr in args.server:
        from makegnn_client import Client

        served = served_matcher(Client(addr, timeout=120.0))
        methods[f"served {served.info.name} {served.info.version}"] = served
    pruned = {}
    for label, path in specs:
        model = load_any(path)
        # threshold 0: every mutual match with its score, re-thresholded per table (a threshold
        # only filters the matches, docs/model.md)
        methods[label] = memoised(model_matcher(model, args.ratio, 0.0))
        methods[label].file = True
        rescorer = None
        if args.rescorer:
            with open(args.rescorer) as fh:
                rescorer = R.Rescorer.loads(fh.read())
        elif path.endswith(".safetensors") and "rescorer" in file_metadata(path):
            rescorer = R.Rescorer.loads(file_metadata(path)["rescorer"])
        if rescorer is not None:
            name = f"{label} rescored"
            pruned[name] = label
            methods[name] = rescored_matcher(methods[label], rescorer, rescorer.threshold)
            methods[name].file = True
        for tp in [float(x) for x in args.prune.split(",") if x]:
            pruned[f"{label} prune {tp:g}"] = label
            methods[f"{label} prune {tp:g}"] = model_matcher(
                model, args.ratio, 0.0, prune=tp)
        for te in [float(x) for x in args.exit.split(",") if x]:
            pruned[f"{label} exit {te:g}"] = label
            methods[f"{label} exit {te:g}"] = model_matcher(
                model, args.ratio, 0.0, exit_confidence=te)
        for both in [x for x in args.exit_prune.split(",") if x]:
            te, tp = (float(v) for v in both.split("/"))
            name = f"{label} exit {te:g} + prune {tp:g}"
            pruned[name] = label
            methods[name] = model_matcher(model, args.ratio, 0.0,
                                          prune=tp, exit_confidence=te)
    res, swept = run(sets, methods, args.threshold, sweep)
    table = summarise(res)
    runs = {name: fn.layers_run for name, fn in methods.items() if getattr(fn, "layers_run", None)}
    if any(name in pruned for name in runs):
        table += ("\n\nBCAS + MKACA layers run per pair (all sets), mean and distribution: "
                  + "; ".join(f"{name}: {np.mean(v):.2f} ({dict(sorted(Counter(v).items()))})"
                              for name, v in runs.items()))
    if swept:
        table += ("\n\nThe models at other match thresholds (same forward pass; the table above "
                  f"is at {args.threshold:g}):\n\n" + summarise(swept))
    hard = hard_pairs({**res, **swept})
    if hard.count("\n") > 1:
        table += ("\n\nBy pair difficulty, and against the descriptors' mutual nearest neighbours "
                  "(homography sets; correspondences by ground-truth index; quartiles of the "
                  "number of GT correspondences per pair):\n\n" + hard)
    bands = error_bands({**res, **swept})
    if bands.count("\n") > 1:
        table += ("\n\nCorrect and wrong matches per pair, the wrong ones by reprojection error, "
                  "and the share of pairs within 1 / 3 px mean corner error (homography sets):"
                  "\n\n" + bands)
    deltas = paired_deltas(res, swept, pruned=pruned)
    if deltas.count("\n") > 1:
        table += ("\n\nModel minus baseline on the same pairs (percentage points), 95% paired "
                  "bootstrap interval over pairs (2000 resamples), AUC at 3 px (homographies) or "
                  "10 deg (poses):\n\n" + deltas)
    ops = operating_points(res)
    if ops.count("\n") > 1:
        table += ("\n\nOperating points (homography sets), read off match thresholds "
                  f"{CURVE_GRID[0]:g}-{CURVE_GRID[-1]:g} in steps of 0.01 from the same forward "
                  "pass, linear between them; 95% paired bootstrap interval over pairs (2000 "
                  "resamples, the ratio test's recall resampled with them):\n\n" + ops)
    mdeltas = model_deltas(res)
    if mdeltas.count("\n") > 1:
        table += ("\n\nWeights file minus weights file on the same pairs (percentage points), "
                  "95% paired bootstrap interval over pairs (2000 resamples); operating points "
                  "as above, precision and AUC (3 px / 10 deg) at the match threshold:\n\n"
                  + mdeltas)
    header = (f"# Matching evaluation\n\n{args.n} RootSIFT keypoints per image; BCAS ratio "
              f"{args.ratio:.4f}; match threshold {args.threshold}. weights: "
              f"{', '.join(args.weights) or 'none'}\n\n")
    if args.plot is None:
        args.plot = os.path.splitext(args.md)[0] + ".png"
    with open(args.md, "w") as f:
        f.write(header + table + "\n")
    plot(res, args.plot)
    print(table)
    print(f"wrote {args.md} and {args.plot} in {time.time() - t:.0f}s")


if __name__ == "__main__":
    main()

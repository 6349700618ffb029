"""Would SIFT sizes and orientations tell a model's wrong matches from its correct ones?

MaKeGNN's keypoint encoder reads the position only (the paper's design); LightGlue's SIFT
configuration also reads each keypoint's scale and orientation. Under a homography the
orientation of a true correspondence turns by the local rotation of the warp and its size grows
by the local scale, so a match whose orientation difference or size ratio disagrees with the
pair's is suspect. This script measures, on the held-out warps, how far the matches of a
weights file are from that consistency, by error band (`near_misses.py`'s bands), in two ways:

- **oracle**: against the ground-truth homography's local rotation and scale at the point
  (its Jacobian): what the features can tell at best;
- **consensus**: against the pair's own median orientation difference and log size ratio over
  the matches above ``--consensus`` (no ground truth: what a matcher could infer by itself,
  and all a network with these inputs could learn, for a near-planar scene).

It then rescores the matches above 0.2 by a logistic regression, fitted on the even pairs and
applied to the odd ones and vice versa, on the score alone, on the score and both sizes
(`near_misses.py --rescore`) and on those plus the two consistency errors, and reports pooled
precision at the number of correct matches that the threshold gives.

    python train/geometry_consistency.py --weights weights/makegnn_rootsift.safetensors --pairs 100
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import eval as E  # noqa: E402

BANDS = ["correct", "3-5 px", "5-30 px", ">= 30 px"]
FLOOR = 0.2  # the rescored candidates: mutual matches above this score


def local_similarity(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (radians, image coordinates, y down) and log2 scale of the homography H's
    Jacobian at each point of ``pts`` (m, 2): J = (A - u h2^T) / w for u = H p / w."""
    x, y = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    j00, j01 = (H[0, 0] - u * H[2, 0]) / w, (H[0, 1] - u * H[2, 1]) / w
    j10, j11 = (H[1, 0] - v * H[2, 0]) / w, (H[1, 1] - v * H[2, 1]) / w
    # the rotation of the closest similarity: the angle of (j00 + j11, j10 - j01)
    rot = np.arctan2(j10 - j01, j00 + j11)
    scale = 0.5 * np.log2(np.abs(j00 * j11 - j01 * j10))
    return rot, scale


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.angle(np.exp(1j * a))


def circular_median(a: np.ndarray) -> float:
    """The angle minimising the sum of wrapped absolute differences (searched over the data)."""
    if len(a) == 0:
        return 0.0
    cost = np.abs(wrap(a[:, None] - a[None, :])).sum(1)
    return float(a[int(np.argmin(cost))])


def rescore(feats: np.ndarray, even: np.ndarray, cols: list[int]) -> np.ndarray:
    """Cross-fitted logistic scores of the rows of ``feats`` (layout: see ``main``) from the
    feature columns ``cols``, fitted on the odd pairs' rows for the even pairs' and vice versa;
    returns (rows, 2) in row order: the logit, correct."""
    out = np.zeros((len(feats), 2))
    for test_rows in (even, ~even):
        fit, test = feats[~test_rows], feats[test_rows]
        x, y = torch.tensor(fit[:, cols]), torch.tensor(fit[:, 1])
        mu, sd = x.mean(0), x.std(0).clamp_min(1e-9)
        w = torch.zeros(len(cols) + 1, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([w], max_iter=300)

        def closure():
            opt.zero_grad()
            z = ((x - mu) / sd) @ w[:-1] + w[-1]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(z, y)
            loss.backward()
            return loss
        opt.step(closure)
        with torch.no_grad():
            z = ((torch.tensor(test[:, cols]) - mu) / sd) @ w[:-1] + w[-1]
        out[test_rows] = np.stack([z.numpy(), test[:, 1]], 1)
    return out


def operating_points(score: np.ndarray, correct: np.ndarray, found: np.ndarray,
                     pair: np.ndarray, n_gt: np.ndarray, ratio_recall: float) -> tuple[float, float]:
    """``eval.py``'s recall at precision 90 and precision at the ratio test's recall, on the
    mean curves over pairs of the matches whose ``score`` (a probability) exceeds each threshold
    of ``eval.CURVE_GRID``."""
    prec = np.zeros((len(n_gt), len(E.CURVE_GRID)))
    rec = np.zeros_like(prec)
    for q in range(len(n_gt)):
        sel = pair == q
        passed = score[sel][None, :] > E.CURVE_GRID[:, None]
        m = passed.sum(1)
        prec[q] = np.where(m > 0, (passed & correct[sel][None, :]).sum(1) / np.maximum(m, 1), 0)
        rec[q] = (passed & found[sel][None, :]).sum(1) / max(1, n_gt[q])
    p, r = prec.mean(0), rec.mean(0)
    return (100 * E.recall_at_precision(p, r, E.TARGET_PRECISION),
            100 * E.precision_at_recall(p, r, ratio_recall))


def precision_at(r: np.ndarray, correct: int) -> float:
    """Pooled precision of the fewest top-ranked rows of ``r`` (rescored, correct) that hold
    ``correct`` correct ones."""
    order = np.argsort(-r[:, 0], kind="stable")
    cum = np.cumsum(r[order, 1])
    top = int(np.searchsorted(cum, correct)) + 1
    return 100 * correct / top


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--pairs", type=int, default=100, help="the first N of the 400 held-out warps")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--ratio", type=float, default=128 / 2000)
    ap.add_argument("--threshold", type=float, default=0.8)
    ap.add_argument("--consensus", type=float, default=0.5,
                    help="the matches whose median sets a pair's rotation and scale")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    match = E.model_matcher(E.load_any(args.weights), args.ratio, FLOOR)
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    # per match: score, correct, band, log2 size0, log2 size1, oracle |d ori| for both
    # orientation signs, oracle |d scale|, consensus |d ori|, |d scale|, pair index, found (the
    # ground-truth correspondence, as eval.py's recall counts)
    rows, n_gt, ratio_recall = [], [], []
    for pi, p in enumerate(pairs):
        k0, k1, H = p["f0"]["kpts"], p["f1"]["kpts"], p["H"]
        m0, s0 = match(p["f0"], p["f1"])
        gt0, _ = D.ground_truth(k0, k1, H, p["f1"]["size"], p["f0"]["size"],
                                np.ones(len(k0), bool), np.ones(len(k1), bool))
        n_gt.append(int((gt0 >= 0).sum()))
        mr = E.nn_match(p["f0"]["desc"], p["f1"]["desc"], 0.8, False)
        ratio_recall.append(float(((mr == gt0) & (gt0 >= 0)).sum()) / max(1, n_gt[-1]))
        ii, jj, err = E.match_errors(k0, k1, H, m0)
        if len(ii) == 0:
            continue
        band = np.digitize(err, [D.MATCH_PX, D.UNMATCHED_PX, 30.0])
        z0, z1 = p["f0"]["kscale"][ii], p["f1"]["kscale"][jj]
        d_ori = wrap(p["f1"]["kori"][jj].astype(np.float64) - p["f0"]["kori"][ii])
        d_scale = np.log2(z1 / z0)
        rot, scale = local_similarity(H, k0[ii])
        sc = s0[ii]
        strong = sc > args.consensus
        c_ori = circular_median(d_ori[strong])
        c_scale = float(np.median(d_scale[strong])) if strong.any() else 0.0
        rows.append(np.stack([
            sc, err < D.MATCH_PX, band, np.log2(z0), np.log2(z1),
            np.abs(wrap(d_ori - rot)), np.abs(wrap(d_ori + rot)), np.abs(d_scale - scale),
            np.abs(wrap(d_ori - c_ori)), np.abs(d_scale - c_scale), np.full(len(ii), pi),
            gt0[ii] == jj], 1))
    r = np.concatenate(rows).astype(np.float64)
    above = r[r[:, 0] > args.threshold]
    # OpenCV's orientation sign against the image-coordinate rotation: the one the correct
    # matches agree with
    cor = above[above[:, 1] == 1]
    sign_col = 5 if np.median(cor[:, 5]) <= np.median(cor[:, 6]) else 6
    print(f"{args.weights}, {len(pairs)} held-out warps, {args.n} keypoints, matches above "
          f"{args.threshold}; orientation sign: {'+' if sign_col == 5 else '-'} the warp's\n")
    print("| band | matches / pair | oracle orientation error, median deg | > 20 deg | "
          "oracle scale error, median octaves | > 0.5 | consensus orientation error | > 20 deg "
          "| consensus scale error | > 0.5 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for b, name in enumerate(BANDS):
        s = above[above[:, 2] == b]
        if not len(s):
            continue
        do, ds = np.degrees(s[:, sign_col]), s[:, 7]
        co, cs = np.degrees(s[:, 8]), s[:, 9]
        print(f"| {name} | {len(s) / len(pairs):.1f} | {np.median(do):.1f} | "
              f"{100 * (do > 20).mean():.0f}% | {np.median(ds):.2f} | {100 * (ds > 0.5).mean():.0f}% "
              f"| {np.median(co):.1f} | {100 * (co > 20).mean():.0f}% | {np.median(cs):.2f} | "
              f"{100 * (cs > 0.5).mean():.0f}% |")
    # cross-fitted rescoring of every match above the floor
    s = np.clip(r[:, 0], 1e-6, 1 - 1e-6)
    feats = np.concatenate([r[:, :2], np.log(s / (1 - s))[:, None], r[:, 3:5], r[:, [sign_col, 7]],
                            r[:, 8:10]], 1)
    # columns: 0 score, 1 correct, 2 logit, 3-4 log sizes, 5-6 oracle errors, 7-8 consensus
    pair = r[:, 10].astype(int)
    even = (pair % 2) == 0
    correct = int(above[:, 1].sum())
    base = 100 * correct / len(above)
    rr = float(np.mean(ratio_recall))
    ops = dict(score=r[:, 0], correct=r[:, 1] == 1, found=r[:, 11] == 1, pair=pair,
               n_gt=np.array(n_gt), ratio_recall=rr)
    r90, p_at = operating_points(**ops)
    print(f"\nRescored (cross-fitted, {len(r)} matches above {FLOOR}). Pooled precision at the "
          f"{correct} correct matches of threshold {args.threshold} ({base:.1f} by score); "
          "eval.py's operating points on these pairs, recall at precision 90 and precision at "
          f"the ratio test's recall ({100 * rr:.1f}): by score {r90:.1f} and {p_at:.1f}\n")
    print("| scored by | pooled precision | recall at precision 90 | precision at the ratio "
          "test's recall |")
    print("|---|---|---|---|")
    for name, cols in (("score", [2]), ("score + sizes", [2, 3, 4]),
                       ("score + sizes + consensus errors", [2, 3, 4, 7, 8]),
                       ("score + sizes + oracle errors", [2, 3, 4, 5, 6])):
        z = rescore(feats, even, cols)
        r90, p_at = operating_points(**(ops | {"score": 1 / (1 + np.exp(-z[:, 0]))}))
        print(f"| {name} | {precision_at(z, correct):.1f} | {r90:.1f} | {p_at:.1f} |")


if __name__ == "__main__":
    main()

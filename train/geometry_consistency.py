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
import rescore as R  # noqa: E402
from export import default_threshold  # noqa: E402
from rescore import FLOOR, wrap  # noqa: E402

BANDS = ["correct", "3-5 px", "5-30 px", ">= 30 px"]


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


def rescore(feats: np.ndarray, even: np.ndarray, cols: list[int]) -> np.ndarray:
    """Cross-fitted logistic scores of the rows of ``feats`` (``features``) from the columns
    ``cols``, fitted on the odd pairs' rows for the even pairs' and vice versa; returns (rows, 2)
    in row order: the logit, correct."""
    out = np.zeros((len(feats), 2))
    for test_rows in (even, ~even):
        fitted = R.fit(feats[~test_rows], feats[~test_rows, 1], cols)
        out[test_rows, 0] = fitted.logit(feats[test_rows])
        out[test_rows, 1] = feats[test_rows, 1]
    return out


def curves(score: np.ndarray, correct: np.ndarray, found: np.ndarray, pair: np.ndarray,
           n_pairs: int, n_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pair, ``eval.threshold_counts``' precision and recall over ``eval.CURVE_GRID`` of the
    matches whose ``score`` (a probability) exceeds each threshold: (pairs, grid) each."""
    prec = np.zeros((n_pairs, len(E.CURVE_GRID)))
    rec = np.zeros_like(prec)
    for q in range(n_pairs):
        sel = pair == q
        passed = score[sel][None, :] > E.CURVE_GRID[:, None]
        m = passed.sum(1)
        prec[q] = np.where(m > 0, (passed & correct[sel][None, :]).sum(1) / np.maximum(m, 1), 0)
        rec[q] = (passed & found[sel][None, :]).sum(1) / max(1, n_gt[q])
    return prec, rec


def operating_points(prec: np.ndarray, rec: np.ndarray, ratio: np.ndarray) -> tuple[float, ...]:
    """``eval.operating_points``' three figures on the mean curves: recall at precision 90, that
    minus the ratio test's mean recall, precision at the ratio test's recall (percent)."""
    p, r, b = prec.mean(0), rec.mean(0), ratio.mean()
    r90 = E.recall_at_precision(p, r, E.TARGET_PRECISION)
    return 100 * r90, 100 * (r90 - b), 100 * E.precision_at_recall(p, r, b)


def collect(match, pairs: list[dict], consensus: float):
    """Every match above FLOOR of ``match`` on ``pairs`` (held-out-warp dicts): rows of
    score, correct, band, log2 size0, log2 size1, oracle |d ori| for both orientation signs,
    oracle |d scale|, consensus |d ori|, |d scale|, pair index, found (the ground-truth
    correspondence, as eval.py's recall counts); and per pair the GT count and the NN + ratio
    test's recall."""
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
        o0, o1 = p["f0"]["kori"][ii], p["f1"]["kori"][jj]
        d_ori = wrap(o1.astype(np.float64) - o0)
        d_scale = np.log2(z1 / z0)
        rot, scale = local_similarity(H, k0[ii])
        x = R.consistency_features(s0[ii], z0, z1, o0, o1, consensus)
        rows.append(np.stack([
            s0[ii], err < D.MATCH_PX, band, np.log2(z0), np.log2(z1),
            np.abs(wrap(d_ori - rot)), np.abs(wrap(d_ori + rot)), np.abs(d_scale - scale),
            x[:, 3], x[:, 4], np.full(len(ii), pi), gt0[ii] == jj], 1))
    return np.concatenate(rows).astype(np.float64), np.array(n_gt), np.array(ratio_recall)


def features(r: np.ndarray, sign_col: int) -> np.ndarray:
    """Columns: 0 score, 1 correct, 2 logit of the score, 3-4 log2 sizes, 5-6 oracle
    orientation and scale errors, 7-8 consensus orientation and scale errors."""
    s = np.clip(r[:, 0], 1e-6, 1 - 1e-6)
    return np.concatenate([r[:, :2], np.log(s / (1 - s))[:, None], r[:, 3:5],
                           r[:, [sign_col, 7]], r[:, 8:10]], 1)


RESCORINGS = (("score", [2]), ("score + sizes", [2, 3, 4]),
              ("score + sizes + consensus errors", [2, 3, 4, 7, 8]),
              ("score + sizes + oracle errors", [2, 3, 4, 5, 6]))


def bootstrap(prec, rec, ratio, resamples: int = 2000, seed: int = 0) -> np.ndarray:
    """``operating_points`` over pair resamples (the same resamples for every scoring, so the
    intervals are paired, as eval.py's are)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ratio), (resamples, len(ratio)))
    return np.array([operating_points(prec[i], rec[i], ratio[i]) for i in idx])


def precision_at(r: np.ndarray, correct: int) -> float:
    """Pooled precision of the fewest top-ranked rows of ``r`` (rescored, correct) that hold
    ``correct`` correct ones."""
    order = np.argsort(-r[:, 0], kind="stable")
    cum = np.cumsum(r[order, 1])
    top = int(np.searchsorted(cum, correct)) + 1
    return 100 * correct / top


def val_pairs(count: int, n: int) -> list[dict]:
    """``count`` validation pairs of the 12 unseen photos (pick.py's) as held-out-warp dicts."""
    import diagnostics
    vs = 1 + D.VAL_SEED_OFFSET
    out = []
    for p in D.load_pairs(D.val_cache(n, vs, "unseen"), vs, n, count, D.val_photos("unseen")):
        if "kscale0" not in p:
            raise SystemExit("the validation shards predate SIFT sizes and orientations: delete "
                             f"{D.val_cache(n, vs, 'unseen')} to regenerate them (same pairs)")
        p = diagnostics.real_part(p)
        out.append({f"f{j}": {"kpts": p[f"kpts{j}"].astype(np.float32),
                              "desc": p[f"desc{j}"].astype(np.float32),
                              "scores": p[f"scores{j}"].astype(np.float32),
                              "size": (D.WIDTH, D.HEIGHT), "kscale": p[f"kscale{j}"],
                              "kori": p[f"kori{j}"]} for j in (0, 1)} | {"H": p["H"]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--pairs", type=int, default=100, help="the first N of the 400 held-out warps")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--ratio", type=float, default=128 / 2000)
    ap.add_argument("--threshold", type=float, default=0.8)
    ap.add_argument("--consensus", type=float, default=0.5,
                    help="the matches whose median sets a pair's rotation and scale")
    ap.add_argument("--fit-val", type=int, default=0, metavar="N",
                    help="also fit each rescoring on N validation pairs of the unseen photos "
                    "and report it on the held-out warps with paired-bootstrap intervals")
    ap.add_argument("--write-rescorer", metavar="JSON",
                    help="with --fit-val: write the fitted score + sizes + consensus rescoring "
                    "(rescore.Rescorer) for eval.py --rescorer")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    match = E.model_matcher(E.load_any(args.weights), args.ratio, FLOOR)
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    r, n_gt, ratio_recall = collect(match, pairs, args.consensus)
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
    feats = features(r, sign_col)
    pair = r[:, 10].astype(int)
    even = (pair % 2) == 0
    correct = int(above[:, 1].sum())
    curve_args = dict(correct=r[:, 1] == 1, found=r[:, 11] == 1, pair=pair, n_pairs=len(pairs),
                      n_gt=n_gt)
    rr = 100 * ratio_recall.mean()
    print(f"\nRescored (cross-fitted on these pairs, {len(r)} matches above {FLOOR}); eval.py's "
          f"operating points (the ratio test's recall {rr:.1f})\n")
    print(f"| scored by | pooled precision at the {correct} correct matches of threshold "
          f"{args.threshold} | recall at precision 90 | minus the ratio test's recall | "
          "precision at the ratio test's recall |")
    print("|---|---|---|---|---|")
    for name, cols in RESCORINGS:
        z = rescore(feats, even, cols)
        ops = operating_points(*curves(1 / (1 + np.exp(-z[:, 0])), **curve_args), ratio_recall)
        print(f"| {name} | {precision_at(z, correct):.1f} | " + " | ".join(
            f"{v:+.1f}" if k == 1 else f"{v:.1f}" for k, v in enumerate(ops)) + " |")
    if args.fit_val:
        vr, v_gt, _ = collect(match, val_pairs(args.fit_val, args.n), args.consensus)
        vf = features(vr, sign_col)
        print(f"\nFitted on {args.fit_val} validation pairs of the unseen photos ({len(vr)} "
              f"matches above {FLOOR}), on the {len(pairs)} held-out warps; 95% paired-bootstrap "
              "intervals over pairs\n")
        print("| scored by | recall at precision 90 | minus the ratio test's recall | precision "
              "at the ratio test's recall | recall at precision 90 minus by score's |")
        print("|---|---|---|---|---|")
        base = None
        for name, cols in (("score (the network)", None),) + RESCORINGS[1:3]:
            if cols is None:
                prob = r[:, 0]
            else:
                prob = R.fit(vf, vf[:, 1], cols)(feats)
            pr, rc = curves(prob, **curve_args)
            est, boot = operating_points(pr, rc, ratio_recall), bootstrap(pr, rc, ratio_recall)
            if base is None:
                base = (est, boot)
            cells = [interval(est[k], boot[:, k], k == 1) for k in range(3)]
            cells.append(interval(est[0] - base[0][0], boot[:, 0] - base[1][:, 0], True))
            print(f"| {name} | " + " | ".join(cells) + " |")
        if args.write_rescorer:
            # the same fit in rescore.FEATURES' layout (logit, sizes, consensus errors)
            cols = [2, 3, 4, 7, 8]
            r_fit = R.fit(vf[:, cols], vf[:, 1], list(range(5)))
            r_fit.consensus = args.consensus
            # its threshold: the lowest of eval.CURVE_GRID at which the rescored matches'
            # precision on the validation pairs (mean over pairs) reaches the network's at the
            # file's own calibrated threshold
            own = default_threshold(args.weights)
            v_args = dict(correct=vr[:, 1] == 1, found=vr[:, 11] == 1,
                          pair=vr[:, 10].astype(int), n_pairs=args.fit_val, n_gt=v_gt)
            net_p = curves(vr[:, 0], **v_args)[0].mean(0)
            k = int(np.argmin(np.abs(E.CURVE_GRID - own)))
            res_p = curves(r_fit(vf[:, cols]), **v_args)[0].mean(0)
            ok = np.nonzero(res_p >= net_p[k])[0]
            r_fit.threshold = float(E.CURVE_GRID[ok[0]]) if len(ok) else 0.5
            print(f"\nvalidation precision of the network at its threshold {own:g}: "
                  f"{100 * net_p[k]:.1f}; rescored threshold {r_fit.threshold:g} "
                  f"(precision {100 * res_p[ok[0] if len(ok) else 50]:.1f})")
            with open(args.write_rescorer, "w") as fh:
                fh.write(r_fit.dumps() + "\n")
            print(f"\nwrote {args.write_rescorer}: {r_fit.dumps()}")


def interval(est: float, boot: np.ndarray, signed: bool) -> str:
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    f = "+.1f" if signed else ".1f"
    return f"{est:{f}} [{lo:{f}}, {hi:{f}}]"


if __name__ == "__main__":
    main()

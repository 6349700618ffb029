"""Where a model's wrong matches are, on the held-out warps: by reprojection-error band, by the
ground-truth label of the two points, by SIFT keypoint size, and by pair difficulty.

A match is correct under 3 px symmetric reprojection error (`eval.py`), while the training labels
(`data.ground_truth`) ignore a point whose nearest reprojection lies between 3 and 5 px. This
script measures how many of the wrong matches are such 3-5 px near misses, whether the labels
ignored both of their points, whether their keypoints differ from the correct ones in SIFT size
(an input the network does not have: RootSIFT descriptors are scale-normalised and MaKeGNN's
keypoint encoder sees the position only), and what precision would be without them. The
same count for NN + ratio test and mutual NN (`--method`) tells whether near misses are the
model's own or a property of the features that every matcher inherits.

    python train/near_misses.py --weights weights/makegnn_rootsift.safetensors --pairs 100
    python train/near_misses.py --method ratio --pairs 100

``--rescore`` also asks whether SIFT size could separate the near misses after the fact: a
logistic regression of correctness on the model's score and both keypoints' sizes, fitted on the
even pairs and applied to the odd ones and vice versa (cross-fitted), over the mutual matches
above 0.2, compared with the score alone at the number of correct matches the threshold gives.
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
RESCORE_FLOOR = 0.2  # --rescore's candidates: the mutual matches above this score


def label(g: int) -> str:
    return "ignored" if g == -2 else "unmatched" if g == -1 else "matched"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", choices=["model", "ratio", "mnn"], default="model",
                    help="the model of --weights, NN + ratio test 0.8, or mutual NN")
    ap.add_argument("--weights", help="the model's file (--method model)")
    ap.add_argument("--pairs", type=int, default=100, help="the first N of the 400 held-out warps")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--ratio", type=float, default=128 / 2000)
    ap.add_argument("--threshold", type=float, default=0.8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rescore", action="store_true",
                    help="cross-fitted rescoring of the matches by score and SIFT sizes")
    args = ap.parse_args()
    if args.rescore and args.method != "model":
        ap.error("--rescore needs --method model")
    torch.set_num_threads(args.threads)
    if args.method == "model":
        if not args.weights:
            ap.error("--method model needs --weights")
        # a threshold's matches are a lower one's with a higher score (model.extract_matches)
        floor = min(args.threshold, RESCORE_FLOOR) if args.rescore else args.threshold
        match = E.model_matcher(E.load_any(args.weights), args.ratio, floor)
        name = f"{args.weights}, threshold {args.threshold}"
    else:
        match = E.nn_matcher(0.8 if args.method == "ratio" else None, args.method == "mnn")
        name = "NN + ratio test 0.8" if args.method == "ratio" else "mutual NN"
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    per_pair, labels, sizes = [], {}, {b: [] for b in BANDS}
    candidates = []  # --rescore: per pair (score, size0, size1, correct) of the matches above 0.2
    for i, p in enumerate(pairs):
        k0, k1, H = p["f0"]["kpts"], p["f1"]["kpts"], p["H"]
        m0, s0 = match(p["f0"], p["f1"])
        z0, z1 = p["f0"]["kscale"], p["f1"]["kscale"]  # SIFT sizes, kept with the warps
        if args.rescore:
            ci, cj, cerr = E.match_errors(k0, k1, H, m0)
            candidates.append(np.stack([s0[ci], z0[ci], z1[cj], cerr < D.MATCH_PX], 1))
        if s0 is not None:
            m0 = np.where(s0 > args.threshold, m0, -1)
        ones0, ones1 = np.ones(len(k0), bool), np.ones(len(k1), bool)
        gt0, gt1 = D.ground_truth(k0, k1, H, p["f1"]["size"], p["f0"]["size"], ones0, ones1)
        ii, jj, err = E.match_errors(k0, k1, H, m0)
        band = np.digitize(err, [D.MATCH_PX, D.UNMATCHED_PX, 30.0])
        per_pair.append([int((gt0 >= 0).sum())] + [int((band == b).sum()) for b in range(4)])
        for a, b, e, z in zip(ii, jj, band, np.maximum(z0[ii], z1[jj])):
            sizes[BANDS[e]].append(float(z))
            if e == 1:
                key = (label(gt0[a]), label(gt1[b]))
                labels[key] = labels.get(key, 0) + 1
    a = np.array(per_pair, float)
    n = len(a)
    print(f"{name}, {n} held-out warps, {args.n} keypoints\n")
    print("| | correct | wrong 3-5 px | 5-30 px | >= 30 px |")
    print("|---|---|---|---|---|")
    print("| matches / pair | " + " | ".join(f"{v:.1f}" for v in a[:, 1:].mean(0)) + " |\n")
    near = max(1, int(a[:, 2].sum()))
    print("GT labels of the two points of a 3-5 px near miss (training ignores the 'ignored' ones):")
    for key, v in sorted(labels.items(), key=lambda kv: -kv[1]):
        print(f"- {key[0]} / {key[1]}: {100 * v / near:.0f}%")
    print("\nSIFT size of the larger keypoint of a match (px), quartiles:")
    for b in BANDS:
        v = np.array(sizes[b])
        if len(v):
            print(f"- {b}: {len(v)} matches, " + " / ".join(f"{x:.1f}" for x in np.quantile(v, [0.25, 0.5, 0.75])))
    c, nm = np.array(sizes["correct"]), np.array(sizes["3-5 px"])
    if len(c) and len(nm):
        for t in (8.0, 16.0):
            print(f"- above {t:g} px: {100 * (c > t).mean():.0f}% of the correct matches, "
                  f"{100 * (nm > t).mean():.0f}% of the near misses")

    def prec(rows, with_near=True):
        wrong = rows[:, 2:].sum(1) if with_near else rows[:, 3:].sum(1)
        return 100 * np.mean(rows[:, 1] / np.maximum(1, rows[:, 1] + wrong))

    print("\nPrecision (mean over pairs), and without the near misses, by quartile of GT matches:")
    q = np.quantile(a[:, 0], [0.25, 0.5, 0.75])
    bins = np.digitize(a[:, 0], q)
    print("| pairs | GT / pair | precision | without 3-5 px |")
    print("|---|---|---|---|")
    for b in range(4):
        s = a[bins == b]
        print(f"| quartile {b + 1} | {s[:, 0].mean():.0f} | {prec(s):.1f} | {prec(s, False):.1f} |")
    print(f"| all | {a[:, 0].mean():.0f} | {prec(a):.1f} | {prec(a, False):.1f} |")
    if args.rescore:
        rescore_report(candidates, args.threshold)



def rescore_report(candidates: list[np.ndarray], threshold: float) -> None:
    """Cross-fitted logistic rescoring (see the module doc), pooled precision at equal correct
    matches."""
    def features(c):
        s = np.clip(c[:, 0], 1e-6, 1 - 1e-6)
        return np.stack([np.log(s / (1 - s)), np.log(c[:, 1]), np.log(c[:, 2])], 1)

    halves = [np.concatenate(candidates[h::2]).astype(np.float64) for h in (0, 1)]
    rescored = []
    for h in (0, 1):
        fit, test = halves[1 - h], halves[h]
        x, y = torch.tensor(features(fit)), torch.tensor(fit[:, 3])
        mu, sd = x.mean(0), x.std(0)
        w = torch.zeros(4, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([w], max_iter=200)

        def closure():
            opt.zero_grad()
            z = ((x - mu) / sd) @ w[:3] + w[3]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(z, y)
            loss.backward()
            return loss
        opt.step(closure)
        with torch.no_grad():
            xt = (torch.tensor(features(test)) - mu) / sd
            rescored.append(np.stack([test[:, 0], (xt @ w[:3] + w[3]).numpy(), test[:, 3]], 1))
    r = np.concatenate(rescored)
    keep = r[:, 0] > threshold
    correct = int(r[keep, 2].sum())
    order = np.argsort(-r[:, 1], kind="stable")
    cum = np.cumsum(r[order, 2])
    top = int(np.searchsorted(cum, correct)) + 1  # the fewest rescored matches with as many correct
    print(f"\nRescoring by score and SIFT sizes (cross-fitted halves, {len(r)} matches above "
          f"{RESCORE_FLOOR}): at the {correct} correct matches of threshold {threshold}, pooled "
          f"precision {100 * correct / keep.sum():.1f} by score, {100 * correct / top:.1f} "
          "rescored")


if __name__ == "__main__":
    main()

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
"""
from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import eval as E  # noqa: E402

BANDS = ["correct", "3-5 px", "5-30 px", ">= 30 px"]


def sift_sizes(gray: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions and SIFT sizes of `data.extract`'s keypoints, in its order (top n by response)."""
    sift = cv2.SIFT_create(contrastThreshold=0.02)
    kps = sift.detect(gray, None)
    resp = np.array([k.response for k in kps], np.float32)
    order = np.argsort(-resp, kind="stable")[:n]
    pts = np.array([k.pt for k in kps], np.float32)[order]
    return pts, np.array([k.size for k in kps], np.float32)[order]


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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.method == "model":
        if not args.weights:
            ap.error("--method model needs --weights")
        match = E.model_matcher(E.load_any(args.weights), args.ratio, args.threshold)
        name = f"{args.weights}, threshold {args.threshold}"
    else:
        match = E.nn_matcher(0.8 if args.method == "ratio" else None, args.method == "mnn")
        name = "NN + ratio test 0.8" if args.method == "ratio" else "mutual NN"
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    photos = D.holdout_photos()
    per_pair, labels, sizes = [], {}, {b: [] for b in BANDS}
    for i, p in enumerate(pairs):
        k0, k1, H = p["f0"]["kpts"], p["f1"]["kpts"], p["H"]
        m0, s0 = match(p["f0"], p["f1"])
        if s0 is not None:
            m0 = np.where(s0 > args.threshold, m0, -1)
        raw = D.make_pair(photos, i, 100, args.n, pad=False, clean=False)  # holdout_set's pair i
        q0, z0 = sift_sizes(raw["img0"], args.n)
        q1, z1 = sift_sizes(raw["img1"], args.n)
        assert np.allclose(q0, k0) and np.allclose(q1, k1), "keypoints differ from holdout_set's"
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


if __name__ == "__main__":
    main()

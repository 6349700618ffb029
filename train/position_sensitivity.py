"""How far a keypoint must move before the model notices: the geometric resolution of its matching.

A 3-5 px near miss (`near_misses.py`) is a match whose descriptors agree but whose positions are
3-5 px off the warp. The network could reject it only if its assignment score reacts to such an
offset. This script moves a random tenth of image 1's keypoints by d px in a random direction
(descriptors unchanged, every other point in place) and reports, for the matches the model makes
at the threshold whose image-1 point was moved, how much of their score is left and how many stay
matched; the unmoved points' matches are the control. Held-out warps, as `eval.py` makes them.
It also reports how much the keypoint encoder's output moves for the same offsets, beside the
RootSIFT distance between the descriptors of ground-truth matches.

    python train/position_sensitivity.py --weights weights/makegnn_rootsift.safetensors --pairs 50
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
from model import keypoint_geometry, normalize_keypoints  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--pairs", type=int, default=50, help="the first N of the 400 held-out warps")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--ratio", type=float, default=128 / 2000)
    ap.add_argument("--threshold", type=float, default=0.8)
    ap.add_argument("--offsets", default="2,4,8,16,32,64", help="offsets d in px")
    ap.add_argument("--share", type=float, default=0.1, help="share of image 1's points moved")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = E.load_any(args.weights)
    match = E.model_matcher(model, args.ratio, 0.0)
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    offsets = [float(x) for x in args.offsets.split(",")]
    rng = np.random.default_rng(0)
    enc_moves = {d: [] for d in offsets}  # |kenc(p + d) - kenc(p)| per keypoint
    enc_norm, gt_dist = [], []
    moved_rows = {d: [] for d in offsets}  # (old score, new score, still the same match) per match
    still_rows = {d: [] for d in offsets}
    for p in pairs:
        m0, s0 = match(p["f0"], p["f1"])
        keep = np.nonzero((m0 >= 0) & (s0 > args.threshold))[0]
        n1 = len(p["f1"]["kpts"])
        size1 = torch.tensor([p["f1"]["size"]], dtype=torch.float32)

        def enc(k, rows=slice(None)):
            """The keypoint encoding of image 1's points ``rows`` placed at ``k``."""
            with torch.no_grad():
                geom = None
                if model.cfg.encoder_scale_ori:  # the moved point keeps its size and orientation
                    geom = keypoint_geometry(torch.from_numpy(p["f1"]["kscale"][rows])[None],
                                             torch.from_numpy(p["f1"]["kori"][rows])[None], size1)
                x = normalize_keypoints(torch.from_numpy(k)[None], size1)
                return model.kenc(model.encoder_input(x, geom=geom))[0].numpy()

        e1 = enc(p["f1"]["kpts"])
        enc_norm += list(np.linalg.norm(e1, axis=1))
        ones0, ones1 = np.ones(len(p["f0"]["kpts"]), bool), np.ones(n1, bool)
        gt0, _ = D.ground_truth(p["f0"]["kpts"], p["f1"]["kpts"], p["H"], p["f1"]["size"],
                                p["f0"]["size"], ones0, ones1)
        ii = np.nonzero(gt0 >= 0)[0]
        u0 = p["f0"]["desc"] / np.linalg.norm(p["f0"]["desc"], axis=1, keepdims=True)
        u1 = p["f1"]["desc"] / np.linalg.norm(p["f1"]["desc"], axis=1, keepdims=True)
        gt_dist += list(np.linalg.norm(u0[ii] - u1[gt0[ii]], axis=1))
        for d in offsets:
            moved = rng.random(n1) < args.share
            ang = rng.uniform(0, 2 * np.pi, n1)
            k1 = p["f1"]["kpts"].copy()
            k1[moved] += (d * np.stack([np.cos(ang), np.sin(ang)], 1)[moved]).astype(np.float32)
            m0d, s0d = match(p["f0"], dict(p["f1"], kpts=k1))
            enc_moves[d] += list(np.linalg.norm(enc(k1[moved], moved) - e1[moved], axis=1))
            for i in keep:
                row = (float(s0[i]), float(s0d[i]) if m0d[i] == m0[i] else 0.0,
                       bool(m0d[i] == m0[i] and s0d[i] > args.threshold))
                (moved_rows if moved[m0[i]] else still_rows)[d].append(row)
    print(f"{args.weights}: {len(pairs)} held-out warps, {args.n} keypoints, matches above "
          f"{args.threshold}; {args.share:.0%} of image 1's points moved by d px\n")
    print("| d (px) | moved: score left (median) | moved: still matched | "
          "unmoved: score left | unmoved: still matched |")
    print("|---|---|---|---|---|")
    for d in offsets:
        cells = []
        for rows in (moved_rows[d], still_rows[d]):
            a = np.array(rows, float)
            cells += [f"{np.median(a[:, 1] / a[:, 0]):.3f}", f"{100 * a[:, 2].mean():.1f}%"]
        print(f"| {d:g} | " + " | ".join(cells) + f" |   ({len(moved_rows[d])} moved)")
    print(f"\nKeypoint encoder output: norm {np.median(enc_norm):.3f} (median; descriptors are "
          f"unit vectors); moved by d px it changes by (median):")
    print("  " + ", ".join(f"{d:g} px: {np.median(enc_moves[d]):.4f}" for d in offsets))
    print(f"RootSIFT distance between the descriptors of ground-truth matches: median "
          f"{np.median(gt_dist):.3f}, quartiles {np.quantile(gt_dist, 0.25):.3f} / "
          f"{np.quantile(gt_dist, 0.75):.3f}")


if __name__ == "__main__":
    main()

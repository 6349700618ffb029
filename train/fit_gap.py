"""Does a run learn the task or fit its pool? The matching loss, in eval mode, of weights files on
sets of training pairs (a data seed's shard ranges: shards a run drew from, shards it never saw)
and on validation pairs of the unseen photos:

    $PY train/fit_gap.py --seed 2 --pairs 32 pool=104:140 fresh=610:618 val \\
        --weights shipped=weights/makegnn_rootsift.safetensors new=RUN/ema.safetensors

It prints each file's mean loss per set with its standard error, then each file minus the first,
paired over the same pairs. A set is NAME=A:B (pairs spread evenly over shards A..B-1 of seed
``--seed``'s cache, at ``--n`` keypoints) or ``val`` (the first pairs of ``train.py``'s
validation cache, at ``--val-n``). The loss is ``train.match_loss`` in f32 with 100 Sinkhorn
iterations at training's BCAS sampling ratio, one pair at a time, labels cut at
``--unmatched-px`` as in training; a weights file is LABEL=PATH (safetensors or checkpoint). A
loss that falls on the pool and not on fresh pairs is a run fitting its pairs: it needs more of
them, not more steps.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import train as T  # noqa: E402
from diagnostics import real_part  # noqa: E402
from eval import load_any  # noqa: E402


def shard_set(cache: str, seed: int, n: int, photos: list[str], first: int, end: int,
              count: int, unmatched_px: float) -> list[dict]:
    """``count`` pairs spread evenly over shards first..end-1 (every shard's pairs in order)."""
    total = (end - first) * D.SHARD
    picks = sorted({int(i) for i in np.linspace(0, total - 1, min(count, total))})
    by_shard: dict[int, list[int]] = {}
    for i in picks:
        by_shard.setdefault(first + i // D.SHARD, []).append(i % D.SHARD)
    out = []
    for s, js in by_shard.items():
        pairs = D.shard_pairs(D.load_shard(cache, s, seed, n, photos), unmatched_px)
        out += [real_part(pairs[j]) for j in js]
    return out


@torch.no_grad()
def pair_losses(model, pairs: list[dict]) -> np.ndarray:
    """The matching loss of each pair (NaN for a pair training would skip)."""
    model.eval()
    losses = []
    for pair in pairs:
        if min(len(pair["kpts0"]), len(pair["kpts1"])) < T.MIN_POINTS:
            losses.append(float("nan"))
            continue
        b = T.to_batch([pair])
        out = model(b, ratio=T.TRAIN_RATIO, sinkhorn_iters=100)
        losses.append(float(T.match_loss(out["log_p"], b["gt_matches0"], b["gt_matches1"])))
    return np.array(losses)


def mean_se(x: np.ndarray) -> str:
    x = x[np.isfinite(x)]
    return f"{x.mean():.3f} +- {x.std(ddof=1) / np.sqrt(len(x)):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", help="NAME=A:B (training shards) or val")
    ap.add_argument("--weights", nargs="+", required=True, metavar="LABEL=PATH")
    ap.add_argument("--seed", type=int, default=0, help="data seed of the training shards")
    ap.add_argument("--photos", choices=D.PHOTO_SETS, default="v4")
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--val-n", type=int, default=1024)
    ap.add_argument("--val-seed", type=int, default=1 + D.VAL_SEED_OFFSET)
    ap.add_argument("--pairs", type=int, default=32, help="pairs per set")
    ap.add_argument("--unmatched-px", type=float, default=D.UNMATCHED_PX)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cache = D.train_cache(args.n, args.seed, args.photos)
    photos = D.train_photos(photo_set=args.photos)
    sets = {}
    for spec in args.sets:
        if spec == "val":
            sets["val"] = [real_part(p) for p in D.load_pairs(
                D.val_cache(args.val_n, args.val_seed, "unseen"), args.val_seed, args.val_n,
                args.pairs, D.val_photos("unseen"), args.unmatched_px)]
            continue
        name, rng = spec.split("=", 1)
        a, b = (int(x) for x in rng.split(":"))
        sets[name] = shard_set(cache, args.seed, args.n, photos, a, b, args.pairs,
                               args.unmatched_px)
    names = list(sets)
    header = "| weights | " + " | ".join(args.sets) + " |\n|---|" + "---|" * len(names)
    print(f"eval-mode matching loss, {args.pairs} pairs a set (seed {args.seed} shards; val: "
          f"unseen photos at n={args.val_n})")
    print(header)
    losses = {}
    for w in args.weights:
        label, path = w.split("=", 1)
        model = load_any(path)
        losses[label] = {s: pair_losses(model, sets[s]) for s in names}
        print(f"| {label} | " + " | ".join(mean_se(losses[label][s]) for s in names) + " |",
              flush=True)
    first, *rest = losses
    if rest:
        print(f"\nminus {first}, paired over the same pairs (mean +- standard error):\n")
        print(header)
        for label in rest:
            print(f"| {label} | " + " | ".join(
                mean_se(losses[label][s] - losses[first][s]) for s in names) + " |")


if __name__ == "__main__":
    main()

"""Score candidate weights on validation pairs of the training photos against the NN + ratio test,
so the weights to ship are picked without the held-out sets.

    python train/pick.py --val-pairs 128 \
        step3000=weights/makegnn_rootsift.safetensors \
        ema=/work/.cache/runs/v4_ema/best_ema.safetensors \
        "mix=blend(weights/makegnn_rootsift.safetensors,/work/.cache/runs/v3_a/latest.safetensors,0.3)"

A candidate is LABEL=PATH (safetensors or training checkpoint) or LABEL=blend(A,B,W): the weights
(1 - W) * A + W * B, element-wise over every floating-point tensor (A and B must be the same
configuration, e.g. two snapshots of one run or a continuation and its start). Pairs: shards of
``--cache`` made with ``--val-seed`` (the validation pairs of ``train.py --seed 1``: its
``OUT/..._val`` cache, generated here when missing), counted exactly as ``train.py`` validates
(eval mode, both directions, predictions on ignored points left out). A candidate "dominates" the
ratio test when both its precision and its recall are higher. ``--write LABEL=OUT`` exports one
candidate as an f16 safetensors file (``export.save_model``).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import train as T  # noqa: E402
from eval import load_any  # noqa: E402
from export import save_model  # noqa: E402
from model import MaKeGNN  # noqa: E402

BLEND = re.compile(r"^blend\(([^,]+),([^,]+),([0-9.eE+-]+)\)$")


def blend(a: MaKeGNN, b: MaKeGNN, w: float) -> MaKeGNN:
    assert a.cfg == b.cfg, "blend of two different configurations"
    sa, sb = a.state_dict(), b.state_dict()
    a.load_state_dict({k: (1 - w) * sa[k] + w * sb[k] if sa[k].is_floating_point() else sa[k]
                       for k in sa})
    return a.eval()


def load_candidate(spec: str) -> MaKeGNN:
    m = BLEND.match(spec)
    if m:
        return blend(load_any(m.group(1)), load_any(m.group(2)), float(m.group(3)))
    return load_any(spec).eval()


def val_pairs(cache: str, seed: int, count: int, n: int) -> list[dict]:
    photos = D.train_photos()
    out: list[dict] = []
    for s in range((count + D.SHARD - 1) // D.SHARD):
        sh = D.load_shard(cache, s, seed, n, photos)
        out += [{k: sh[k][j] for k in D.ARRAY_KEYS} for j in range(D.SHARD)]
    return out[:count]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("candidates", nargs="+", help="LABEL=PATH or LABEL=blend(A,B,W)")
    ap.add_argument("--cache", default="/work/.cache/pairs/n512_s1_val")
    ap.add_argument("--val-seed", type=int, default=1 + 1_000_003)
    ap.add_argument("--val-pairs", type=int, default=128)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--write", default=None, metavar="LABEL=OUT")
    ap.add_argument("--name", default="makegnn-rootsift")
    ap.add_argument("--version", default=None, help="version metadata of --write")
    ap.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                    help="further metadata of --write (e.g. train_steps=5000), repeatable")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pairs = val_pairs(args.cache, args.val_seed, args.val_pairs, args.n)
    k = max(1, round(args.n * 128 / 1000))
    base = T.ratio_test_val(pairs)
    bp, br = base["val_ratio_precision"], base["val_ratio_recall"]
    print(f"{len(pairs)} validation pairs (seed {args.val_seed}), n={args.n}, k={k}")
    print("| candidate | precision | recall | P x R | matches/pair | dominates ratio test |")
    print("|---|---|---|---|---|---|")
    print(f"| NN + ratio 0.8 | {bp:.3f} | {br:.3f} | {bp * br:.3f} | - | - |")
    models = {}
    for c in args.candidates:
        label, spec = c.split("=", 1)
        model = load_candidate(spec)
        models[label] = model
        r = T.validate(model, pairs, k, 100)
        p, rc = r["val_precision"], r["val_recall"]
        print(f"| {label} | {p:.3f} | {rc:.3f} | {p * rc:.3f} | {r['val_matches']:.0f} | "
              f"{'yes' if p > bp and rc > br else 'no'} |", flush=True)
    if args.write:
        label, out = args.write.split("=", 1)
        save_model(models[label], out, f16=True, name=args.name,
                   version=args.version or label,
                   extra={"selected_by": "train/pick.py", **dict(m.split("=", 1) for m in args.meta)})
        print(f"wrote {out}")


if __name__ == "__main__":
    main()

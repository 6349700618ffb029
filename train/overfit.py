"""Overfit check: can a recipe drive the matching loss on 8 fixed pairs far below the floor of
real training? A recipe that cannot overfit 8 pairs is broken, whatever its compute.

    $PY train/overfit.py --recipe old --steps 150 --out /tmp/overfit_old.jsonl
    $PY train/overfit.py --steps 150 --out /tmp/overfit_new.jsonl      # the recipe's defaults

Every step is one optimizer step over all 8 pairs (gradients accumulated, as training does with
--accum 8), in training mode with BatchNorm statistics frozen after step 10. The pairs are
training pairs (data seed --seed) cut to their top --n keypoints by SIFT response (GT matches
whose partner falls outside the cut become ignored). ``--recipe old`` is the recipe of the files
shipped before this one: one Adam learning rate (--lr, 1e-4 by default here), the design's (docs/model.md) loss
(5 x the sum of the classification terms), no reparametrisation, no clipping.
Prints and writes (JSON lines) the mean matching loss over the 8 pairs per step, and the
attention entropy and matchability AUC on the same pairs at the start and the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data as D  # noqa: E402
import model as model_module  # noqa: E402
import train as T  # noqa: E402
from diagnostics import forward_diagnostics, summarise_entropy  # noqa: E402


def cut(pair: dict, n: int) -> dict:
    """The pair's real points, top n per image (rows are sorted by response already)."""
    p = T.real_part(pair)
    m0, m1 = min(n, len(p["kpts0"])), min(n, len(p["kpts1"]))
    out = dict(p)
    for keys, m in zip(D.POINT_KEYS, (m0, m1)):
        for k in keys:
            if k in p and not k.startswith("gt_"):
                out[k] = p[k][:m]
    g0 = p["gt_matches0"][:m0].astype(np.int64)
    g1 = p["gt_matches1"][:m1].astype(np.int64)
    out["gt_matches0"] = np.where(g0 >= m1, -2, g0)
    out["gt_matches1"] = np.where(g1 >= m0, -2, g1)
    out["nreal0"], out["nreal1"] = m0, m1
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    T.add_recipe_args(ap)
    ap.add_argument("--recipe", choices=["new", "old"], default="new")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="training pair cache (default: train.py's "
                    "for --seed at n 512, set v4)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.recipe == "old":
        args.lr = 1e-4 if args.lr == 3e-4 else args.lr
        args.lr_qk_mult, args.lr_bin, args.lr_scale = 1.0, args.lr, args.lr
        args.proj_reparam, args.attn_temp, args.qk_gain, args.clip = False, 0.0, 1.0, 0.0
        args.cross_identity = 0.0
        args.cls_weight, args.cls_reduce = 5.0, "sum"
    args.lr_temp = args.lr_temp if args.attn_temp > 0 else args.lr
    model_module.SINKHORN_GRAD_ITERS = 10
    T.set_loss_weights(args)
    cache = args.cache or D.train_cache(512, args.seed, "v4")
    pairs = [cut(p, args.n) for p in D.load_pairs(cache, args.seed, 512, args.pairs,
                                                   D.train_photos(photo_set="v4"))]
    model = T.build_model(args, T.make_config("paper", args.scale_ori))
    opt = T.build_optimizer(model, args)
    deep = T.deep_layers(args, len(model.bcas))
    model.train()
    rows = []

    def diag(tag: str) -> dict:
        dg = forward_diagnostics(T.plain_copy(model), pairs, T.TRAIN_RATIO)
        return {"at": tag, "attn_entropy": summarise_entropy(dg["attention_entropy"]),
                "matchability_auc": dg["matchability_auc"]}

    rows.append(diag("start"))
    t0 = time.time()
    for step in range(args.steps):
        if step == 10:
            T.set_train_mode(model, bn_frozen=True)
        lr = args.lr if args.recipe == "old" else args.lr * min(1.0, (step + 1) / 20)
        for g in opt.param_groups:
            g["lr"] = lr * g["lr_mult"]
        opt.zero_grad(set_to_none=True)
        lm = lc = 0.0
        for p in pairs:
            b = T.to_batch([p])
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out = model(b, ratio=T.TRAIN_RATIO, sinkhorn_iters=100, deep=deep)
                loss, parts = T.compute_loss(out, b)
            (loss / len(pairs)).backward()
            lm += parts["loss_match"] / len(pairs)
            lc += parts["loss_cls"] / len(pairs)
        if args.clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        opt.step()
        row = {"step": step + 1, "loss_match": lm, "loss_cls": lc, "s": time.time() - t0}
        rows.append(row)
        if (step + 1) % 10 == 0:
            print(json.dumps(row), flush=True)
    rows.append(diag("end"))
    print(json.dumps(rows[0]))
    print(json.dumps(rows[-1]))
    if args.out:
        with open(args.out, "w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()

"""Probe: does a fine position code let the network reject 3-5 px near misses?

The shipped network's keypoint encoding barely changes for a 4 px move (`position_sensitivity.py`),
so it cannot tell a 3-5 px near miss from a match by position. This probe fine-tunes a weights file
with the 3-5 px band labelled unmatched (`--unmatched-px 3` in `train.py`), with (--fourier F) or
without (--fourier 0, the control) a zero-initialised linear branch that adds
W [sin, cos](2 pi 2^k p), k < F, per axis of the normalised position, to the keypoint encoding
(with F = 7 the finest wavelength is about 7 px at 640x480). Both arms see the same pairs in the
same order. It then runs `near_misses.py` (thresholds 0.7 and 0.8, 100 warps) and
`position_sensitivity.py` (30 warps) on the weight average. Not part of the recipe: the engine has
no such branch, and a probe's weights are not exportable.

    python train/data.py gen --out "$MAKEGNN_CACHE/pairs/n512_s0_p4_d2" --n 512 --photos v4 \
        --shards 0:80 --jobs 2
    python train/probe_position_code.py --fourier 7 --out RUNS/probe_f7 --steps 150
    python train/probe_position_code.py --fourier 0 --out RUNS/probe_f0 --steps 150
"""
import argparse
import math
import os
import sys
import time
from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa
import eval as E  # noqa
import model as M  # noqa
import train as T  # noqa


class FourierKenc(nn.Module):
    def __init__(self, base, freqs, dim=128):
        super().__init__()
        self.base = base
        self.register_buffer("f", 2 * math.pi * (2.0 ** torch.arange(freqs)))
        self.lin = nn.Linear(4 * freqs, dim)
        nn.init.zeros_(self.lin.weight)
        nn.init.zeros_(self.lin.bias)

    def forward(self, x):
        a = x[..., :2, None] * self.f  # (..., 2, F)
        phi = torch.cat([a.sin(), a.cos()], -1).flatten(-2)
        return self.base(x) + self.lin(phi)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--weights",
                    default=os.path.join(here, "..", "weights", "makegnn_rootsift.safetensors"))
    ap.add_argument("--fourier", type=int, default=7, help="frequencies per axis (0: control)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=3e-5)
    ap.add_argument("--lr-fourier", type=float, default=1e-3)
    ap.add_argument("--shards", type=int, default=80, help="training shards of n512 seed 0, v4")
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--eval-only", action="store_true", help="evaluate OUT/ema.pt only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    os.makedirs(args.out, exist_ok=True)
    model = E.load_any(args.weights)
    if args.fourier > 0:
        model.kenc = FourierKenc(model.kenc, args.fourier)
    ema = T.WeightEMA(model, 0.99)
    ck = os.path.join(args.out, "ema.pt")
    if not args.eval_only:
        M.SINKHORN_GRAD_ITERS = 10
        T.CLS_WEIGHT, T.CLS_REDUCE, T.DEEP_WEIGHT = 1.0, "mean", 1.0
        deep = tuple(M.exit_layers(len(model.bcas)))
        # train.py's pool of the first --shards shards, real points, the 3-5 px band unmatched
        pool = T.Pool(SimpleNamespace(init_shards=args.shards, phase_start=0, accum=8,
                                      reuse=float("inf"), cache=D.train_cache(512, 0, "v4"),
                                      seed=0, n=512, unmatched_px=3.0),
                      D.train_photos(photo_set="v4"))
        pool.ensure(0)
        new = [p for n, p in model.named_parameters() if n.startswith("kenc.lin.")]
        old = [p for n, p in model.named_parameters() if not n.startswith("kenc.lin.")]
        groups = [{"params": old, "lr": args.lr}]
        if new:
            groups.append({"params": new, "lr": args.lr_fourier})
        opt = torch.optim.Adam(groups)
        base_lr = [g["lr"] for g in opt.param_groups]
        rng = np.random.default_rng(0)
        t0 = time.time()
        hist = []
        for step in range(args.steps):
            w = min(1.0, (step + 1) / 20)
            for g, b in zip(opt.param_groups, base_lr):
                g["lr"] = b * w
            T.set_train_mode(model, True)
            opt.zero_grad(set_to_none=True)
            lm_acc, n = 0.0, 0
            for i in rng.integers(0, len(pool), 8):
                pair = pool.get(int(i))
                if min(len(pair["kpts0"]), len(pair["kpts1"])) < T.MIN_POINTS:
                    continue
                batch = T.to_batch([pair])
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    out = model(batch, ratio=T.TRAIN_RATIO, sinkhorn_iters=100, deep=deep)
                    loss, parts = T.compute_loss(out, batch)
                if torch.isfinite(loss):
                    (loss / 8).backward()
                    lm_acc += parts["loss_match"]
                    n += 1
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            ema.update(model)
            hist.append(lm_acc / max(1, n))
            if (step + 1) % 10 == 0:
                wn = float(model.kenc.lin.weight.detach().norm()) if args.fourier else 0.0
                print(f"step {step + 1} loss_match {np.mean(hist[-10:]):.4f} "
                      f"fourier_w {wn:.4f} {(time.time() - t0) / (step + 1):.1f} s/step",
                      flush=True)
            if (step + 1) % 50 == 0:
                torch.save(ema.state, ck)
        torch.save(ema.state, ck)
    model.load_state_dict({**model.state_dict(), **torch.load(ck)})
    model.eval()
    # the two scripts' own main(), with this model in place of the file of --weights
    E.load_any = lambda path: model
    import near_misses
    import position_sensitivity
    for th in ("0.7", "0.8"):
        sys.argv = ["near_misses", "--weights", "probe", "--pairs", "100", "--threshold", th,
                    "--threads", str(args.threads)]
        near_misses.main()
        sys.stdout.flush()
    sys.argv = ["position_sensitivity", "--weights", "probe", "--pairs", "30", "--threads",
                str(args.threads), "--offsets", "2,4,8,16,32,64"]
    position_sensitivity.main()


if __name__ == "__main__":
    main()

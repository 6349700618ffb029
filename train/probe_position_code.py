"""Probe: does a fine position code, local context or SIFT geometry let the network reject
its wrong matches?

The shipped network's keypoint encoding barely changes for a 4 px move (`position_sensitivity.py`),
so it cannot tell a 3-5 px near miss from a match by position. This probe fine-tunes a weights file
with the 3-5 px band labelled unmatched (`--unmatched-px 3` in `train.py`) with one of two
position branches, or none (the control); every arm sees the same pairs in the same order.

- `--fourier F`: an absolute code, a zero-initialised linear branch that adds
  W [sin, cos](2 pi 2^k p), k < F, per axis of the normalised position, to the keypoint encoding
  (with F = 7 the finest wavelength is about 7 px at 640x480).
- `--relpos R`: a relative code in the ICA self-attention (rotary, as LightGlue has): each head's
  logit gains (W_a x_i)^T Rot(p_j - p_i) (W_b x_j) / sqrt(d), R dims per head, R / 2 fixed
  frequencies per head with random directions and wavelengths log-spaced from 8 to 512 px (at
  640x480); W_a starts at zero, so the arm starts as the file it fine-tunes. A point can then
  attend to its neighbours by where they lie relative to it, which an absolute code cannot give.
- `--local BETA`: a locality term in the ICA self-attention (``LocalSelfAttention``).
- `--scale-ori`: the keypoint encoder also reads each keypoint's SIFT size and orientation
  (``model.Config.encoder_scale_ori``) through three zero-initialised input columns of its first
  layer (``GeomKenc``), at `--lr-new`; `geometry_consistency.py` measures what those inputs
  could tell.

It then prints the attention entropy per block kind (`diagnostics.py`, 16 validation pairs) and
runs `near_misses.py` (thresholds 0.7 and 0.8, 100 warps), `position_sensitivity.py` (30
warps) and `pick.py`'s validation (`--val-pairs`, recall at the ratio test's precision) on the
weight average. Not part of the recipe: the engine has neither branch, and a probe's weights are
not exportable. `OUT/probe.pt` (model, optimizer, average, step) is written every 50 steps;
`--resume` continues from it.

    python train/data.py gen --out "$MAKEGNN_CACHE/pairs/n512_s0_p4_d2" --n 512 --photos v4 \
        --shards 0:80 --jobs 2
    python train/probe_position_code.py --fourier 7 --out RUNS/probe_f7 --steps 150 --draw stream
    python train/probe_position_code.py --out RUNS/probe_f0 --steps 150 --draw stream
    # the relative code against its control, 500 steps on 1280 pairs of data seed 1
    python train/data.py gen --out "$MAKEGNN_CACHE/pairs/n512_s1_p4_d2" --n 512 --seed 1 \
        --photos v4 --shards 0:80 --jobs 2
    ARGS="--steps 500 --data-seed 1 --lr 8e-5 --cosine --val-pairs 128"
    python train/probe_position_code.py --relpos 16 --out RUNS/probe_r16 $ARGS
    python train/probe_position_code.py --out RUNS/probe_ctrl $ARGS
    # the locality term from the shipped file, against its control, 300 steps on 1280 pairs it
    # never saw (shards 2432-2511 of train.py's half-full-noise seed-2 cache); the three arms
    # were run at the same time, one thread each
    ARGS="--steps 300 --data-seed 2 --full-noise 0.5 --first-shard 2432 --shards 80 --draw stream
          --lr 5e-5 --lr-new 1e-2 --cosine --val-pairs 128 --threads 1"
    python train/probe_position_code.py --out RUNS/local_ctrl $ARGS
    python train/probe_position_code.py --local 0 --out RUNS/local0 $ARGS
    python train/probe_position_code.py --local 0.5 --out RUNS/local05 $ARGS
    # SIFT size and orientation inputs from the shipped file, against a control, on the same
    # pairs (the shards must be made by a data.py that keeps kscale/kori); run side by side
    ARGS="--steps 300 --data-seed 2 --full-noise 0.5 --first-shard 2432 --shards 80 --draw stream
          --lr 5e-5 --cosine --val-pairs 128 --threads 1"
    python train/probe_position_code.py --out RUNS/so_ctrl $ARGS
    python train/probe_position_code.py --scale-ori --lr-new 1e-3 --out RUNS/so3 $ARGS
    python train/probe_position_code.py --scale-ori --lr-new 1e-2 --out RUNS/so2 $ARGS
"""
import argparse
import dataclasses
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


# pixels per unit of the normalised position (model.normalize_keypoints) in a 640-px-wide image,
# the scale at which the position terms' wavelengths and widths are set
UNIT_PX = 0.7 * 640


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


class GeomKenc(nn.Module):
    """``base`` (the file's keypoint encoder, which reads x, y) plus a zero-initialised linear
    map of ``model.keypoint_geometry``'s (log size, cos, sin) into its first layer, before the
    BatchNorm: with ``Config.encoder_scale_ori`` the encoder's input is [x, y, geometry], and
    the branch is the three input columns that config's first layer adds. At zero the arm is
    the file it fine-tunes."""

    def __init__(self, base):
        super().__init__()
        self.base = base
        first = base.lins[0]
        self.geo = nn.Linear(3, first.out_features, bias=False)
        nn.init.zeros_(self.geo.weight)
        self.width = first.in_features

    def forward(self, x):
        b = self.base
        h = b.lins[0](x[..., :self.width]) + self.geo(x[..., self.width:])
        for i, lin in enumerate(b.lins):
            if i > 0:
                h = lin(h)
            if i < len(b.bns):
                h = torch.relu(b.bns[i](h))
        return h


def add_scale_ori(model):
    """The ``--scale-ori`` arm: the encoder reads SIFT sizes and orientations through
    ``GeomKenc``."""
    model.cfg = dataclasses.replace(model.cfg, encoder_scale_ori=True)
    model.kenc = GeomKenc(model.kenc)


class RelPosSelfAttention(nn.Module):
    """``base`` (an ``Attention``) plus the relative-position logit term of ``--relpos``; the
    positions of the image being attended come from ``slot["p"]`` (B, n, 2), normalised."""

    def __init__(self, base, dims, slot, rng):
        super().__init__()
        self.base, self.slot = base, slot
        h, dim = base.heads, base.q.in_features
        nf = dims // 2
        self.a = nn.Linear(dim, h * dims)
        self.b = nn.Linear(dim, h * dims)
        nn.init.zeros_(self.a.weight)
        nn.init.zeros_(self.a.bias)
        # wavelengths 8 .. 512 px in normalised units (0.7 x 640 px = 1)
        lam = np.geomspace(8.0, 512.0, nf) / UNIT_PX
        ang = rng.uniform(0, 2 * np.pi, (h, nf))
        om = (2 * np.pi / lam)[None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        self.register_buffer("omega", torch.tensor(om, dtype=torch.float32))  # (h, nf, 2)

    def rotated(self, lin, x, theta):
        b, n, _ = x.shape
        h, nf = self.omega.shape[:2]
        z = lin(x).view(b, n, h, nf, 2).transpose(1, 2).float()  # (B, h, n, nf, 2)
        c, s = theta.cos(), theta.sin()
        return torch.stack([z[..., 0] * c - z[..., 1] * s, z[..., 0] * s + z[..., 1] * c],
                           -1).flatten(-2)

    def forward(self, x, y, w):
        d = x.shape[-1] // self.base.heads
        theta = torch.einsum("bnc,hfc->bhnf", self.slot["p"].float(), self.omega)
        qa = self.rotated(self.a, x, theta)
        kb = self.rotated(self.b, y, theta)
        return self.base(x, y, w, bias=torch.einsum("bhnd,bhmd->bhnm", qa, kb) / math.sqrt(d))


class LocalSelfAttention(nn.Module):
    """``base`` (an ``Attention``) plus the locality term of ``--local``: head h's logits gain
    -beta_h |p_i - p_j|^2 / sigma_h^2, sigma_h = 16, 32, 64, 128 px (at 640x480) for heads 0-3
    (16 x 2^h in general), beta_h learnable from ``init``; beta_h = 0.5 weighs the attention by a
    Gaussian of standard deviation sigma_h over the offset. Positions as for ``--relpos``."""

    def __init__(self, base, init, slot):
        super().__init__()
        self.base, self.slot = base, slot
        h = base.heads
        sig = 16.0 * 2.0 ** np.arange(h) / UNIT_PX
        self.register_buffer("inv_sig2", torch.tensor(1.0 / sig ** 2, dtype=torch.float32))
        self.beta = nn.Parameter(torch.full((h,), float(init)))

    def forward(self, x, y, w):
        p = self.slot["p"].float()
        d2 = torch.cdist(p, p).square()  # (B, n, n)
        coef = (self.beta * self.inv_sig2)[None, :, None, None]
        return self.base(x, y, w, bias=-coef * d2[:, None])


def add_relpos(model, dims):
    """Every ICA self-attention gains the ``--relpos`` term."""
    rng = np.random.default_rng(0)
    add_self_term(model, lambda base, slot: RelPosSelfAttention(base, dims, slot, rng))


def add_local(model, init):
    """Every ICA self-attention gains the ``--local`` term."""
    add_self_term(model, lambda base, slot: LocalSelfAttention(base, init, slot))


def add_self_term(model, wrap):
    """Every ICA self-attention becomes ``wrap(attention, slot)``; the model records the
    normalised positions of both images as each forward encodes them (image 0, then image 1),
    and ``slot["p"]`` holds those of the image being attended."""
    slot = {"ps": []}
    encode, forward = model.encode, model.forward

    def enc(p, desc, scores, geom=None):
        slot["ps"].append(p)
        return encode(p, desc, scores, geom)

    def fwd_model(*a, **kw):
        slot["ps"] = []
        return forward(*a, **kw)

    model.encode, model.forward = enc, fwd_model
    for layer in model.ica:
        layer.self_attn.attn = wrap(layer.self_attn.attn, slot)

        def fwd(f0, f1, layer=layer):
            slot["p"] = slot["ps"][0]
            s0 = layer.self_attn(f0, f0)
            slot["p"] = slot["ps"][1]
            s1 = layer.self_attn(f1, f1)
            return layer.cross_attn(s0, s1), layer.cross_attn(s1, s0)

        layer.forward = fwd


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--weights",
                    default=os.path.join(here, "..", "weights", "makegnn_rootsift.safetensors"))
    ap.add_argument("--fourier", type=int, default=0, help="frequencies per axis (0: none)")
    ap.add_argument("--relpos", type=int, default=0, help="rotary dims per head (0: none)")
    ap.add_argument("--local", type=float, default=None, metavar="BETA",
                    help="locality term in the ICA self-attention, beta starting at BETA")
    ap.add_argument("--scale-ori", action="store_true",
                    help="the encoder also reads SIFT size and orientation (zero-initialised)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=3e-5)
    ap.add_argument("--lr-new", "--lr-fourier", type=float, default=1e-3,
                    help="learning rate of the branch's weights")
    ap.add_argument("--cosine", action="store_true",
                    help="cosine to 5%% of both rates at --steps (default: constant)")
    ap.add_argument("--shards", type=int, default=80, help="training shards of n512, v4")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the training pairs")
    ap.add_argument("--first-shard", type=int, default=0, help="first training shard")
    ap.add_argument("--full-noise", type=D.noise_share, default=0.0,
                    help="the training pairs' share of full-strength noise (train.py's)")
    ap.add_argument("--draw", choices=["step", "stream"], default="step",
                    help="pairs of a step: seeded by the step, or the next of one seed-0 stream")
    ap.add_argument("--val-pairs", type=int, default=0, help="pick.py validation pairs (0: skip)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resume", action="store_true", help="continue from OUT/probe.pt")
    ap.add_argument("--eval-only", action="store_true", help="evaluate OUT/ema.pt only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    os.makedirs(args.out, exist_ok=True)
    model = E.load_any(args.weights)
    if args.fourier > 0:
        model.kenc = FourierKenc(model.kenc, args.fourier)
    if args.relpos > 0:
        add_relpos(model, args.relpos)
    if args.local is not None:
        add_local(model, args.local)
    if args.scale_ori:
        add_scale_ori(model)
    ema = T.WeightEMA(model, 0.99)
    ck = os.path.join(args.out, "ema.pt")
    state = os.path.join(args.out, "probe.pt")

    def is_new(name):
        return (name.startswith("kenc.lin.") or ".attn.a." in name or ".attn.b." in name
                or name.endswith(".attn.beta") or name.startswith("kenc.geo."))

    if not args.eval_only:
        M.SINKHORN_GRAD_ITERS = 10
        T.CLS_WEIGHT, T.CLS_REDUCE, T.DEEP_WEIGHT = 1.0, "mean", 1.0
        deep = tuple(M.exit_layers(len(model.bcas)))
        # train.py's pool of --shards shards from --first-shard, real points, the 3-5 px band
        # unmatched
        cache = D.train_cache(512, args.data_seed, "v4", args.full_noise)
        pool = T.Pool(SimpleNamespace(init_shards=args.shards, phase_start=0, accum=8,
                                      reuse=float("inf"), cache=cache, seed=args.data_seed,
                                      n=512, unmatched_px=3.0, first_shard=args.first_shard,
                                      full_noise=args.full_noise),
                      D.train_photos(photo_set="v4"))
        pool.ensure(0)
        new = [p for n, p in model.named_parameters() if is_new(n)]
        old = [p for n, p in model.named_parameters() if not is_new(n)]
        groups = [{"params": old, "lr": args.lr}]
        if new:
            groups.append({"params": new, "lr": args.lr_new})
        opt = torch.optim.Adam(groups)
        base_lr = [g["lr"] for g in opt.param_groups]
        start, hist = 0, []
        if args.resume and os.path.exists(state):
            st = torch.load(state, weights_only=False)
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["opt"])
            ema.state = st["ema"]
            start, hist = st["step"], st["hist"]
            print(f"resumed at step {start}", flush=True)
        # bf16 where the CPU multiplies it natively (train.py's --amp auto), else f32
        bf16 = T.cpu_has_bf16()
        rng = np.random.default_rng(0)
        for _ in range(start if args.draw == "stream" else 0):
            rng.integers(0, len(pool), 8)
        t0 = time.time()
        for step in range(start, args.steps):
            w = min(1.0, (step + 1) / 20)
            if args.cosine:
                w *= 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / args.steps))
            for g, b in zip(opt.param_groups, base_lr):
                g["lr"] = b * w
            T.set_train_mode(model, True)
            opt.zero_grad(set_to_none=True)
            lm_acc, n = 0.0, 0
            # the same pairs for every arm, drawn per step or from one stream
            if args.draw == "step":
                rng = np.random.default_rng(step)
            for i in rng.integers(0, len(pool), 8):
                pair = pool.get(int(i))
                if min(len(pair["kpts0"]), len(pair["kpts1"])) < T.MIN_POINTS:
                    continue
                batch = T.to_batch([pair])
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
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
                wn = float(sum(p.detach().norm() ** 2 for p in new) ** 0.5) if new else 0.0
                beta = " ".join(",".join(f"{b:.3f}" for b in p.detach().tolist())
                                for n, p in model.named_parameters() if n.endswith(".beta"))
                print(f"step {step + 1} loss_match {np.mean(hist[-10:]):.4f} "
                      f"branch_w {wn:.4f} {(time.time() - t0) / (step + 1 - start):.1f} s/step"
                      + (f" beta {beta}" if beta else ""), flush=True)
            if (step + 1) % 50 == 0 or step + 1 == args.steps:
                torch.save(ema.state, ck)
                torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                            "ema": ema.state, "step": step + 1, "hist": hist}, state)
    model.load_state_dict({**model.state_dict(), **torch.load(ck)})
    model.eval()
    # the scripts' own main(), with this model in place of the file of --weights
    E.load_any = lambda path: model
    import diagnostics
    val_seed = 1 + D.VAL_SEED_OFFSET  # train.py's and pick.py's validation pairs
    vp = D.load_pairs(D.val_cache(1024, val_seed, "unseen"), val_seed, 1024, 16,
                      D.val_photos("unseen"))
    ent = diagnostics.summarise_entropy(
        diagnostics.forward_diagnostics(model, vp)["attention_entropy"])
    print("attention entropy / log(keys), 16 validation pairs:",
          " ".join(f"{k}={v:.4f}" for k, v in ent.items()), flush=True)
    import near_misses
    import pick
    import position_sensitivity
    for th in ("0.7", "0.8"):
        sys.argv = ["near_misses", "--weights", "probe", "--pairs", "100", "--threshold", th,
                    "--threads", str(args.threads)]
        near_misses.main()
        sys.stdout.flush()
    sys.argv = ["position_sensitivity", "--weights", "probe", "--pairs", "30", "--threads",
                str(args.threads), "--offsets", "2,4,8,16,32,64"]
    position_sensitivity.main()
    if args.val_pairs:
        pick.load_any = lambda path: model
        sys.argv = ["pick", "--val-pairs", str(args.val_pairs), "--rp", "probe=probe"]
        pick.main()


if __name__ == "__main__":
    main()

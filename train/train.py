"""Train MaKeGNN (or the SuperGlue-config baseline) on random-homography pairs, on CPU.

    python train/train.py --config paper --steps 450 --out train/runs/makegnn
    python train/train.py --config paper --steps 450 --out train/runs/makegnn --resume

The recipe (train/README.md "The recipe"): each optimizer step accumulates the gradients of
``--accum`` single pairs, each at its own real point count; loss L_match + CLS_WEIGHT x the mean
over BCAS layers of L_cls; Adam with per-group learning rates, warmup and a cosine on the global
step, gradient clipping; the final projection and the attention temperatures reparametrised
(folded on export); weight EMA. Data: train/data.py pairs in a shard cache (``--cache``), written
ahead by a second process, each pair reused ``--reuse`` times on average. Every ``--val-every``
steps: validation on unseen photos against the ratio test plus learning diagnostics
(train/diagnostics.py), logged to OUT/log.jsonl. Checkpoints (every ``--ckpt-minutes``) hold model,
optimizer, step, config, RNG states, log, EMA and initial weights; ``--resume`` continues exactly
(the data schedule is a function of the step and every pair is a pure function of its index).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np
import torch

torch.set_num_threads(1)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import cv2  # noqa: E402

cv2.setNumThreads(1)

import data as D  # noqa: E402
from diagnostics import forward_diagnostics, group_norms, group_of, real_part  # noqa: E402
from diagnostics import summarise_entropy  # noqa: E402
from eval import nn_match  # noqa: E402
from export import file_metadata, load_model, save_model  # noqa: E402
import model as model_module  # noqa: E402
from model import DEFAULT_THRESHOLD, Config, MaKeGNN, exit_layers  # noqa: E402

EPS = 1e-6
DEVICE = torch.device("cpu")  # --device
TRAIN_RATIO = 128 / 1000  # BCAS sampling ratio in training (docs/model.md)
SERVICE_RATIO = 128 / 2000  # the service's default, used by validation
MIN_POINTS = 16  # training skips a pair with fewer real keypoints in either image


def make_config(name: str, scale_ori: bool = False) -> Config:
    cfg = Config.superglue() if name == "superglue" else Config.paper()
    return dataclasses.replace(cfg, encoder_scale_ori=scale_ori)


def to_batch(pairs: list[dict]) -> dict:
    """Stack pairs into a batch (they must have the same point counts; training passes one real
    pair at a time, ``real_part``)."""
    out = {}
    for k in ["kpts0", "kpts1", "desc0", "desc1", "scores0", "scores1"] + model_module.GEOMETRY_KEYS:
        if k in pairs[0]:
            out[k] = torch.from_numpy(np.stack([p[k] for p in pairs]).astype(np.float32))
    for k in ["gt_matches0", "gt_matches1"]:
        out[k] = torch.from_numpy(np.stack([p[k] for p in pairs]).astype(np.int64))
    size = torch.tensor([[D.WIDTH, D.HEIGHT]] * len(pairs), dtype=torch.float32)
    out["size0"], out["size1"] = size, size.clone()
    return {k: v.to(DEVICE) for k, v in out.items()}


def match_loss(log_p: torch.Tensor, gt0: torch.Tensor, gt1: torch.Tensor,
               weight0: torch.Tensor | None = None) -> torch.Tensor:
    """-mean_GT w_i log P_ij - 1/2 mean_{unmatched A} log P_i,dust - 1/2 mean_{unmatched B} log P_dust,j,
    per pair, averaged over the batch (a term with no members contributes 0). ``weight0`` (B, N0)
    weighs each point of A's correspondence term (default 1: the plain mean)."""
    losses = []
    for b in range(log_p.shape[0]):
        lp = log_p[b]
        g0, g1 = gt0[b], gt1[b]
        loss = lp.new_zeros(())
        pos = torch.nonzero(g0 >= 0).squeeze(1)
        if len(pos):
            terms = lp[pos, g0[pos]]
            if weight0 is not None:
                terms = terms * weight0[b, pos]
            loss = loss - terms.mean()
        un0 = torch.nonzero(g0 == -1).squeeze(1)
        if len(un0):
            loss = loss - 0.5 * lp[un0, -1].mean()
        un1 = torch.nonzero(g1 == -1).squeeze(1)
        if len(un1):
            loss = loss - 0.5 * lp[-1, un1].mean()
        losses.append(loss)
    return torch.stack(losses).mean()


def missed_by_mnn(desc0: torch.Tensor, desc1: torch.Tensor, gt0: torch.Tensor) -> torch.Tensor:
    """(B, N0) bool: the ground-truth correspondences (i, gt0_i) that the descriptors' mutual
    nearest neighbour (``eval.nn_match``, the baseline eval.py reports) does not give."""
    found = [nn_match(d0.detach().float().cpu().numpy(), d1.detach().float().cpu().numpy(), None,
                      True) for d0, d1 in zip(desc0, desc1)]
    mnn = torch.from_numpy(np.stack(found)).to(gt0.device)
    return (gt0 >= 0) & (mnn != gt0)


def balanced_bce(gamma: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """1/2 mean over matchable of -log g + 1/2 mean over non-matchable of -log(1-g); ignored skipped.
    Pooled over the batch and both images (the caller concatenates them)."""
    pos, neg = gt >= 0, gt == -1
    loss = gamma.new_zeros(())
    if pos.any():
        loss = loss - 0.5 * torch.log(gamma[pos].clamp_min(EPS)).mean()
    if neg.any():
        loss = loss - 0.5 * torch.log((1 - gamma[neg]).clamp_min(EPS)).mean()
    return loss


CLS_WEIGHT, CLS_REDUCE = 1.0, "mean"  # --cls-weight, --cls-reduce
DEEP_WEIGHT = 0.0  # --deep-weight
MISSED_WEIGHT = 1.0  # --missed-weight


def compute_loss(out: dict, batch: dict) -> tuple[torch.Tensor, dict]:
    """L_match + CLS_WEIGHT x (mean or sum over BCAS layers of L_cls) + DEEP_WEIGHT x the mean
    L_match of the intermediate assignments (``log_p_layers``, deep supervision), each L_match with
    the correspondences mutual NN misses weighted MISSED_WEIGHT (1: plain). the design's (docs/model.md) loss is weight
    5 with the sum (30 x one layer's L_cls); the recipe averages the layers at weight 1, so the
    near-chance classification terms no longer swamp the matching loss's gradient."""
    gt0, gt1 = batch["gt_matches0"], batch["gt_matches1"]
    w0 = None
    if MISSED_WEIGHT != 1.0:
        missed = missed_by_mnn(batch["desc0"], batch["desc1"], gt0)
        w0 = 1.0 + (MISSED_WEIGHT - 1.0) * missed.to(out["log_p"].dtype)
    lm = match_loss(out["log_p"], gt0, gt1, w0)
    ld = [match_loss(lp, gt0, gt1, w0) for lp in out.get("log_p_layers", [])]
    ldeep = torch.stack(ld).mean() if ld else lm.new_zeros(())
    gt_cat = torch.cat([gt0, gt1], 1)
    lc = [balanced_bce(torch.cat([g0, g1], 1), gt_cat) for g0, g1 in out["gammas"]]
    if lc:
        lcls = torch.stack(lc).mean() if CLS_REDUCE == "mean" else torch.stack(lc).sum()
    else:
        lcls = lm.new_zeros(())
    parts = {"loss_match": lm.item(), "loss_cls": lcls.item()}
    if ld:
        parts["loss_deep"] = ldeep.item()
    return lm + CLS_WEIGHT * lcls + DEEP_WEIGHT * ldeep, parts


def match_counts(pred0: torch.Tensor, gt0: torch.Tensor) -> tuple[int, int, int]:
    """(correct, predicted with a known label, GT matches): precision = correct / predicted,
    recall = correct / GT. Predictions on ignored points are not counted."""
    has = pred0 >= 0
    known = has & (gt0 != -2)
    correct = has & (pred0 == gt0)
    return int(correct.sum()), int(known.sum()), int((gt0 >= 0).sum())


def lr_at(args, step: int) -> float:
    if args.lr_schedule == "constant":
        return args.lr
    # linear warm-up for warmup steps, then cosine from lr to lr * lr_min_ratio at --steps; a
    # phase (--phase-start S) runs its own warm-up and cosine from global step S
    step -= args.phase_start
    steps = args.steps - args.phase_start
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    t = min(1.0, (step - args.warmup) / max(1, steps - args.warmup))
    return args.lr * (args.lr_min_ratio + (1 - args.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def _generate(cache: str, start: int, end: int, seed: int, n: int, photos: list[str],
              full_noise: float) -> None:
    """Background process: write shards start..end-1 in order (skipping valid ones)."""
    cv2.setNumThreads(1)
    for s in range(start, end):
        D.load_shard(cache, s, seed, n, photos, full_noise)


class Pool:
    """Growing pool of cached pairs: shards_at(step) shards, from --first-shard on, are
    available at a step. With ``--gen-process`` a second process writes the shards ahead of the
    steps (one core generates while the other trains); otherwise the training process generates
    them when due."""

    def __init__(self, args, photos):
        self.args, self.photos = args, photos
        self.shards: list[list[dict]] = []  # per shard its pairs, real points, labels re-cut
        self.gen_time = 0.0
        self.gen_pairs = 0
        self.wait_time = 0.0
        self.proc = None

    def shards_at(self, step: int) -> int:
        a = self.args
        return a.init_shards + int((max(0, step - a.phase_start) * a.accum) // (D.SHARD * a.reuse))

    def start_generator(self) -> None:
        import multiprocessing as mp

        a = self.args
        end = self.shards_at(a.steps) + 1
        ctx = mp.get_context("fork")
        self.proc = ctx.Process(target=_generate,
                                args=(a.cache, a.first_shard, a.first_shard + end, a.seed, a.n,
                                      self.photos, a.full_noise), daemon=True)
        self.proc.start()

    def ensure(self, step: int) -> None:
        while len(self.shards) < self.shards_at(step):
            s = self.args.first_shard + len(self.shards)
            t = time.time()
            if self.proc is not None:
                a = self.args
                while not D.shard_ready(a.cache, s, a.seed, a.n, a.full_noise):
                    if not self.proc.is_alive() and not D.shard_ready(a.cache, s, a.seed, a.n,
                                                                      a.full_noise):
                        raise RuntimeError("the pair generator process died")
                    time.sleep(0.2)
                self.wait_time += time.time() - t
            existed = os.path.exists(D.shard_path(self.args.cache, s))
            shard = D.load_shard(self.args.cache, s, self.args.seed, self.args.n, self.photos,
                                 self.args.full_noise)
            self.shards.append([real_part(p)
                                for p in D.shard_pairs(shard, self.args.unmatched_px)])
            if not existed:
                self.gen_time += time.time() - t
                self.gen_pairs += D.SHARD

    def get(self, i: int) -> dict:
        return self.shards[i // D.SHARD][i % D.SHARD]

    def __len__(self):
        return len(self.shards) * D.SHARD


def batchnorms(model: torch.nn.Module) -> list[torch.nn.BatchNorm1d]:
    return [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]


def set_train_mode(model: torch.nn.Module, bn_frozen: bool) -> None:
    """Training mode; with bn_frozen, every BatchNorm normalises with its running statistics
    (exactly what inference does after folding) and only its affine part keeps learning."""
    model.train()
    if bn_frozen:
        for bn in batchnorms(model):
            bn.eval()


@torch.no_grad()
def estimate_bn_stats(model, pool: Pool, count: int, k: int, sinkhorn_iters: int) -> None:
    """Precise BatchNorm: replace the running statistics by their exact average over `count`
    pool pairs (one forward each in training mode, momentum None = cumulative average)."""
    bns = batchnorms(model)
    saved = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    model.train()
    for i in range(min(count, len(pool))):
        pair = pool.get(i)
        if min(len(pair["kpts0"]), len(pair["kpts1"])) >= MIN_POINTS:
            model(to_batch([pair]), ratio=TRAIN_RATIO, k=k, sinkhorn_iters=sinkhorn_iters)
    for bn, m in zip(bns, saved):
        bn.momentum = m


@torch.no_grad()
def validate_sweep(model, pairs: list[dict], ratio: float, sinkhorn_iters: int,
                   thresholds: list[float]) -> dict[float, dict]:
    """Eval-mode (inference) precision, recall and matches per pair on fixed validation pairs
    (training photos, another data seed: never the held-out evaluation sets) at each match
    threshold, from one forward pass per pair: a mutual match passes t iff its score > t, as in
    ``model.extract_matches``, and the mutual check does not depend on t. The train/eval mode of
    every module is restored."""
    was_training = model.training
    modes = [m.training for m in model.modules()]
    model.eval()
    acc = {t: [0, 0, 0, 0] for t in thresholds}
    for pair in pairs:
        b = to_batch([real_part(pair)])
        out = model(b, ratio=ratio, sinkhorn_iters=sinkhorn_iters, threshold=0.0)
        for t in thresholds:
            for m, sc, gt in [("matches0", "mscores0", "gt_matches0"),
                              ("matches1", "mscores1", "gt_matches1")]:
                pred = torch.where(out[sc] > t, out[m], -1)
                c, p, g = match_counts(pred, b[gt])
                acc[t][0] += c
                acc[t][1] += p
                acc[t][2] += g
            acc[t][3] += int((torch.where(out["mscores0"] > t, out["matches0"], -1) >= 0).sum())
    for m, mode in zip(model.modules(), modes):
        m.training = mode
    assert model.training == was_training
    return {t: {"val_precision": c / max(1, p), "val_recall": c / max(1, g),
                "val_matches": n / max(1, len(pairs))} for t, (c, p, g, n) in acc.items()}


RP_THRESHOLDS = [round(0.02 + 0.01 * i, 2) for i in range(79)]  # 0.02 ... 0.80


def recall_at_precision(sweep: dict, precision: float) -> tuple[float, float | None]:
    """(the highest recall of a threshold whose precision is >= precision, that threshold), or
    (0.0, None): where a threshold curve crosses the ratio test's precision, whatever its
    calibration. Ties in recall go to the lower threshold."""
    best, at = 0.0, None
    for t in sorted(sweep):
        r = sweep[t]
        if r["val_precision"] >= precision and r["val_recall"] > best:
            best, at = r["val_recall"], t
    return best, at


def validate_rp(model, pairs: list[dict], ratio: float, sinkhorn_iters: int,
                ratio_precision: float, threshold: float = DEFAULT_THRESHOLD) -> dict:
    """``validate_sweep`` at ``threshold`` plus the recall at the ratio test's precision over
    RP_THRESHOLDS (val_r_at_p, val_r_at_p_threshold), from the same forward passes."""
    sweep = validate_sweep(model, pairs, ratio, sinkhorn_iters,
                           sorted({threshold, *RP_THRESHOLDS}))
    r, t = recall_at_precision(sweep, ratio_precision)
    return {**sweep[threshold], "val_r_at_p": r, "val_r_at_p_threshold": t}


def ratio_test_val(pairs: list[dict], ratio: float = 0.8) -> dict:
    """NN + ratio test on the validation pairs, counted as ``validate_sweep`` counts the model (both
    directions, predictions on ignored points left out): the baseline the model has to beat on
    the training distribution, logged once so selection never needs the held-out sets."""
    c = p = g = 0
    for pair in pairs:
        pair = real_part(pair)
        for a, b, gt in [("desc0", "desc1", "gt_matches0"), ("desc1", "desc0", "gt_matches1")]:
            pred = nn_match(pair[a].astype(np.float32), pair[b].astype(np.float32), ratio, False)
            cc, pp, gg = match_counts(torch.from_numpy(pred), torch.from_numpy(
                pair[gt].astype(np.int64)))
            c, p, g = c + cc, p + pp, g + gg
    return {"val_ratio_precision": c / max(1, p), "val_ratio_recall": c / max(1, g)}


def export_snapshot(path: str, model, name: str, train_steps: int) -> None:
    """f16 safetensors of the current weights, versioned by the total training steps."""
    save_model(plain_copy(model), path, f16=True, name=name, version=f"step{train_steps}",
               extra={"train_steps": str(train_steps)})


class WeightEMA:
    """Exponential moving average of the floating-point state (parameters and BatchNorm
    statistics): ema <- decay * ema + (1 - decay) * current after every optimizer step, starting
    from the weights training starts (or resumes without an average) from. Validated beside the
    raw weights; while the weights still move fast it lags them (train/README.md "Diagnostics")."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()
                      if v.is_floating_point()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for k, v in model.state_dict().items():
            if k in self.state:
                self.state[k].mul_(self.decay).add_(v.detach(), alpha=1 - self.decay)

    def copy_of(self, model: torch.nn.Module) -> torch.nn.Module:
        """A copy of ``model`` holding the averaged weights (parametrisations folded: the
        average is of the parameters, folded after)."""
        m = copy.deepcopy(model)
        m.load_state_dict({**model.state_dict(), **self.state})
        return plain_copy(m)


class ScaledIdentity(torch.nn.Module):
    """Parametrisation of the final projection W = exp(log_scale) * (I + delta) (``--proj-reparam``).
    The matching init is W = 14 I; Adam moves a raw entry of W by about lr per step, which is
    0.0002% of 14 at lr 3e-5, so the projection never leaves its init. As a log scale (its own
    learning rate, ``--lr-scale``) and a residual delta of order 1, both learn at the pace of the
    rest of the network. Exports fold it back into the plain ``final_proj.weight``."""

    def forward(self, log_scale: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(delta.shape[0], dtype=delta.dtype, device=delta.device)
        return log_scale.exp() * (eye + delta)

    def right_inverse(self, w: torch.Tensor):
        scale = torch.diagonal(w).mean()
        eye = torch.eye(w.shape[0], dtype=w.dtype, device=w.device)
        return scale.log().reshape(()), w / scale - eye


class HeadTemperature(torch.nn.Module):
    """Parametrisation of an attention block's key weights W_k = exp(t_h) * V per head h
    (``--attn-temp``). The key bias adds q . b_k, the same for every key of a query, so it cancels
    in the softmax: exp(t_h) is exactly head h's logit temperature. Its own learning rate
    (``--lr-temp``) lets the network sharpen attention in tens of steps where the raw weights
    would need thousands; exports fold it into the plain ``k.weight``."""

    def __init__(self, heads: int, init: float):
        super().__init__()
        self.heads, self.init = heads, init

    def forward(self, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        d = v.shape[0] // self.heads
        return v * t.exp().repeat_interleave(d)[:, None]

    def right_inverse(self, w: torch.Tensor):
        t = torch.full((self.heads,), math.log(self.init), dtype=w.dtype, device=w.device)
        return t, w / self.init


class GeometryColumns(torch.nn.Module):
    """Parametrisation of the keypoint encoder's first weight as [W_pos | W_geo] (``--scale-ori``):
    the columns that read ``model.keypoint_geometry`` (log size, cos, sin of the orientation)
    are a tensor of their own, so they get their own learning rate (``--lr-geo``) where a file
    without them is extended by zero columns and the rest of the network has long settled.
    Exports fold it back into the plain ``kenc.lins.0.weight``."""

    def __init__(self, geo: int = 3):
        super().__init__()
        self.geo = geo

    def forward(self, w_pos: torch.Tensor, w_geo: torch.Tensor) -> torch.Tensor:
        return torch.cat([w_pos, w_geo], dim=1)

    def right_inverse(self, w: torch.Tensor):
        return w[:, :-self.geo], w[:, -self.geo:]


def add_geometry_columns(model: MaKeGNN) -> None:
    from torch.nn.utils import parametrize

    parametrize.register_parametrization(model.kenc.lins[0], "weight", GeometryColumns(),
                                         unsafe=True)


def with_zero_geometry(state: dict, cfg: Config) -> dict:
    """A state dict of a file whose encoder does not read sizes and orientations, for the
    ``encoder_scale_ori`` architecture: the first layer gains three zero columns, so the model
    computes what the file does until they learn."""
    out = dict(state)
    w = out["kenc.lins.0.weight"]
    out["kenc.lins.0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], 3)], dim=1)
    return out


def add_proj_reparam(model: MaKeGNN) -> None:
    from torch.nn.utils import parametrize

    parametrize.register_parametrization(model.final_proj, "weight", ScaledIdentity(),
                                         unsafe=True)


def add_attn_temperature(model: MaKeGNN, init: float) -> None:
    """``HeadTemperature`` on every attention block's keys; the key weights start at ``init``
    times their initial values (the logits' temperature)."""
    from torch.nn.utils import parametrize

    from model import Attention

    for mod in model.modules():
        if isinstance(mod, Attention):
            parametrize.register_parametrization(mod.k, "weight",
                                                 HeadTemperature(mod.heads, init), unsafe=True)


def plain_copy(model: MaKeGNN) -> MaKeGNN:
    """A copy with the parametrisation folded into plain tensors (export, EMA, validation)."""
    from torch.nn.utils import parametrize

    if not any(parametrize.is_parametrized(m) for m in model.modules()):
        return copy.deepcopy(model)
    # (not deepcopy + remove_parametrizations: the copy shares the parametrised class, and
    # removing the parametrisation from it would break the original)
    state = {k: v for k, v in model.state_dict().items() if ".parametrizations." not in k}
    with torch.no_grad():
        for name, mod in model.named_modules():
            if parametrize.is_parametrized(mod):
                for tname in mod.parametrizations:
                    state[f"{name}.{tname}"] = getattr(mod, tname).detach().clone()
    m = MaKeGNN(model.cfg).to(next(model.parameters()).device)
    m.load_state_dict(state)
    for a, b in zip(m.modules(), model.modules()):
        a.training = b.training
    return m


def param_name_group(name: str) -> str:
    """Optimiser group of a parameter name (the parametrised projection's log scale on its
    own, the dustbin on its own, attention q/k weights on their own)."""
    if name.startswith("kenc.lins.0.parametrizations.weight.original"):
        return "kenc_geo" if name.endswith("original1") else group_of("kenc.lins.0.weight")
    if name.endswith("parametrizations.weight.original0"):
        return "proj_scale" if name.startswith("final_proj") else "attn_temp"
    return group_of(name)


def save_checkpoint(path, model, opt, step, cfg, rng, log, args, ema=None, init_state=None):
    ck = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
          "config": dataclasses.asdict(cfg), "rng_numpy": rng.bit_generator.state,
          "rng_torch": torch.get_rng_state(), "log": log, "args": vars(args),
          "ema": None if ema is None else ema.state, "init_state": init_state}
    tmp = path + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, path)


def build_optimizer(model: torch.nn.Module, args) -> torch.optim.Optimizer:
    """Adam with per-group learning rates: base --lr, attention q/k x --lr-qk-mult, the dustbin
    score at --lr-bin, the projection's log scale at --lr-scale. Each group's ``lr_mult`` is
    applied to the schedule's value every step; a resumed run takes them from its command line,
    so a resume may change them."""
    groups: dict[str, list] = {}
    for name, p in model.named_parameters():
        g = param_name_group(name)
        if g in ("ica_qk", "mkaca_qk"):
            key = "qk"
        elif g in ("bin_score", "proj_scale", "attn_temp", "kenc_geo"):
            key = g
        else:
            key = "base"
        groups.setdefault(key, []).append(p)
    mult = {"base": 1.0, "qk": args.lr_qk_mult, "bin_score": args.lr_bin / args.lr,
            "proj_scale": args.lr_scale / args.lr, "attn_temp": args.lr_temp / args.lr,
            "kenc_geo": args.lr_geo / args.lr}
    return torch.optim.Adam([{"params": ps, "lr_mult": mult[k], "name": k}
                             for k, ps in sorted(groups.items())], lr=args.lr)


def grad_norms(model: torch.nn.Module) -> dict[str, float]:
    acc: dict[str, float] = {}
    for name, p in model.named_parameters():
        if p.grad is not None:
            g = param_name_group(name)
            acc[g] = acc.get(g, 0.0) + float(p.grad.detach().double().pow(2).sum())
    return {k: v ** 0.5 for k, v in acc.items()}


def add_recipe_args(ap: argparse.ArgumentParser) -> None:
    """The optimisation recipe's flags (train.py and overfit.py)."""
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--lr-qk-mult", type=float, default=1.0,
                    help="learning-rate multiplier of the attention query/key weights")
    ap.add_argument("--lr-bin", type=float, default=3e-3, help="learning rate of the dustbin score")
    ap.add_argument("--lr-scale", type=float, default=3e-3,
                    help="learning rate of the final projection's log scale (--proj-reparam)")
    ap.add_argument("--proj-reparam", action=argparse.BooleanOptionalAction, default=True,
                    help="train the final projection as exp(s) (I + delta) (ScaledIdentity)")
    ap.add_argument("--qk-gain", type=float, default=1.0,
                    help="init: multiply attention q/k weights by this (model.init_for_matching)")
    ap.add_argument("--cross-identity", type=float, default=24.0, metavar="A",
                    help="init: cross-image attention q/k weights A x identity (soft nearest "
                    "neighbour; model.init_for_matching); 0: PyTorch's init x --qk-gain")
    ap.add_argument("--attn-temp", type=float, default=8.0, metavar="T0",
                    help="learn a logit temperature per attention head, starting at T0 "
                    "(HeadTemperature; 0: off)")
    ap.add_argument("--lr-temp", type=float, default=1e-2,
                    help="learning rate of the attention temperatures (log scale)")
    ap.add_argument("--self-identity", type=float, default=0.0, metavar="B",
                    help="init: within-image attention q/k weights B x identity (ICA self, MKACA "
                    "infuse/refine/intra; model.init_for_matching); 0: PyTorch's init x --qk-gain")
    ap.add_argument("--deep-weight", type=float, default=0.0, metavar="W",
                    help="deep supervision: W x the mean matching loss of the assignments after "
                    "the early-exit layers (model.exit_layers: 2-4 of 6), same head and Sinkhorn")
    ap.add_argument("--missed-weight", type=float, default=1.0, metavar="W",
                    help="weight of the matching loss's correspondence terms that the "
                    "descriptors' mutual nearest neighbour misses (missed_by_mnn; 1: all equal)")
    ap.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip (0: none)")
    ap.add_argument("--cls-weight", type=float, default=1.0)
    ap.add_argument("--cls-reduce", choices=["mean", "sum"], default="mean",
                    help="the classification loss over BCAS layers (docs/model.md: 5 x sum)")
    ap.add_argument("--init", choices=["matching", "default"], default="matching",
                    help="matching: residual branches zero, final projection 14 x identity "
                         "(model.MaKeGNN.init_for_matching); default: PyTorch's init")
    ap.add_argument("--scale-ori", action="store_true",
                    help="the keypoint encoder also reads SIFT size and orientation "
                    "(model.Config.encoder_scale_ori; an --init-weights file without them gains "
                    "zero columns for them); not readable by the Rust engine yet")
    ap.add_argument("--lr-geo", type=float, default=1e-3,
                    help="learning rate of the encoder's size and orientation columns "
                    "(--scale-ori, GeometryColumns)")
    ap.add_argument("--init-weights", default=None, metavar="FILE",
                    help="start from a weights file's tensors instead of --init (its architecture "
                    "must be --config's, its BatchNorm statistics are kept frozen): the run "
                    "continues at the file's train_steps, which is also where the warm-up, the "
                    "cosine and the pool's growth start unless --phase-start says otherwise")


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bf16 natively (AVX512-BF16 or AMX tiles), by torch's private
    probes; a torch version without them gets no."""
    return any(getattr(torch.cpu, name, lambda: False)()
               for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))


def build_model(args, cfg: Config) -> MaKeGNN:
    """The model as the recipe trains it: init (or --init-weights), then the reparametrisations
    (folded on export)."""
    torch.manual_seed(args.seed)
    model = MaKeGNN(cfg)
    if args.init_weights:
        src = load_model(args.init_weights)
        state = src.state_dict()
        if cfg.encoder_scale_ori and not src.cfg.encoder_scale_ori:
            state = with_zero_geometry(state, cfg)
            src.cfg = dataclasses.replace(src.cfg, encoder_scale_ori=True)
        if src.cfg != cfg:
            sys.exit(f"{args.init_weights} is not the --config {args.config} architecture")
        model.load_state_dict(state)
    elif args.init == "matching":
        model.init_for_matching(14.0, qk_gain=args.qk_gain, cross_identity=args.cross_identity,
                                self_identity=args.self_identity)
    if args.proj_reparam:
        add_proj_reparam(model)
    if args.attn_temp > 0:
        add_attn_temperature(model, args.attn_temp)
    if cfg.encoder_scale_ori:
        add_geometry_columns(model)
    return model.to(DEVICE)


def pair_gradient(model, pair: dict, args, deep: tuple[int, ...]) -> dict | None:
    """One training pair's forward and loss, its backward (loss / accum, added to .grad) when the
    loss is finite, and its statistics; None for a nearly blank view (nothing to learn, and
    BatchNorm in training mode needs more than one point)."""
    if min(len(pair["kpts0"]), len(pair["kpts1"])) < MIN_POINTS:
        return None
    batch = to_batch([pair])
    with torch.autocast(DEVICE.type, dtype=torch.bfloat16, enabled=args.amp == "bf16"):
        out = model(batch, ratio=args.train_ratio, sinkhorn_iters=args.sinkhorn_iters, deep=deep)
        loss, parts = compute_loss(out, batch)
    ok = bool(torch.isfinite(loss))
    if ok:
        (loss / args.accum).backward()
    st = {"ok": ok, "loss": loss.item(), **parts, "correct": 0, "pred": 0, "gt": 0}
    with torch.no_grad():
        for pm, gm in [(out["matches0"], batch["gt_matches0"]),
                       (out["matches1"], batch["gt_matches1"])]:
            c, p, g = match_counts(pm, gm)
            st["correct"] += c
            st["pred"] += p
            st["gt"] += g
    return st


class GradWorker:
    """A second process (``--procs 2``) that computes the gradient of the second half of each
    step's pairs on one core while the main process, on the other, computes the first half; the
    halves are summed before clipping and the step. Two single-threaded forwards side by side make
    about 1.4x the pairs per second of one forward on two threads (small matrices). The parameters
    live in shared memory, updated in place by the optimizer, so the worker always computes with
    the step's weights; its gradient comes back through a shared buffer."""

    def __init__(self, model: torch.nn.Module, args, deep: tuple[int, ...]):
        model.share_memory()
        self.params = list(model.parameters())
        self.buf = torch.zeros(sum(p.numel() for p in self.params)).share_memory_()
        shared = ([p.detach() for p in self.params], [b.detach() for b in model.buffers()])
        ctx = torch.multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=grad_worker_main,
                                args=(shared, self.buf, child, args, deep), daemon=True)
        self.proc.start()

    def submit(self, pairs: list[dict]) -> None:
        self.conn.send(pairs)

    def collect(self) -> list[dict | None]:
        """The worker's per-pair statistics; its gradient added to the main process's."""
        stats, has = self.conn.recv()
        off = 0
        for p, h in zip(self.params, has):
            g = self.buf[off:off + p.numel()].view_as(p)
            off += p.numel()
            if not h:
                continue
            if p.grad is None:
                p.grad = g.clone()
            else:
                p.grad.add_(g)
        return stats

    def close(self) -> None:
        self.conn.send(None)
        self.proc.join(timeout=30)


def grad_worker_main(shared, buf: torch.Tensor, conn, args, deep: tuple[int, ...]) -> None:
    """GradWorker's process: the model built as the main process built it, on the main process's
    shared parameters and (frozen) BatchNorm statistics; for each list of pairs received, their
    summed gradient into ``buf`` (and which parameters have one), their statistics back."""
    global DEVICE
    DEVICE = torch.device(args.device)
    torch.set_num_threads(1)
    set_loss_weights(args)
    model_module.SINKHORN_GRAD_ITERS = args.sinkhorn_grad_iters
    model_module.SINKHORN_FREE = args.sinkhorn_free
    model = build_model(args, make_config(args.config, args.scale_ori))
    params = list(model.parameters())
    for mine, theirs in zip([*params, *model.buffers()], [*shared[0], *shared[1]], strict=True):
        assert mine.shape == theirs.shape, "the worker's model differs from the main process's"
        mine.data = theirs
    set_train_mode(model, bn_frozen=True)
    while (pairs := conn.recv()) is not None:
        for p in params:
            p.grad = None
        stats = [pair_gradient(model, pair, args, deep) for pair in pairs]
        has, off = [], 0
        for p in params:
            if p.grad is not None:
                buf[off:off + p.numel()].copy_(p.grad.reshape(-1))
            has.append(p.grad is not None)
            off += p.numel()
        conn.send((stats, has))


def set_loss_weights(args) -> None:
    global CLS_WEIGHT, CLS_REDUCE, DEEP_WEIGHT, MISSED_WEIGHT
    CLS_WEIGHT, CLS_REDUCE, DEEP_WEIGHT = args.cls_weight, args.cls_reduce, args.deep_weight
    MISSED_WEIGHT = args.missed_weight


def deep_layers(args, layers: int) -> tuple[int, ...]:
    """The MKACA layers whose assignments the loss supervises (--deep-weight > 0)."""
    return tuple(exit_layers(layers)) if args.deep_weight > 0 else ()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", choices=["paper", "superglue"], default="paper")
    ap.add_argument("--steps", type=int, default=4000, help="optimizer steps; the cosine "
                    "schedule ends here (on the global step, so a resumed run continues it)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--n", type=int, default=512, help="keypoints per training image (top n by "
                    "SIFT response; images with fewer train on what they have, no padding)")
    ap.add_argument("--val-n", type=int, default=1024, help="keypoints per validation image")
    ap.add_argument("--accum", type=int, default=8, help="pairs per optimizer step (one "
                    "forward each, gradients accumulated: the effective batch)")
    add_recipe_args(ap)
    ap.add_argument("--lr-schedule", choices=["constant", "cosine"], default="cosine")
    ap.add_argument("--unmatched-px", type=float, default=D.UNMATCHED_PX, metavar="U",
                    help="GT labels of training and validation pairs: points whose nearest "
                    "reprojection error exceeds U px are unmatched (the pairs are cut at 5 px; "
                    "U = 3 leaves no ignored band, so the 3-5 px near misses that evaluation counts "
                    "as wrong are trained to the dustbin and counted wrong in validation)")
    ap.add_argument("--phase-start", type=int, default=None, metavar="S",
                    help="a training phase from global step S (resuming a checkpoint of step S, "
                    "for instance on another --cache or --n): the warm-up, the cosine to --steps "
                    "and the pool's growth count from S (default 0, or --init-weights' steps)")
    ap.add_argument("--train-ratio", type=float, default=TRAIN_RATIO,
                    help="BCAS sampling ratio in training (the default samples what the "
                    "service's 128/2000 samples of twice the points; at --n 1024 use 0.064)")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--lr-min-ratio", type=float, default=0.05)
    ap.add_argument("--sinkhorn-iters", type=int, default=100)
    ap.add_argument("--sinkhorn-grad-iters", type=int, default=10, metavar="T",
                    help="differentiate only the last T Sinkhorn iterations (0: all); the forward "
                    "is unchanged, the gradient nearly so once Sinkhorn has converged")
    ap.add_argument("--procs", type=int, choices=[1, 2], default=1,
                    help="2: once BatchNorm is frozen, a second process computes half of each "
                    "step's pairs, each process on one thread (validation still uses --threads)")
    ap.add_argument("--sinkhorn-free", choices=["scaling", "log"], default="scaling",
                    help="how the undifferentiated Sinkhorn iterations run: the scaling form in f64 "
                    "(faster) or the log domain as inference runs it; the same iterates to float "
                    "rounding")
    ap.add_argument("--amp", choices=["auto", "none", "bf16"], default="auto",
                    help="bf16 autocast for the training forward (Sinkhorn stays f32); "
                    "validation, BatchNorm estimation and exports are f32. auto: bf16 on a GPU "
                    "or a CPU with native bf16 (AVX512-BF16 or AMX), else none (without them "
                    "bf16 matrix products are emulated, about 10x slower than f32)")
    ap.add_argument("--seed", type=int, default=0, help="data seed (pairs) and init/sampler seed")
    ap.add_argument("--photos", choices=D.PHOTO_SETS, default="v4",
                    help="training photo set (data.py): v2-v4 add Debian photos")
    ap.add_argument("--val-seed", type=int, default=1 + D.VAL_SEED_OFFSET,
                    help="data seed of the validation pairs (made from data.VAL_UNSEEN's "
                    "photos, never trained on, whatever the training set)")
    ap.add_argument("--full-noise", type=D.noise_share, default=0.0, metavar="P",
                    help="share of training pairs with the held-out set's full-strength "
                    "photometric noise (data.make_pair); the rest get the clean noise")
    ap.add_argument("--cache", default=None, help="pair shard dir (default "
                    "data.train_cache: PAIRS_DIR/n{n}_s{seed}_p{set}_d{DATA_VERSION}[_f{P}])")
    ap.add_argument("--init-shards", type=int, default=4)
    ap.add_argument("--first-shard", type=int, default=0, metavar="S",
                    help="the pool's first shard: a later phase draws pairs from S on, none of "
                    "an earlier phase's shards 0..S-1")
    ap.add_argument("--reuse", type=float, default=2.0, help="average uses of each pair")
    ap.add_argument("--gen-process", action=argparse.BooleanOptionalAction, default=True,
                    help="generate pairs in a second process, ahead of the steps")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--ckpt-minutes", type=float, default=5.0)
    ap.add_argument("--name", default="makegnn-rootsift")
    ap.add_argument("--freeze-bn-at", type=int, default=100,
                    help="at this step re-estimate BatchNorm statistics exactly over --bn-pairs "
                         "pairs and freeze them for the rest of training (train = inference); "
                         "-1: never")
    ap.add_argument("--bn-pairs", type=int, default=64)
    ap.add_argument("--val-every", type=int, default=100, help="eval-mode validation period")
    ap.add_argument("--val-pairs", type=int, default=32)
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--ema", type=float, default=0.995, metavar="DECAY",
                    help="exponential moving average of the weights (0: none), validated beside "
                    "the raw weights: OUT/ema.safetensors, OUT/best_ema.safetensors")
    args = ap.parse_args()
    # a run from a weights file goes on at the optimizer steps the file records
    start_step = 0
    if args.init_weights:
        start_step = int(file_metadata(args.init_weights).get("train_steps", 0))
    if args.phase_start is None:
        args.phase_start = start_step
    global DEVICE
    DEVICE = torch.device(args.device)
    if args.amp == "auto":
        args.amp = "bf16" if DEVICE.type != "cpu" or cpu_has_bf16() else "none"
        print(f"--amp auto: {args.amp}", flush=True)
    set_loss_weights(args)
    torch.set_num_threads(args.threads)
    model_module.SINKHORN_GRAD_ITERS = args.sinkhorn_grad_iters
    model_module.SINKHORN_FREE = args.sinkhorn_free
    if args.cache is None:
        args.cache = D.train_cache(args.n, args.seed, args.photos, args.full_noise)
    os.makedirs(args.out, exist_ok=True)
    ckpt_path = os.path.join(args.out, "checkpoint.pt")
    log_path = os.path.join(args.out, "log.jsonl")

    cfg = make_config(args.config, args.scale_ori)
    model = build_model(args, cfg)
    deep = deep_layers(args, len(model.bcas))
    init_state = {kk: v.detach().clone() for kk, v in plain_copy(model).state_dict().items()}
    opt = build_optimizer(model, args)
    rng = np.random.default_rng([args.seed, 987654321])
    step, log, ck = start_step, [], None
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        assert Config(**ck["config"]) == cfg, "checkpoint config differs from --config"
        model.load_state_dict(ck["model"])
        mults = {g["name"]: g["lr_mult"] for g in opt.param_groups}
        opt.load_state_dict(ck["optimizer"])
        for g in opt.param_groups:  # this command's per-group rates, not the checkpoint's
            g["lr_mult"] = mults[g["name"]]
        step, log = ck["step"], ck["log"]
        init_state = ck.get("init_state", init_state)
        rng.bit_generator.state = ck["rng_numpy"]
        torch.set_rng_state(ck["rng_torch"])
        with open(log_path, "w") as f:  # the log file is rewritten to match the checkpoint
            for row in log:
                f.write(json.dumps(row) + "\n")
        print(f"resumed from {ckpt_path} at step {step}", flush=True)
    elif os.path.exists(ckpt_path):
        sys.exit(f"{ckpt_path} exists: pass --resume or use another --out")
    else:
        open(log_path, "w").close()

    ema = None
    if args.ema > 0:
        ema = WeightEMA(model, args.ema)
        if ck is not None and ck.get("ema") is not None:
            ema.state = {kk: v.to(DEVICE) for kk, v in ck["ema"].items()}
    photos = D.train_photos(photo_set=args.photos)
    pool = Pool(args, photos)
    val_cache = D.val_cache(args.val_n, args.val_seed, "unseen")
    val_photos = D.val_photos("unseen")
    val_pairs = D.load_pairs(val_cache, args.val_seed, args.val_n, args.val_pairs, val_photos,
                             args.unmatched_px)
    if args.gen_process:
        pool.start_generator()
    best_path = os.path.join(args.out, "best.safetensors")
    best_ema_path = os.path.join(args.out, "best_ema.safetensors")
    print(f"{len(photos)} training photos; n={args.n} accum={args.accum} cache={args.cache}",
          flush=True)
    baseline = ratio_test_val(val_pairs)
    with open(os.path.join(args.out, "val_baseline.json"), "w") as f:
        json.dump(baseline, f)
    print(" ".join(f"{kk}={v:.4f}" for kk, v in baseline.items()), flush=True)

    worker = None  # GradWorker with --procs 2, started with the steps

    def val(m, diagnose: bool) -> dict:
        torch.set_num_threads(args.threads)  # both cores, also while the worker waits
        try:
            return _val(m, diagnose)
        finally:
            if worker is not None:
                torch.set_num_threads(1)

    def _val(m, diagnose: bool) -> dict:
        row = validate_rp(m, val_pairs, SERVICE_RATIO, args.sinkhorn_iters,
                          baseline["val_ratio_precision"])
        if diagnose:  # learning diagnostics on the first 8 validation pairs
            dg = forward_diagnostics(m, val_pairs[:8], SERVICE_RATIO, args.sinkhorn_iters)
            row["attn_entropy"] = summarise_entropy(dg["attention_entropy"])
            row["matchability_auc"] = dg["matchability_auc"]
            plain = plain_copy(m)
            row["rel_change"] = {g: r["rel_change"] if r["rel_change"] == r["rel_change"]
                                 else r["change_rms"]
                                 for g, r in group_norms(plain.state_dict(), init_state).items()}
            fp = plain.final_proj.weight.detach()
            row["proj_scale"] = float(torch.diagonal(fp).mean())
            row["bin_score"] = float(m.bin_score.detach()[0])
            temps: dict[str, list[float]] = {}
            for name, p in m.named_parameters():
                if param_name_group(name) == "attn_temp":
                    temps.setdefault(name.split(".")[0], []).append(float(p.detach().exp().mean()))
            if temps:
                row["attn_temperature"] = {kk: float(np.mean(v)) for kk, v in temps.items()}
        return row

    best = max([r.get("val_r_at_p", -1.0) for r in log], default=-1.0)
    best_ema = max([r.get("ema_val_r_at_p", -1.0) for r in log], default=-1.0)
    bn_frozen = bool(args.init_weights) or 0 <= args.freeze_bn_at <= step
    if not log:  # a fresh run: validate what it starts from
        row = {"step": step, **val(model, True), "time": time.time()}
        log.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps({kk: v for kk, v in row.items() if kk != "time"}), flush=True)
    set_train_mode(model, bn_frozen)
    acc = {"loss": 0.0, "loss_match": 0.0, "loss_cls": 0.0, "n": 0, "correct": 0, "pred": 0,
           "gt": 0, "skipped": 0, "steps": 0, "clipped": 0, "few_points": 0}
    gacc: dict[str, float] = {}
    t_last_ckpt = time.time()
    t_window = time.time()
    train_time = 0.0
    while step < args.steps:
        if args.procs == 2 and worker is None and bn_frozen:  # the statistics are shared frozen
            worker = GradWorker(model, args, deep)
            torch.set_num_threads(1)  # one core each while the two compute; validation takes both
        pool.ensure(step + 1)
        if step == args.freeze_bn_at and not bn_frozen:
            estimate_bn_stats(model, pool, args.bn_pairs, None, args.sinkhorn_iters)
            bn_frozen = True
            set_train_mode(model, bn_frozen)
            print(f"step {step}: BatchNorm statistics re-estimated over {args.bn_pairs} pairs "
                  "and frozen", flush=True)
        lr = lr_at(args, step)
        for g in opt.param_groups:
            g["lr"] = lr * g["lr_mult"]
        t0 = time.time()
        opt.zero_grad(set_to_none=True)
        ok = True
        pairs = [pool.get(int(i)) for i in rng.integers(0, len(pool), args.accum)]
        if worker is not None:  # the second half of the pairs on the worker, beside the first
            worker.submit(pairs[len(pairs) // 2:])
            stats = [pair_gradient(model, pair, args, deep) for pair in pairs[:len(pairs) // 2]]
            stats += worker.collect()
        else:
            stats = [pair_gradient(model, pair, args, deep) for pair in pairs]
        for st in stats:
            if st is None:
                acc["few_points"] += 1
                continue
            ok = ok and st["ok"]
            for kk in ("loss", "loss_match", "loss_cls", "correct", "pred", "gt"):
                acc[kk] += st[kk]
            acc["loss_deep"] = acc.get("loss_deep", 0.0) + st.get("loss_deep", 0.0)
            acc["n"] += 1
        if ok:
            for kk, v in grad_norms(model).items():
                gacc[kk] = gacc.get(kk, 0.0) + v
            total = torch.nn.utils.clip_grad_norm_(model.parameters(),
                                                   args.clip if args.clip > 0 else float("inf"))
            acc["clipped"] += int(args.clip > 0 and float(total) > args.clip)
            gacc["total"] = gacc.get("total", 0.0) + float(total)
            opt.step()
            if ema is not None:
                ema.update(model)
        else:
            acc["skipped"] += 1
        acc["steps"] += 1
        train_time += time.time() - t0
        step += 1
        if step % args.log_every == 0 or step == args.steps:
            dt = time.time() - t_window
            ns = max(1, acc["steps"] - acc["skipped"])
            row = {"step": step, "loss": acc["loss"] / max(1, acc["n"]),
                   "loss_match": acc["loss_match"] / max(1, acc["n"]),
                   "loss_cls": acc["loss_cls"] / max(1, acc["n"]),
                   **({"loss_deep": acc["loss_deep"] / max(1, acc["n"])} if deep else {}),
                   "precision": acc["correct"] / max(1, acc["pred"]),
                   "recall": acc["correct"] / max(1, acc["gt"]),
                   "lr": lr, "s_per_step": dt / acc["steps"],
                   "grad_norm": {kk: v / ns for kk, v in sorted(gacc.items())},
                   "clipped": acc["clipped"], "pairs": len(pool), "skipped": acc["skipped"],
                   "few_points": acc["few_points"],
                   "bn_frozen": bn_frozen, "data_wait_s": round(pool.wait_time, 1),
                   "time": time.time()}
            if step % args.val_every == 0 or step == args.steps:
                row.update(val(model, True))
                if row["val_r_at_p"] > best:
                    best = row["val_r_at_p"]
                    export_snapshot(best_path, model, args.name, step)
                if ema is not None:
                    averaged = ema.copy_of(model)
                    row.update({f"ema_{kk}": v for kk, v in val(averaged, False).items()})
                    if row["ema_val_r_at_p"] > best_ema:
                        best_ema = row["ema_val_r_at_p"]
                        export_snapshot(best_ema_path, averaged, args.name, step)
            log.append(row)
            with open(log_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in row.items() if k not in ("time", "grad_norm")),
                  flush=True)
            acc = {k: 0 if isinstance(v, int) else 0.0 for k, v in acc.items()}
            gacc = {}
            t_window = time.time()
        if (step % args.log_every == 0 and time.time() - t_last_ckpt > args.ckpt_minutes * 60) \
                or step == args.steps:
            save_checkpoint(ckpt_path, model, opt, step, cfg, rng, log, args, ema, init_state)
            export_snapshot(os.path.join(args.out, "latest.safetensors"), model, args.name, step)
            if ema is not None:
                export_snapshot(os.path.join(args.out, "ema.safetensors"), ema.copy_of(model),
                                args.name, step)
            t_last_ckpt = time.time()
            print(f"checkpoint step {step}; model {train_time:.0f}s, waited for data "
                  f"{pool.wait_time:.0f}s", flush=True)
    if pool.proc is not None:
        pool.proc.terminate()
    if worker is not None:
        worker.close()
    print("done", flush=True)


if __name__ == "__main__":
    main()

"""Train MaKeGNN (or the SuperGlue-config baseline) on random-homography pairs, on CPU.

    python train/train.py --config paper --steps 4000 --out /work/.cache/runs/makegnn
    python train/train.py --config paper --steps 4000 --out /work/.cache/runs/makegnn --resume

Losses are MODEL.md's: L = L_match + 5 * sum over BCAS layers of L_cls. Data: train/data.py pairs,
generated on the fly into a shard cache (``--cache``) interleaved with the steps (one core), each
pair reused ``--reuse`` times on average. Checkpoints (every ``--ckpt-minutes``) hold model,
optimizer, step, config, RNG states and the log; ``--resume`` continues exactly (the data
schedule is a function of the step and every pair is a pure function of its index).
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
from eval import nn_match  # noqa: E402
from export import save_model  # noqa: E402
import model as model_module  # noqa: E402
from model import DEFAULT_THRESHOLD, Config, MaKeGNN  # noqa: E402

EPS = 1e-6
DEVICE = torch.device("cpu")  # --device


def make_config(name: str) -> Config:
    return Config.superglue() if name == "superglue" else Config.paper()


def to_batch(pairs: list[dict]) -> dict:
    out = {}
    for k in ["kpts0", "kpts1", "desc0", "desc1", "scores0", "scores1"]:
        out[k] = torch.from_numpy(np.stack([p[k] for p in pairs]).astype(np.float32))
    for k in ["gt_matches0", "gt_matches1"]:
        out[k] = torch.from_numpy(np.stack([p[k] for p in pairs]).astype(np.int64))
    size = torch.tensor([[D.WIDTH, D.HEIGHT]] * len(pairs), dtype=torch.float32)
    out["size0"], out["size1"] = size, size.clone()
    return {k: v.to(DEVICE) for k, v in out.items()}


def match_loss(log_p: torch.Tensor, gt0: torch.Tensor, gt1: torch.Tensor) -> torch.Tensor:
    """-mean_GT log P_ij - 1/2 mean_{unmatched A} log P_i,dust - 1/2 mean_{unmatched B} log P_dust,j,
    per pair, averaged over the batch (a term with no members contributes 0)."""
    losses = []
    for b in range(log_p.shape[0]):
        lp = log_p[b]
        g0, g1 = gt0[b], gt1[b]
        loss = lp.new_zeros(())
        pos = torch.nonzero(g0 >= 0).squeeze(1)
        if len(pos):
            loss = loss - lp[pos, g0[pos]].mean()
        un0 = torch.nonzero(g0 == -1).squeeze(1)
        if len(un0):
            loss = loss - 0.5 * lp[un0, -1].mean()
        un1 = torch.nonzero(g1 == -1).squeeze(1)
        if len(un1):
            loss = loss - 0.5 * lp[-1, un1].mean()
        losses.append(loss)
    return torch.stack(losses).mean()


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


def compute_loss(out: dict, batch: dict) -> tuple[torch.Tensor, dict]:
    gt0, gt1 = batch["gt_matches0"], batch["gt_matches1"]
    lm = match_loss(out["log_p"], gt0, gt1)
    gt_cat = torch.cat([gt0, gt1], 1)
    lc = [balanced_bce(torch.cat([g0, g1], 1), gt_cat) for g0, g1 in out["gammas"]]
    lcls = torch.stack(lc).sum() if lc else lm.new_zeros(())
    return lm + 5 * lcls, {"loss_match": lm.item(), "loss_cls": lcls.item()}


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
    # linear warm-up for warmup steps, then cosine from lr to lr * lr_min_ratio at --steps
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    t = min(1.0, (step - args.warmup) / max(1, args.steps - args.warmup))
    return args.lr * (args.lr_min_ratio + (1 - args.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


class Pool:
    """Growing pool of cached pairs: shards_at(step) shards are available at a step."""

    def __init__(self, args, photos):
        self.args, self.photos = args, photos
        self.shards: list[dict] = []
        self.gen_time = 0.0
        self.gen_pairs = 0

    def shards_at(self, step: int) -> int:
        a = self.args
        return a.init_shards + (step * a.batch) // (D.SHARD * a.reuse)

    def ensure(self, step: int) -> None:
        while len(self.shards) < self.shards_at(step):
            s = len(self.shards)
            t = time.time()
            existed = os.path.exists(D.shard_path(self.args.cache, s))
            self.shards.append(D.load_shard(self.args.cache, s, self.args.seed, self.args.n,
                                            self.photos))
            if not existed:
                self.gen_time += time.time() - t
                self.gen_pairs += D.SHARD

    def get(self, i: int) -> dict:
        sh = self.shards[i // D.SHARD]
        j = i % D.SHARD
        return {k: sh[k][j] for k in D.ARRAY_KEYS}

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
        model(to_batch([pool.get(i)]), k=k, sinkhorn_iters=sinkhorn_iters)
    for bn, m in zip(bns, saved):
        bn.momentum = m


@torch.no_grad()
def validate_sweep(model, pairs: list[dict], k: int, sinkhorn_iters: int,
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
        b = to_batch([pair])
        out = model(b, k=k, sinkhorn_iters=sinkhorn_iters, threshold=0.0)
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


def validate(model, pairs: list[dict], k: int, sinkhorn_iters: int,
             threshold: float = DEFAULT_THRESHOLD) -> dict:
    """``validate_sweep`` at one threshold."""
    return validate_sweep(model, pairs, k, sinkhorn_iters, [threshold])[threshold]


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


def validate_rp(model, pairs: list[dict], k: int, sinkhorn_iters: int, ratio_precision: float,
                threshold: float = DEFAULT_THRESHOLD) -> dict:
    """``validate`` at ``threshold`` plus the recall at the ratio test's precision over
    RP_THRESHOLDS (val_r_at_p, val_r_at_p_threshold), from the same forward passes."""
    sweep = validate_sweep(model, pairs, k, sinkhorn_iters, sorted({threshold, *RP_THRESHOLDS}))
    r, t = recall_at_precision(sweep, ratio_precision)
    return {**sweep[threshold], "val_r_at_p": r, "val_r_at_p_threshold": t}


def ratio_test_val(pairs: list[dict], ratio: float = 0.8) -> dict:
    """NN + ratio test on the validation pairs, counted as ``validate`` counts the model (both
    directions, predictions on ignored points left out): the baseline the model has to beat on
    the training distribution, logged once so selection never needs the held-out sets."""
    c = p = g = 0
    for pair in pairs:
        for a, b, gt in [("desc0", "desc1", "gt_matches0"), ("desc1", "desc0", "gt_matches1")]:
            pred = nn_match(pair[a].astype(np.float32), pair[b].astype(np.float32), ratio, False)
            cc, pp, gg = match_counts(torch.from_numpy(pred), torch.from_numpy(
                pair[gt].astype(np.int64)))
            c, p, g = c + cc, p + pp, g + gg
    return {"val_ratio_precision": c / max(1, p), "val_ratio_recall": c / max(1, g)}


def export_snapshot(path: str, model, name: str, train_steps: int) -> None:
    """f16 safetensors of the current weights, versioned by the total training steps."""
    save_model(model, path, f16=True, name=name, version=f"step{train_steps}",
               extra={"train_steps": str(train_steps)})


class WeightEMA:
    """Exponential moving average of the floating-point state (parameters and BatchNorm
    statistics): ema <- decay * ema + (1 - decay) * current after every optimizer step, starting
    from the weights training starts (or resumes without an average) from. Batch-1/2 Adam wanders
    around the basin it is in; the average of its recent iterates sits nearer the floor
    (train/README.md: a plain average of two snapshots beat both on validation)."""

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
        """A copy of ``model`` holding the averaged weights."""
        m = copy.deepcopy(model)
        m.load_state_dict({**model.state_dict(), **self.state})
        return m


def save_checkpoint(path, model, opt, step, cfg, rng, log, args, ema=None):
    ck = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
          "config": dataclasses.asdict(cfg), "rng_numpy": rng.bit_generator.state,
          "rng_torch": torch.get_rng_state(), "log": log, "args": vars(args),
          "ema": None if ema is None else ema.state}
    tmp = path + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", choices=["paper", "superglue"], default="paper")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--out", required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--n", type=int, default=512, help="keypoints per image")
    ap.add_argument("--k", type=int, default=None, help="sampled points per BCAS layer "
                    "(default round(n * 128 / 1000))")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--init", choices=["matching", "default"], default="matching",
                    help="matching: residual branches zero, final projection 14 x identity "
                         "(model.MaKeGNN.init_for_matching); default: PyTorch's init")
    ap.add_argument("--init-from", default=None, metavar="SAFETENSORS",
                    help="start from these weights (an f16/f32 export, BatchNorm statistics "
                         "included and kept frozen) instead of --init; the step counter starts "
                         "at 0 and exports count train_steps from the file's train_steps")
    ap.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--lr-min-ratio", type=float, default=0.1)
    ap.add_argument("--sinkhorn-iters", type=int, default=100)
    ap.add_argument("--sinkhorn-grad-iters", type=int, default=0, metavar="T",
                    help="differentiate only the last T Sinkhorn iterations (0: all); the forward "
                    "is unchanged, the gradient nearly so once Sinkhorn has converged")
    ap.add_argument("--amp", choices=["none", "bf16"], default="none",
                    help="bf16 autocast for the training forward (Sinkhorn stays f32); "
                    "validation, BatchNorm estimation and exports are f32")
    ap.add_argument("--seed", type=int, default=0, help="data seed (pairs) and sampler seed")
    ap.add_argument("--photos", choices=D.PHOTO_SETS, default="v1",
                    help="training photo set (data.py): v2-v4 add Debian photos")
    ap.add_argument("--val-seed", type=int, default=None,
                    help="data seed of the validation pairs (default seed + 1000003); they are "
                    "made from photo set v1 (or the unseen photos, --val-photos) whatever the "
                    "training set, so validations of runs on different sets compare")
    ap.add_argument("--cache", default=None, help="pair shard dir (default "
                    "/work/.cache/pairs/n{n}_s{seed}, with _pN for photo set vN, v2-v4)")
    ap.add_argument("--init-shards", type=int, default=8)
    ap.add_argument("--reuse", type=float, default=2.0, help="average uses of each pair")
    ap.add_argument("--log-every", type=int, default=25)
    ap.add_argument("--ckpt-minutes", type=float, default=5.0)
    ap.add_argument("--export", default=None, help="f16 safetensors snapshot written with "
                    "each checkpoint (default OUT/latest.safetensors)")
    ap.add_argument("--name", default="makegnn-rootsift")
    ap.add_argument("--freeze-bn-at", type=int, default=250,
                    help="at this step re-estimate BatchNorm statistics exactly over --bn-pairs "
                         "pairs and freeze them for the rest of training (train = inference); "
                         "-1: never (batch statistics throughout, as in session-1 runs)")
    ap.add_argument("--bn-pairs", type=int, default=64)
    ap.add_argument("--val-every", type=int, default=250, help="eval-mode validation period")
    ap.add_argument("--val-pairs", type=int, default=32)
    ap.add_argument("--val-photos", choices=["v1", "unseen"], default="v1",
                    help="validation pairs from the training photos of set v1 (new warps) or "
                    "from data.VAL_UNSEEN's photos, never trained on")
    ap.add_argument("--select", choices=["pr", "r_at_p"], default="pr",
                    help="best*.safetensors by validation precision x recall at the default "
                    "threshold (pr) or by the recall at the ratio test's validation precision over "
                    "a threshold sweep (r_at_p: a calibration-free comparison with the baseline)")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                    help="also keep an exponential moving average of the weights (e.g. 0.999): "
                    "validated beside the raw weights, OUT/ema.safetensors, OUT/best_ema.safetensors")
    args = ap.parse_args()
    global DEVICE
    DEVICE = torch.device(args.device)
    torch.set_num_threads(args.threads)
    model_module.SINKHORN_GRAD_ITERS = args.sinkhorn_grad_iters
    if args.cache is None:
        args.cache = f"/work/.cache/pairs/n{args.n}_s{args.seed}" + (
            "" if args.photos == "v1" else f"_p{args.photos[1:]}")
    if args.export is None:
        args.export = os.path.join(args.out, "latest.safetensors")
    k = args.k if args.k is not None else max(1, round(args.n * 128 / 1000))
    os.makedirs(args.out, exist_ok=True)
    ckpt_path = os.path.join(args.out, "checkpoint.pt")
    log_path = os.path.join(args.out, "log.jsonl")

    cfg = make_config(args.config)
    torch.manual_seed(args.seed)
    model = MaKeGNN(cfg)
    base_steps = 0
    if args.init_from is not None:
        from export import load_model

        loaded = load_model(args.init_from)
        assert loaded.cfg == cfg, f"{args.init_from} is not the --config {args.config} model"
        model.load_state_dict(loaded.state_dict())
        from safetensors import safe_open

        with safe_open(args.init_from, "pt") as f:
            base_steps = int(f.metadata().get("train_steps", "0"))
        args.freeze_bn_at = 0  # the file's statistics were frozen in training: keep them
    elif args.init == "matching":
        model.init_for_matching(14.0)
    model.to(DEVICE)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    rng = np.random.default_rng([args.seed, 987654321])
    step, log, ck = 0, [], None
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        assert Config(**ck["config"]) == cfg, "checkpoint config differs from --config"
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, log = ck["step"], ck["log"]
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
    # validation pairs: new warps of set v1's photos, or of data.VAL_UNSEEN's (--val-photos)
    val_seed = args.seed + D.VAL_SEED_OFFSET if args.val_seed is None else args.val_seed
    val_cache = D.val_cache(args.n, val_seed, args.val_photos)
    val_photos = D.val_photos(args.val_photos)
    val_pairs: list[dict] = []
    for s in range((args.val_pairs + D.SHARD - 1) // D.SHARD):
        sh = D.load_shard(val_cache, s, val_seed, args.n, val_photos)
        val_pairs += [{kk: sh[kk][j] for kk in D.ARRAY_KEYS} for j in range(D.SHARD)]
    val_pairs = val_pairs[: args.val_pairs]
    best_path = os.path.join(args.out, "best.safetensors")
    best_ema_path = os.path.join(args.out, "best_ema.safetensors")
    print(f"{len(photos)} training photos; n={args.n} k={k} batch={args.batch} cache={args.cache}",
          flush=True)
    baseline = ratio_test_val(val_pairs)
    with open(os.path.join(args.out, "val_baseline.json"), "w") as f:
        json.dump(baseline, f)
    print(" ".join(f"{kk}={v:.4f}" for kk, v in baseline.items()), flush=True)

    def val(m) -> dict:
        if args.select == "r_at_p":
            return validate_rp(m, val_pairs, k, args.sinkhorn_iters,
                               baseline["val_ratio_precision"])
        return validate(m, val_pairs, k, args.sinkhorn_iters)

    def score(row: dict, prefix: str = "") -> float:
        if args.select == "r_at_p":
            return row.get(f"{prefix}val_r_at_p", -1.0)
        return row[f"{prefix}val_precision"] * row[f"{prefix}val_recall"]

    best = max([score(r) for r in log if "val_precision" in r], default=-1.0)
    best_ema = max([score(r, "ema_") for r in log if "ema_val_precision" in r], default=-1.0)
    bn_frozen = 0 <= args.freeze_bn_at <= step
    if args.init_from is not None and step == 0:
        # the starting point's validation: best.safetensors is written only when a later
        # validation beats it
        row = {"step": 0, "init_from": args.init_from, "base_steps": base_steps,
               **val(model), "time": time.time()}
        best = score(row)
        best_ema = max(best_ema, best)  # the average starts at these weights
        log.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(" ".join(f"{kk}={v}" for kk, v in row.items() if kk != "time"), flush=True)
    set_train_mode(model, bn_frozen)
    from tqdm import tqdm

    bar = tqdm(total=args.steps, initial=step, mininterval=30, dynamic_ncols=False, ncols=100,
               file=sys.stdout)
    acc = {"loss": 0.0, "loss_match": 0.0, "loss_cls": 0.0, "n": 0, "correct": 0, "pred": 0,
           "gt": 0, "skipped": 0}
    t_last_ckpt = time.time()
    t_window = time.time()
    train_time = 0.0
    while step < args.steps:
        pool.ensure(step)
        if step == args.freeze_bn_at and not bn_frozen:
            estimate_bn_stats(model, pool, args.bn_pairs, k, args.sinkhorn_iters)
            bn_frozen = True
            set_train_mode(model, bn_frozen)
            bar.write(f"step {step}: BatchNorm statistics re-estimated over {args.bn_pairs} pairs "
                      "and frozen")
        idx = rng.integers(0, len(pool), args.batch)
        batch = to_batch([pool.get(int(i)) for i in idx])
        for g in opt.param_groups:
            g["lr"] = lr_at(args, step)
        t0 = time.time()
        with torch.autocast(DEVICE.type, dtype=torch.bfloat16, enabled=args.amp == "bf16"):
            out = model(batch, k=k, sinkhorn_iters=args.sinkhorn_iters)
            loss, parts = compute_loss(out, batch)
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update(model)
        else:
            acc["skipped"] += 1
        train_time += time.time() - t0
        step += 1
        with torch.no_grad():
            for pm, gm in [(out["matches0"], batch["gt_matches0"]),
                           (out["matches1"], batch["gt_matches1"])]:
                c, p, g = match_counts(pm, gm)
                acc["correct"] += c
                acc["pred"] += p
                acc["gt"] += g
        acc["loss"] += loss.item()
        acc["loss_match"] += parts["loss_match"]
        acc["loss_cls"] += parts["loss_cls"]
        acc["n"] += 1
        bar.update(1)
        if step % args.log_every == 0 or step == args.steps:
            dt = time.time() - t_window
            row = {"step": step, "loss": acc["loss"] / acc["n"],
                   "loss_match": acc["loss_match"] / acc["n"],
                   "loss_cls": acc["loss_cls"] / acc["n"],
                   "precision": acc["correct"] / max(1, acc["pred"]),
                   "recall": acc["correct"] / max(1, acc["gt"]),
                   "lr": lr_at(args, step - 1), "s_per_step": dt / acc["n"],
                   "pairs": len(pool), "skipped": acc["skipped"], "bn_frozen": bn_frozen,
                   "time": time.time()}
            if step % args.val_every == 0 or step == args.steps:
                row.update(val(model))
                if score(row) > best:
                    best = score(row)
                    export_snapshot(best_path, model, args.name, base_steps + step)
                if ema is not None:
                    averaged = ema.copy_of(model)
                    row.update({f"ema_{kk}": v for kk, v in val(averaged).items()})
                    if score(row, "ema_") > best_ema:
                        best_ema = score(row, "ema_")
                        export_snapshot(best_ema_path, averaged, args.name, base_steps + step)
            log.append(row)
            with open(log_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            bar.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                               for k, v in row.items() if k != "time"))
            acc = {k: 0 if isinstance(v, int) else 0.0 for k, v in acc.items()}
            t_window = time.time()
        if (step % args.log_every == 0 and time.time() - t_last_ckpt > args.ckpt_minutes * 60) \
                or step == args.steps:
            save_checkpoint(ckpt_path, model, opt, step, cfg, rng, log, args, ema)
            export_snapshot(args.export, model, args.name, base_steps + step)
            if ema is not None:
                export_snapshot(os.path.join(args.out, "ema.safetensors"), ema.copy_of(model),
                                args.name, base_steps + step)
            t_last_ckpt = time.time()
            bar.write(f"checkpoint step {step}; model {train_time:.0f}s, data "
                      f"{pool.gen_time:.0f}s for {pool.gen_pairs} pairs")
    bar.close()
    print("done", flush=True)


if __name__ == "__main__":
    main()

"""Learning diagnostics: is the network using its attention, has it moved from its init, does
the matchability predictor separate matchable points?

    $PY train/diagnostics.py weights/makegnn_rootsift.safetensors --pairs 16 --n 1024

prints, on validation pairs of the unseen photos (data.VAL_UNSEEN, never trained on):
- attention entropy per block divided by log(number of keys) (1.0 = uniform, a plain mean),
  averaged over queries, heads and pairs, in eval mode at the service's sampling ratio;
- per parameter group: rms of the weights and of the matching-init weights of the same shape
  (``model.init_for_matching`` with seed 0), and ``||W - W0|| / ||W0||`` where W0 is that init;
- the matchability predictor's AUC per BCAS layer (matchable vs non-matchable GT points).

train.py logs the same figures (attention entropy, relative change from the run's own initial
weights, gradient norm per group, AUC) with every validation.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict

import numpy as np
import torch

torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data as D  # noqa: E402
from model import GEOMETRY_KEYS, Attention, MaKeGNN  # noqa: E402

SERVICE_RATIO = 128 / 2000


def group_of(name: str) -> str:
    """Parameter group of a state-dict name, as the diagnostics and train.py's per-group
    learning rates split the network."""
    parts = name.split(".")
    if parts[0] == "final_proj" or name.startswith("proj_"):
        return "final_proj"
    if parts[0] == "bin_score":
        return "bin_score"
    if parts[0] == "kenc":
        return "encoder"
    if parts[0] == "bcas":
        return "bcas_predictor"
    stage = parts[0]  # ica / mkaca
    if ".attn.q." in name or ".attn.k." in name:
        return f"{stage}_qk"
    if ".attn." in name:
        return f"{stage}_v_merge"
    if ".mlp.lins." in name:
        last = parts[-2] == "1"  # MLP(2D, 2D, D): lins.1 is the zero-initialised output layer
        return f"{stage}_mlp_out" if last else f"{stage}_mlp_in"
    return f"{stage}_other"


def is_weight(name: str, t: torch.Tensor) -> bool:
    return t.is_floating_point() and "running" not in name and "bns" not in name \
        and ".bn." not in name


def group_norms(state: dict[str, torch.Tensor], ref: dict[str, torch.Tensor] | None = None
                ) -> dict[str, dict[str, float]]:
    """Per group: rms of the weights, and with ``ref`` the relative change ||W - W0|| / ||W0||
    (W0 = ref; groups whose reference is all zero report the change's rms instead)."""
    acc: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0.0, 0.0])
    for k, v in state.items():
        if not is_weight(k, v):
            continue
        g = group_of(k)
        v = v.detach().double()
        a = acc[g]
        a[0] += float((v * v).sum())
        a[1] += v.numel()
        if ref is not None and k in ref:
            r = ref[k].detach().double()
            a[2] += float(((v - r) ** 2).sum())
            a[3] += float((r * r).sum())
    out = {}
    for g, (ss, cnt, dd, rr) in sorted(acc.items()):
        row = {"rms": (ss / max(cnt, 1)) ** 0.5}
        if ref is not None:
            row["rel_change"] = (dd / rr) ** 0.5 if rr > 0 else float("nan")
            row["change_rms"] = (dd / max(cnt, 1)) ** 0.5
        out[g] = row
    return out


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count 1/2)."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="stable")
    ranks = np.empty(len(allv))
    sorted_v = allv[order]
    # average ranks for ties
    i = 0
    while i < len(allv):
        j = i
        while j + 1 < len(allv) and sorted_v[j + 1] == sorted_v[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    rp = ranks[: len(pos)].sum()
    return float((rp - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def real_part(pair: dict) -> dict:
    """A cached pair with the padding rows cut away (padding is appended after the real rows)."""
    m = int(pair.get("nreal0", len(pair["kpts0"])))
    n = int(pair.get("nreal1", len(pair["kpts1"])))
    out = dict(pair)
    for keys, c in zip(D.POINT_KEYS, (m, n)):
        for k in keys:
            if k in pair:
                out[k] = pair[k][:c]
    return out


def to_input(pair: dict) -> dict:
    d = {}
    for k in ["kpts0", "kpts1", "desc0", "desc1", "scores0", "scores1"] + GEOMETRY_KEYS:
        if k in pair:
            d[k] = torch.from_numpy(np.asarray(pair[k], np.float32))[None]
    size = torch.tensor([[D.WIDTH, D.HEIGHT]], dtype=torch.float32)
    d["size0"], d["size1"] = size, size.clone()
    return d


@torch.no_grad()
def forward_diagnostics(model: MaKeGNN, pairs: list[dict], ratio: float = SERVICE_RATIO,
                        sinkhorn_iters: int = 100) -> dict:
    """Attention entropy per block (eval mode) and matchability AUC per BCAS layer."""
    was = [m.training for m in model.modules()]
    model.eval()
    attn = {name: mod for name, mod in model.named_modules() if isinstance(mod, Attention)}
    for mod in attn.values():
        mod.record = []
    pos: dict[int, list] = defaultdict(list)
    neg: dict[int, list] = defaultdict(list)
    try:
        for pair in pairs:
            pr = real_part(pair)
            out = model(to_input(pr), ratio=ratio, sinkhorn_iters=sinkhorn_iters)
            gt = np.concatenate([pr["gt_matches0"], pr["gt_matches1"]]).astype(np.int64)
            for li, (g0, g1) in enumerate(out["gammas"]):
                g = torch.cat([g0[0], g1[0]]).float().numpy()
                pos[li].append(g[gt >= 0])
                neg[li].append(g[gt == -1])
        ent = {name.removesuffix(".attn"): float(np.mean(mod.record))
               for name, mod in attn.items() if mod.record}
    finally:
        for mod in attn.values():
            mod.record = None
        for m, w in zip(model.modules(), was):
            m.training = w
    aucs = {f"bcas.{li}": auc(np.concatenate(pos[li]), np.concatenate(neg[li])) for li in pos}
    return {"attention_entropy": ent, "matchability_auc": aucs}


def summarise_entropy(ent: dict[str, float]) -> dict[str, float]:
    """Entropy per block kind over layers: ica self/cross, mkaca infuse/refine/intra/inter."""
    acc: dict[str, list[float]] = defaultdict(list)
    for name, v in ent.items():
        parts = name.split(".")
        acc[f"{parts[0]}.{parts[2]}"].append(v)
    return {k: float(np.mean(v)) for k, v in sorted(acc.items())}


def init_reference(model: MaKeGNN, seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    ref = MaKeGNN(model.cfg)
    ref.init_for_matching(14.0)
    return ref.state_dict()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("weights")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--val-seed", type=int, default=1 + D.VAL_SEED_OFFSET)
    ap.add_argument("--ratio", type=float, default=SERVICE_RATIO)
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    from eval import load_any

    model = load_any(args.weights)
    pairs = D.load_pairs(D.val_cache(args.n, args.val_seed, "unseen"), args.val_seed, args.n,
                         args.pairs, D.val_photos("unseen"))
    res = forward_diagnostics(model, pairs, args.ratio)
    res["entropy_by_block"] = summarise_entropy(res["attention_entropy"])
    res["groups"] = group_norms(model.state_dict(), init_reference(model))
    fp = model.final_proj.weight.detach().double()
    eye = torch.eye(fp.shape[0], dtype=torch.float64)
    scale = float(torch.diagonal(fp).mean())
    res["final_proj"] = {"diag_mean": scale,
                         "offdiag_rms": float((fp - scale * eye).pow(2).mean().sqrt()),
                         "bin_score": float(model.bin_score.detach()[0])}
    print("attention entropy / log(keys), mean over layers (1 = uniform):")
    for k, v in res["entropy_by_block"].items():
        print(f"  {k:14s} {v:.4f}")
    print("per block:", " ".join(f"{k}={v:.4f}" for k, v in res["attention_entropy"].items()))
    print("matchability AUC:", " ".join(f"{k}={v:.3f}" for k, v in res["matchability_auc"].items()))
    print("group                 rms       rel_change_vs_init  change_rms")
    for g, r in res["groups"].items():
        print(f"  {g:18s} {r['rms']:.5f}   {r['rel_change']:.4f}            {r['change_rms']:.5f}")
    print("final_proj:", json.dumps(res["final_proj"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

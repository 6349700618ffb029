"""Regenerate the Rust parity fixtures under tests/fixtures/ from this reference.

    python train/make_fixtures.py [--out tests/fixtures] [--check]

Writes, for a small random MaKeGNN model, a small random SuperGlue-config model, and a small
MaKeGNN model with a sharp final projection (scores far beyond the scaling-form Sinkhorn's f32
range, as signed descriptors under a well-trained projection give: the engine's log-domain path):
  <name>.safetensors        the weights, in the engine's format (docs/weights.md)
  <name>_cases.safetensors  inputs, options and every intermediate the Rust tests compare;
and, for the geometric-consistency rescoring (rescore.py), the small MaKeGNN model again with a
rescorer in its metadata (tiny_makegnn_rescored) and its cases: whole forwards with SIFT sizes and
orientations, and the rescoring stage alone on chosen inputs (the circle's seam, orientations of
any turn, no consensus, exact ties).
With --check it regenerates into a temporary folder and fails if any committed tensor differs
(the CI guard that the Rust engine is tested against what the reference computes today): floats
within 1e-5 of their largest magnitude, integers exactly, except the sharp model's matches and
assignment scores, judged by tests/parity.rs's near-tie rule (``TIE_MODELS``), since its
near-tied matches fall by each CPU's f32 rounding.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from export import save_model
import model as M
import rescore as R
from model import Config, MaKeGNN

torch.use_deterministic_algorithms(True)


def randomize(model: MaKeGNN, gen: torch.Generator, proj_scale: float = 6.0) -> None:
    """Give every BatchNorm non-trivial statistics so that folding is exercised."""
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            c = mod.num_features
            mod.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
            mod.running_var.copy_(0.5 + torch.rand(c, generator=gen))
            mod.weight.data.copy_(1 + 0.1 * torch.randn(c, generator=gen))
            mod.bias.data.copy_(0.1 * torch.randn(c, generator=gen))
        if isinstance(mod, torch.nn.Linear):
            mod.bias.data.copy_(0.05 * torch.randn(mod.bias.shape, generator=gen))
    # Keep residual paths dominant and the final projection near a scaled identity, so that a
    # random model still finds matches between the related descriptor sets of make_pair.
    for mod in model.modules():
        if hasattr(mod, "lins") and isinstance(mod.lins, torch.nn.ModuleList):
            mod.lins[-1].weight.data.mul_(0.3)
    dim = model.cfg.descriptor_dim
    model.final_proj.weight.data.copy_(proj_scale * torch.eye(dim)
                                       + 0.05 * torch.randn(dim, dim, generator=gen))
    model.bin_score.data.fill_(0.5)


def make_pair(gen, m, n, dim, w=640, h=480, overlap=0.7, dup=0, same_point=False):
    """Image B sees a shifted, noisy copy of part of image A, so matches exist."""
    kp0 = torch.rand(m, 2, generator=gen) * torch.tensor([w - 1.0, h - 1.0])
    d0 = torch.randn(m, dim, generator=gen)
    common = min(int(overlap * min(m, n)), m, n)
    kp1 = torch.rand(n, 2, generator=gen) * torch.tensor([w - 1.0, h - 1.0])
    d1 = torch.randn(n, dim, generator=gen)
    if common > 0:
        shift = torch.tensor([7.0, -5.0])
        kp1[:common] = (kp0[:common] + shift + 0.5 * torch.randn(common, 2, generator=gen)).clamp(
            torch.tensor([0.0, 0.0]), torch.tensor([w - 1.0, h - 1.0]))
        d1[:common] = d0[:common] + 0.3 * torch.randn(common, dim, generator=gen)
        perm = torch.randperm(n, generator=gen)
        kp1, d1 = kp1[perm], d1[perm]
    if dup > 0:  # the same location detected twice (different orientation -> descriptor)
        kp0[m - dup:] = kp0[:dup]
        kp1[n - dup:] = kp1[:dup]
    if same_point:
        kp0[:] = torch.tensor([100.5, 200.25])
        kp1[:] = torch.tensor([300.0, 50.0])
    s0 = torch.rand(m, generator=gen)
    s1 = torch.rand(n, generator=gen)
    return dict(kpts0=kp0, kpts1=kp1, desc0=d0, desc1=d1, scores0=s0, scores1=s1,
                size0=torch.tensor([float(w), float(h)]), size1=torch.tensor([float(w), float(h)]))


# name, M, N, options, extra pair args
CASES = [
    ("basic", 60, 45, {}, {}),
    ("unequal", 120, 37, {"threshold": 0.05}, {}),
    ("explicit_k", 80, 90, {"k": 12, "sinkhorn_iters": 30}, {}),
    ("k_above_n", 5, 7, {"k": 8}, {}),
    ("one_one", 1, 1, {"threshold": 0.0}, {}),
    ("one_many", 1, 30, {}, {}),
    ("empty0", 0, 10, {}, {}),
    ("empty1", 10, 0, {}, {}),
    ("empty_both", 0, 0, {}, {}),
    ("duplicates", 64, 64, {"k": 16}, {"dup": 20}),
    ("one_point", 40, 33, {"k": 5}, {"same_point": True}),
    ("ratio", 300, 250, {"ratio": 0.2}, {"w": 1024, "h": 300}),
    ("large", 10000, 10000, {"threshold": 0.0}, {}),
    # Pruning (docs/model.md "Pruning"): thresholds at which the tiny model prunes some points
    # in every layer; no gamma lies within PRUNE_MARGIN of them.
    ("prune", 200, 150, {"prune": 0.47}, {}),
    ("prune_k", 120, 90, {"prune": 0.5, "k": 20, "threshold": 0.05}, {}),
    # Early exit (docs/model.md "Early exit"): the tiny models check after their first layer,
    # where the sharp one has about 55% of its points confident after the check's 20 Sinkhorn
    # iterations (and about a third after 100): it exits at 0.3 and runs on at 0.95 (the plain
    # tiny model runs on in all of them). At 0.45 it exits on the check's iterations where a
    # check on the full 100 would not ("exit_check", last so that the other cases keep their
    # seeds).
    ("exit", 150, 120, {"exit_confidence": 0.3}, {}),
    ("exit_not", 150, 120, {"exit_confidence": 0.95}, {}),
    ("exit_prune", 150, 120, {"exit_confidence": 0.3, "prune": 0.4}, {}),
    ("exit_check", 150, 120, {"exit_confidence": 0.45}, {}),
]
PRUNE_CASES = {"prune", "prune_k", "exit", "exit_not", "exit_prune", "exit_check"}  # BCAS layers needed
PRUNE_MARGIN = 2e-5
LARGE = {"large"}


def run_case(model: MaKeGNN, pair: dict, opts: dict) -> dict:
    data = {k: v[None] for k, v in pair.items()}
    kw = dict(ratio=opts.get("ratio", 128.0 / 2000.0), k=opts.get("k"),
              sinkhorn_iters=opts.get("sinkhorn_iters", 100), threshold=opts.get("threshold", 0.2),
              prune=opts.get("prune", 0.0), exit_confidence=opts.get("exit_confidence", 0.0))
    with torch.no_grad():
        out = model(data, keep=True, **kw)
    if kw["prune"] > 0:
        for g0, g1 in out["gammas"]:
            near = float(torch.cat([g0, g1], 1).sub(kw["prune"]).abs().min())
            assert near > PRUNE_MARGIN, f"a gamma lies {near} from the pruning threshold"
    for _, share, lp in out.get("exit_checks", []):
        # Neither the share nor any row's or column's best entry is at its decision boundary.
        p = lp[0].exp()
        best = torch.cat([p[:-1].max(1).values, p[:, :-1].max(0).values])
        near = float((best - M.EXIT_POINT_CONFIDENCE).abs().min())
        assert near > PRUNE_MARGIN, f"a plan entry lies {near} from EXIT_POINT_CONFIDENCE"
        assert abs(share - kw["exit_confidence"]) > 0.02, f"exit share {share} at the option"
    return out


def case_tensors(name: str, pair: dict, opts: dict, out: dict, large: bool) -> dict[str, torch.Tensor]:
    t = {f"{name}.in.{k}": v.clone() for k, v in pair.items()}
    o = {
        "threshold": opts.get("threshold", 0.2),
        "sinkhorn_iters": opts.get("sinkhorn_iters", 100),
        "ratio": opts.get("ratio", 128.0 / 2000.0),
        "k": opts.get("k", -1),
    }
    t[f"{name}.opt"] = torch.tensor([o["threshold"], o["sinkhorn_iters"], o["ratio"], o["k"]],
                                    dtype=torch.float64)
    if "exit_confidence" in opts:
        t[f"{name}.exit_confidence"] = torch.tensor([opts["exit_confidence"]], dtype=torch.float64)
        t[f"{name}.layers_run"] = torch.tensor([out["layers_run"]], dtype=torch.int64)
    if "prune" in opts:
        t[f"{name}.prune"] = torch.tensor([opts["prune"]], dtype=torch.float64)
        # The points each image has active after every BCAS layer (0/1).
        for i, (a0, a1) in enumerate(out["active"]):
            t[f"{name}.bcas{i}.active0"] = a0.to(torch.int64)
            t[f"{name}.bcas{i}.active1"] = a1.to(torch.int64)
    for key in ("matches0", "matches1"):
        t[f"{name}.out.{key}"] = out[key][0].to(torch.int64).contiguous()
    for key in ("mscores0", "mscores1", "gamma0", "gamma1"):
        t[f"{name}.out.{key}"] = out[key][0].contiguous()
    if "enc0" in out:
        t[f"{name}.enc0"] = out["enc0"][0].contiguous()
        t[f"{name}.enc1"] = out["enc1"][0].contiguous()
    feats = out["feats"]
    for i, (a, b) in enumerate(feats):
        if large and i != len(feats) - 1:
            continue
        t[f"{name}.layer{i}.f0"] = a[0].contiguous()
        t[f"{name}.layer{i}.f1"] = b[0].contiguous()
    for i, ((g0, g1), (i0, i1)) in enumerate(zip(out["gammas"], out["indices"])):
        t[f"{name}.bcas{i}.gamma0"] = g0[0].contiguous()
        t[f"{name}.bcas{i}.gamma1"] = g1[0].contiguous()
        t[f"{name}.bcas{i}.idx0"] = i0[0].to(torch.int64).contiguous()
        t[f"{name}.bcas{i}.idx1"] = i1[0].to(torch.int64).contiguous()
    if "log_p" in out and not large:
        t[f"{name}.log_p"] = out["log_p"][0].contiguous()
    return {k: v.detach().clone().contiguous() for k, v in t.items()}


TINY = Config(descriptor_dim=32, heads=4, ica_layers=2, bcas_layers=2,
              encoder_channels=[16, 32], encoder_scores=False)
# name -> (config, final projection scale, cases (None: all))
MODELS = {
    "tiny_makegnn": (TINY, 6.0, None),
    "tiny_superglue": (Config(descriptor_dim=32, heads=4, ica_layers=3, bcas_layers=0,
                              encoder_channels=[16, 32], encoder_scores=True), 6.0,
                       {c[0] for c in CASES} - PRUNE_CASES),
    "tiny_makegnn_sharp": (TINY, 45.0, {"basic", "unequal", "explicit_k", "duplicates",
                                        "one_point", "ratio", "exit", "exit_not", "exit_prune",
                                        "exit_check"}),
}


def generate(outdir: str, with_large: bool = True) -> None:
    os.makedirs(outdir, exist_ok=True)
    for mi, (mname, (cfg, proj_scale, only)) in enumerate(MODELS.items()):
        gen = torch.Generator().manual_seed(1234 + mi)
        torch.manual_seed(1234 + mi)
        model = MaKeGNN(cfg)
        randomize(model, gen, proj_scale)
        model.eval()
        save_model(model, os.path.join(outdir, f"{mname}.safetensors"), name=mname, version="test")
        tensors: dict[str, torch.Tensor] = {}
        names = []
        for ci, (cname, m, n, opts, extra) in enumerate(CASES):
            large = cname in LARGE
            if only is not None and cname not in only:
                continue
            if large and (not with_large or cfg.bcas_layers == 0):
                continue  # the SuperGlue config's 10k case would need a 4x10k^2 attention fixture
            pgen = torch.Generator().manual_seed(100 * mi + ci)
            pair = make_pair(pgen, m, n, cfg.descriptor_dim, **extra)
            out = run_case(model, pair, opts)
            tensors.update(case_tensors(cname, pair, opts, out, large))
            names.append(cname)
            nm = int((out["matches0"] >= 0).sum())
            act = f" layers run {out['layers_run']}" if "exit_checks" in out else ""
            if "active" in out:
                act += " active after each layer " + ", ".join(
                    f"{int(a0.sum())}/{int(a1.sum())}" for a0, a1 in out["active"])
            print(f"{mname}/{cname}: M={m} N={n} matches={nm}{act}", file=sys.stderr)
        save_file(tensors, os.path.join(outdir, f"{mname}_cases.safetensors"),
                  metadata={"cases": json.dumps(names)})
        if mname == "tiny_makegnn":
            rescored_fixtures(model, outdir)


# The fixtures' rescorer: every feature, weights of realistic signs, a floor below the model's
# default threshold, so that some candidates are kept and some dropped.
FIXTURE_RESCORER = R.Rescorer(cols=[0, 1, 2, 3, 4], mu=[0.5, 2.0, 2.0, 0.3, 0.3],
                              sd=[2.0, 0.9, 0.9, 0.6, 0.4], w=[1.5, -0.3, -0.2, -0.6, -0.8],
                              b=0.8, threshold=0.45, consensus=0.3, floor=0.05)
RESCORE_PAIRS = [("pair_basic", 90, 80, {}), ("pair_unequal", 150, 60, {"threshold": 0.3})]


def geometry(gen: torch.Generator, n: int, turn: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Sizes (log-normal around 6 px) and orientations in [0, 2 pi) + ``turn`` turns."""
    size = (6.0 * torch.exp(0.6 * torch.randn(n, generator=gen))).float()
    ori = (2 * torch.pi * (torch.rand(n, generator=gen) + turn)).float()
    return size, ori


def rescored_fixtures(model: MaKeGNN, outdir: str) -> None:
    """tiny_makegnn_rescored(.safetensors, _cases.safetensors): whole forwards (the network's
    candidates above the floor, rescored, kept above the threshold: the request's, else the
    rescorer's) and stage-only cases (``stage.*``: rescore_pair on given matches and scores)."""
    r = FIXTURE_RESCORER
    name = "tiny_makegnn_rescored"
    save_model(model, os.path.join(outdir, f"{name}.safetensors"), name=name, version="test",
               extra={"rescorer": r.dumps()})
    tensors: dict[str, torch.Tensor] = {}
    names = []
    for ci, (cname, m, n, opts) in enumerate(RESCORE_PAIRS):
        gen = torch.Generator().manual_seed(500 + ci)
        pair = make_pair(gen, m, n, model.cfg.descriptor_dim)
        (z0, o0), (z1, o1) = geometry(gen, m), geometry(gen, n, turn=-0.5)
        out = run_case(model, pair, {"threshold": r.floor})
        m0, s0 = out["matches0"][0].numpy(), out["mscores0"][0].numpy()
        p = R.rescore_pair(r, m0, s0, {"kscale": z0.numpy(), "kori": o0.numpy()},
                           {"kscale": z1.numpy(), "kori": o1.numpy()})
        t = torch.tensor(opts.get("threshold", r.threshold), dtype=torch.float32).numpy()
        keep = torch.from_numpy(p > t)
        f0 = torch.from_numpy(np.where(p > t, m0, -1))
        f1 = torch.full((n,), -1, dtype=torch.int64)
        g1 = torch.zeros(n)
        f1[f0[keep]] = torch.nonzero(keep).flatten()
        g1[f0[keep]] = torch.from_numpy(p)[keep]
        inputs = pair | {"sizes0": z0, "sizes1": z1, "oris0": o0, "oris1": o1}
        tensors |= {f"{cname}.in.{k}": v.contiguous() for k, v in inputs.items()}
        tensors |= {f"{cname}.out.matches0": f0,
                    f"{cname}.out.matches1": f1,
                    f"{cname}.out.mscores0": torch.from_numpy(np.where(p > t, p, 0).astype(np.float32)),
                    f"{cname}.out.mscores1": g1,
                    f"{cname}.opt.threshold": torch.tensor([float(t)])}
        names.append(cname)
        print(f"{name}/{cname}: M={m} N={n} candidates={int((p > 0).sum())} kept={int(keep.sum())}",
              file=sys.stderr)
    for cname, m0, s0, g0, g1 in stage_cases():
        p = R.rescore_pair(r, m0, s0, {"kscale": g0[0], "kori": g0[1]},
                           {"kscale": g1[0], "kori": g1[1]})
        tensors |= {f"stage.{cname}.matches0": torch.from_numpy(m0.astype(np.int64)),
                    f"stage.{cname}.scores0": torch.from_numpy(s0),
                    f"stage.{cname}.sizes0": torch.from_numpy(g0[0]),
                    f"stage.{cname}.oris0": torch.from_numpy(g0[1]),
                    f"stage.{cname}.sizes1": torch.from_numpy(g1[0]),
                    f"stage.{cname}.oris1": torch.from_numpy(g1[1]),
                    f"stage.{cname}.p": torch.from_numpy(p)}
        print(f"{name}/stage.{cname}: candidates={int((p > 0).sum())} above threshold="
              f"{int((p > r.threshold).sum())}", file=sys.stderr)
    save_file(tensors, os.path.join(outdir, f"{name}_cases.safetensors"),
              metadata={"cases": json.dumps(names),
                        "stages": json.dumps([c[0] for c in stage_cases()])})


def stage_cases():
    """(name, matches0, scores0, (sizes0, oris0), (sizes1, oris1)) for the stage alone."""
    rng = np.random.default_rng(7)
    f32 = np.float32

    def pair(m, n, rot, noise, turn0=0.0, turn1=0.0, outliers=0.2):
        m0 = np.where(rng.uniform(size=m) < 0.7, rng.integers(0, n, m), -1)
        m0[m0 >= 0] = rng.permutation(n)[:int((m0 >= 0).sum())]
        s0 = np.where(m0 >= 0, rng.uniform(0, 1, m), 0).astype(f32)
        z0 = (6 * np.exp(0.6 * rng.normal(size=m))).astype(f32)
        o0 = (2 * np.pi * (rng.uniform(size=m) + turn0)).astype(f32)
        z1 = (6 * np.exp(0.6 * rng.normal(size=n))).astype(f32)
        o1 = (2 * np.pi * (rng.uniform(size=n) + turn1)).astype(f32)
        i = np.nonzero(m0 >= 0)[0]
        good = rng.uniform(size=len(i)) > outliers
        z1[m0[i[good]]] = (z0[i[good]] * 1.4 * np.exp(0.1 * rng.normal(size=good.sum()))).astype(f32)
        o1[m0[i[good]]] = (o0[i[good]] + rot + noise * rng.normal(size=good.sum())
                           + 2 * np.pi * (turn1 - turn0)).astype(f32)
        return m0, s0, (z0, o0), (z1, o1)

    yield ("consistent",) + pair(300, 250, 1.0, 0.1)
    yield ("seam",) + pair(200, 200, np.pi - 0.02, 0.1)
    yield ("turns",) + pair(150, 180, -2.0, 0.2, turn0=-1.5, turn1=2.0)
    m0, s0, g0, g1 = pair(80, 90, 0.5, 0.1)
    yield ("no_consensus", m0, (s0 * 0.25).astype(f32), g0, g1)
    yield ("none", np.full(40, -1), np.zeros(40, f32), (g0[0][:40], g0[1][:40]),
           (g1[0][:50], g1[1][:50]))
    # exact ties: orientation differences of two values only, an even number of each
    m0, s0, (z0, o0), (z1, o1) = pair(60, 60, 0.0, 0.0, outliers=0.0)
    i = np.nonzero(m0 >= 0)[0]
    if len(i) % 2:
        m0[i[-1]], i = -1, i[:-1]
    o0[i] = 1.0
    o1[m0[i]] = np.where(np.arange(len(i)) % 2 == 0, 1.5, 2.5).astype(f32)
    yield ("ties", m0, np.maximum(s0, 0.6).astype(f32) * (m0 >= 0), (z0, o0), (z1, o1))


# Models whose final projection is sharp enough that the reference's own plan has near-ties: the
# platform's f32 rounding (log_p agreed to about 2e-6 of its range between two machines) may decide a
# near-tied match either way and moves the assignment scores by up to about 2e-5. For these, the
# check applies tests/parity.rs's rule: a match may differ only where the committed log_p has a
# near-tie (top two of the row or the column within TIE_EPS), those rows and columns leave the
# score comparison, and the other scores agree within SCORE_TOL.
TIE_MODELS = {"tiny_makegnn_sharp"}
TIE_EPS = 1e-3
SCORE_TOL = 1e-3


def near_tie(lp: torch.Tensor, i: int, j: int) -> bool:
    """Row i or column j of the committed log-assignment (dustbin last) is a near-tie."""
    def gap(v: torch.Tensor) -> bool:
        top = torch.sort(v, descending=True).values
        return top.numel() < 2 or float(top[0] - top[1]) < TIE_EPS
    m, n = lp.shape[0] - 1, lp.shape[1] - 1
    return gap(lp[i, :n]) or gap(lp[:m, j])


def judged_keys(case: str) -> list[str]:
    """The tensors of a tie model's case that ``compare_outputs`` judges."""
    return [f"{case}.out.{k}" for k in ("matches0", "matches1", "mscores0", "mscores1")]


def compare_outputs(a, b, case: str) -> list[str]:
    """A tie model's case: its matches and assignment scores (of equal shapes and dtypes) by the
    near-tie rule."""
    m0a, m1a, s0a, s1a = (a.get_tensor(k) for k in judged_keys(case))
    m0b, m1b, s0b, s1b = (b.get_tensor(k) for k in judged_keys(case))
    if torch.equal(m0a, m0b) and not torch.equal(m1a, m1b):  # as parity.rs: both or neither
        return [f"{case}.out.matches1: values differ"]
    lp = a.get_tensor(f"{case}.log_p").float()
    # (pruned cases keep the plan of their active points only: no row is judged a near-tie)
    full = lp.numel() == (m0a.numel() + 1) * (m1a.numel() + 1)
    lp = lp.reshape(m0a.numel() + 1, m1a.numel() + 1) if full else None
    keep0 = torch.ones(m0a.numel(), dtype=torch.bool)
    keep1 = torch.ones(m1a.numel(), dtype=torch.bool)
    problems = []
    for i in torch.nonzero(m0a != m0b).flatten().tolist():
        for j in (int(m0a[i]), int(m0b[i])):
            if j >= 0:
                if lp is None or not near_tie(lp, i, j):
                    problems.append(f"{case}: row {i} matched {int(m0b[i])}, committed "
                                    f"{int(m0a[i])}, no near-tie")
                keep1[j] = False
        keep0[i] = False
    keep1 &= m1a == m1b
    for name, sa, sb, keep in (("mscores0", s0a, s0b, keep0), ("mscores1", s1a, s1b, keep1)):
        if keep.any() and float((sa[keep] - sb[keep]).abs().max()) > SCORE_TOL:
            problems.append(f"{case}.out.{name}: values differ")
    return problems


def compare(committed: str, fresh: str) -> list[str]:
    problems = []
    for fname in sorted(os.listdir(fresh)):
        a_path, b_path = os.path.join(committed, fname), os.path.join(fresh, fname)
        if not os.path.exists(a_path):
            problems.append(f"{fname}: not committed")
            continue
        with safe_open(a_path, "pt") as a, safe_open(b_path, "pt") as b:
            if set(a.keys()) != set(b.keys()):
                problems.append(f"{fname}: tensor names differ")
                continue
            tie_cases = set()
            if fname.removesuffix("_cases.safetensors") in TIE_MODELS:
                tie_cases = {k.split(".")[0] for k in b.keys() if ".out.matches0" in k}
            judged = {k for case in tie_cases for k in judged_keys(case)}
            for k in b.keys():
                ta, tb = a.get_tensor(k), b.get_tensor(k)
                if ta.shape != tb.shape or ta.dtype != tb.dtype:
                    problems.append(f"{fname}:{k}: shape/dtype differ")
                    tie_cases.discard(k.split(".")[0])
                elif k in judged:
                    continue
                elif ta.is_floating_point():
                    tol = 1e-5 * max(1.0, float(tb.abs().max()) if tb.numel() else 1.0)
                    if ta.numel() and float((ta - tb).abs().max()) > tol:
                        problems.append(f"{fname}:{k}: values differ")
                elif not torch.equal(ta, tb):
                    problems.append(f"{fname}:{k}: values differ")
            for case in sorted(tie_cases):
                problems += [f"{fname}:{x}" for x in compare_outputs(a, b, case)]
    return problems


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures"))
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            generate(tmp)
            problems = compare(args.out, tmp)
        if problems:
            print("fixtures differ from the reference:\n  " + "\n  ".join(problems))
            sys.exit(1)
        print("fixtures match the reference")
    else:
        generate(args.out)


if __name__ == "__main__":
    main()

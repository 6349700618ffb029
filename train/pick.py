"""Score candidate weights on validation pairs against the NN + ratio test, so the weights to ship
are picked, and their match threshold calibrated, without the held-out sets.

    $PY train/pick.py --val-pairs 128 --rp --sweep 0.2,0.3 \
        shipped=weights/makegnn_rootsift.safetensors new=RUN/ema.safetensors \
        "mix=blend(RUN/ema.safetensors,RUN/best_ema.safetensors,0.5)"

A candidate is LABEL=PATH (safetensors or training checkpoint) or LABEL=blend(A,B,W): the weights
(1 - W) * A + W * B, element-wise over every floating-point tensor (A and B must be the same
configuration, e.g. two snapshots of one run). Pairs: by default 1024-keypoint warps of the unseen
photos (data.VAL_UNSEEN, never trained on; ``--val-photos v1`` for training photos), data seed
``--val-seed``, in ``--cache`` (default ``data.val_cache(n, val_seed, kind)``, the directory
``train.py`` validates from; generated here when missing), counted exactly as ``train.py``
validates (eval mode, the service's sampling ratio, both directions, predictions on ignored points
left out). A candidate "dominates" the ratio test when both its precision and its recall are
higher. ``--write LABEL=OUT`` exports one candidate as an f16 safetensors file
(``export.save_model``).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import model as M  # noqa: E402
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


@torch.no_grad()
def projected(model: MaKeGNN, pairs: list[dict], ratio: float) -> list[tuple]:
    """Per pair: the final projections (mA, mB) and the GT, from one forward pass: everything the
    optimal-matching stage needs, so the dustbin score can be varied without the network."""
    model.eval()
    out, cap = [], []
    hook = model.final_proj.register_forward_hook(lambda _m, _i, o: cap.append(o))
    try:
        for pair in pairs:
            b = T.to_batch([T.real_part(pair)])
            cap.clear()
            model(b, ratio=ratio, sinkhorn_iters=1)
            out.append((cap[0], cap[1], b["gt_matches0"], b["gt_matches1"]))
    finally:
        hook.remove()
    return out


@torch.no_grad()
def dustbin_counts(proj: list[tuple], z: float, threshold: float = 0.2) -> dict:
    """Validation counts (as ``train.validate_sweep`` counts) with the dustbin score set to z."""
    c = p = g = n = 0
    for md0, md1, gt0, gt1 in proj:
        log_p = M.optimal_matching(md0, md1, md0.new_tensor([z]), 100)
        res = M.extract_matches(log_p, threshold)
        for pm, gm in [(res["matches0"], gt0), (res["matches1"], gt1)]:
            cc, pp, gg = T.match_counts(pm, gm)
            c, p, g = c + cc, p + pp, g + gg
        n += int((res["matches0"] >= 0).sum())
    return {"val_precision": c / max(1, p), "val_recall": c / max(1, g),
            "val_matches": n / max(1, len(proj))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("candidates", nargs="+", help="LABEL=PATH or LABEL=blend(A,B,W)")
    ap.add_argument("--cache", default=None, help="validation shard dir (default: train.py's "
                    "for --n and --val-seed, data.val_cache)")
    ap.add_argument("--val-seed", type=int, default=1 + D.VAL_SEED_OFFSET,
                    help="data seed of the pairs (default 1000004, train.py's validation seed)")
    ap.add_argument("--val-pairs", type=int, default=128)
    ap.add_argument("--val-photos", choices=["v1", "unseen"], default="unseen",
                    help="pairs of the training photos of set v1 or of data.VAL_UNSEEN's")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--ratio", type=float, default=T.SERVICE_RATIO,
                    help="BCAS sampling ratio (default: the service's, 128/2000)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--unmatched-px", type=float, default=D.UNMATCHED_PX, metavar="U",
                    help="GT labels as train.py --unmatched-px (3: the 3-5 px near misses count "
                    "as wrong, as in evaluation)")
    ap.add_argument("--sweep", default="0.2", help="match thresholds to score at (one forward "
                    "pass per pair), e.g. 0.1,0.15,0.2,0.25,0.3,0.4; 0.2 is the service default")
    ap.add_argument("--dustbin", default=None, metavar="Z,Z,...",
                    help="also score each candidate with its dustbin score set to each value (the "
                    "network's output does not depend on it: one forward pass, then Sinkhorn per "
                    "value); the pick rule below chooses one, which --write uses")
    ap.add_argument("--rp", action="store_true",
                    help="also report each candidate's recall at the ratio test's precision over "
                    "train.RP_THRESHOLDS (0.02-0.80) and the threshold that reaches it (what "
                    "train.py's val_r_at_p), from the same forward passes")
    ap.add_argument("--write", default=None, metavar="LABEL=OUT")
    ap.add_argument("--name", default="makegnn-rootsift")
    ap.add_argument("--version", default=None, help="version metadata of --write")
    ap.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                    help="further metadata of --write (e.g. train_steps=5000), repeatable")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.cache is None:
        args.cache = D.val_cache(args.n, args.val_seed, args.val_photos)
    pairs = D.load_pairs(args.cache, args.val_seed, args.n, args.val_pairs,
                         D.val_photos(args.val_photos), args.unmatched_px)
    base = T.ratio_test_val(pairs)
    bp, br = base["val_ratio_precision"], base["val_ratio_recall"]
    print(f"{len(pairs)} validation pairs (seed {args.val_seed}, photos {args.val_photos}), "
          f"n={args.n}, sampling ratio {args.ratio:g}")
    print("| candidate | precision | recall | P x R | matches/pair | dominates ratio test |")
    print("|---|---|---|---|---|---|")
    print(f"| NN + ratio 0.8 | {bp:.3f} | {br:.3f} | {bp * br:.3f} | - | - |")
    models, fitted = {}, {}
    for c in args.candidates:
        label, spec = c.split("=", 1)
        model = load_candidate(spec)
        models[label] = model
        thresholds = [float(x) for x in args.sweep.split(",")]
        extra_t = T.RP_THRESHOLDS if args.rp else []
        sweep = T.validate_sweep(model, pairs, args.ratio, 100, sorted({*thresholds, *extra_t}))
        for t in thresholds:
            r = sweep[t]
            p, rc = r["val_precision"], r["val_recall"]
            name = label if thresholds == [0.2] else f"{label} @ {t:g}"
            print(f"| {name} | {p:.3f} | {rc:.3f} | {p * rc:.3f} | {r['val_matches']:.0f} | "
                  f"{'yes' if p > bp and rc > br else 'no'} |", flush=True)
        if args.rp:
            rc, t = T.recall_at_precision(sweep, bp)
            where = f"@ {t:g}" if t is not None else "(no threshold reaches it)"
            print(f"| {label}: recall at the ratio test's precision {where} | "
                  f"{sweep[t]['val_precision'] if t is not None else 0:.3f} | {rc:.5f} | - | "
                  f"{sweep[t]['val_matches'] if t is not None else 0:.0f} | "
                  f"{'yes' if rc > br else 'no'} |", flush=True)
        if args.dustbin:
            proj = projected(model, pairs, args.ratio)
            rows = []
            for z in [float(x) for x in args.dustbin.split(",")]:
                r = dustbin_counts(proj, z)
                p, rc = r["val_precision"], r["val_recall"]
                rows.append((p > bp and rc > br, p * rc, z))
                print(f"| {label}, dustbin {z:g} | {p:.3f} | {rc:.3f} | {p * rc:.3f} | "
                      f"{r['val_matches']:.0f} | {'yes' if rows[-1][0] else 'no'} |", flush=True)
            # pick: the highest P x R among the values that dominate the ratio test, else overall
            dom, _, z = max(rows)
            fitted[label] = z
            print(f"| {label}: picked dustbin {z:g} ({'dominates' if dom else 'does not dominate'}"
                  f" the ratio test; learned {float(model.bin_score.detach()):.4f}) | | | | | |", flush=True)
    if args.write:
        label, out = args.write.split("=", 1)
        extra = {}
        if label in fitted:
            extra["dustbin_fitted_on"] = f"{len(pairs)} validation pairs, seed {args.val_seed}"
            extra["dustbin_learned"] = f"{float(models[label].bin_score.detach()):.6f}"
            with torch.no_grad():
                models[label].bin_score.fill_(fitted[label])
        save_model(models[label], out, f16=True, name=args.name,
                   version=args.version or label,
                   extra={"selected_by": "train/pick.py", **extra,
                          **dict(m.split("=", 1) for m in args.meta)})
        print(f"wrote {out}")


if __name__ == "__main__":
    main()

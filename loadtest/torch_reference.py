"""PyTorch reference on the same pairs and thread count as the Rust engine baseline.

    python loadtest/torch_reference.py --weights weights/makegnn_rootsift.safetensors \
        --pairs pairs.mkgp --threads 2 --duration 20 --rust-matches rust_matches.json --json torch.json

Runs train/model.py (loaded with train/export.py's load_model) in eval mode under
torch.inference_mode with torch.set_num_threads(THREADS), one pair per forward (B = 1), forwards
one after another, with the model's defaults (100 log-domain Sinkhorn iterations, threshold 0.2,
ratio 128/2000). Reports pairs/s and, against the Rust engine's matches of the same pairs, the
fraction of keypoints whose match is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "train"))
from pairs_io import read_pairs  # noqa: E402
from export import load_model  # noqa: E402


def to_data(p: dict) -> dict:
    d = {}
    for i, key in enumerate(("image0", "image1")):
        im = p[key]
        d[f"kpts{i}"] = torch.from_numpy(im["keypoints"])[None]
        d[f"desc{i}"] = torch.from_numpy(im["descriptors"])[None]
        d[f"size{i}"] = torch.tensor([[im["width"], im["height"]]], dtype=torch.float32)
        if im["scores"] is not None:
            d[f"scores{i}"] = torch.from_numpy(im["scores"])[None]
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="weights/makegnn_rootsift.safetensors")
    ap.add_argument("--pairs", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of timed forwards")
    ap.add_argument("--min-forwards", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=2, help="untimed forwards first")
    ap.add_argument("--rust-matches", help="JSON from makegnn-loadtest engine --matches-out")
    ap.add_argument("--json")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    model = load_model(args.weights)
    dim, pairs = read_pairs(args.pairs)
    datas = [to_data(p) for p in pairs]
    matches = []
    with torch.inference_mode():
        for d in datas:  # reference pass: the matches of every distinct pair
            matches.append(model(d)["matches0"][0].numpy().astype(np.int32))
        for i in range(args.warmup):
            model(datas[i % len(datas)])
        times = []
        t_start = time.perf_counter()
        i = 0
        while time.perf_counter() - t_start < args.duration or i < args.min_forwards:
            t0 = time.perf_counter()
            model(datas[i % len(datas)])
            times.append(time.perf_counter() - t0)
            i += 1
        total = time.perf_counter() - t_start
    out = {
        "threads": args.threads,
        "torch": torch.__version__,
        "weights": args.weights,
        "pairs_file": args.pairs,
        "distinct_pairs": len(pairs),
        "keypoints": sorted({len(p["image0"]["keypoints"]) for p in pairs}),
        "forwards": len(times),
        "window_s": total,
        "throughput": len(times) / total,
        "latency_ms": {"p50": float(np.percentile(times, 50) * 1e3),
                       "p99": float(np.percentile(times, 99) * 1e3),
                       "mean": float(np.mean(times) * 1e3),
                       "max": float(np.max(times) * 1e3)},
    }
    truth_c = truth_m = truth_t = 0
    for p, m in zip(pairs, matches):
        if p["truth"] is not None:
            t = p["truth"]
            truth_m += int((m >= 0).sum())
            truth_c += int(((m >= 0) & (m == t)).sum())
            truth_t += int((t >= 0).sum())
    if truth_t:
        out["accuracy"] = {"correct": truth_c, "matched": truth_m, "truth": truth_t,
                           "precision": truth_c / truth_m if truth_m else None,
                           "recall": truth_c / truth_t}
    if args.rust_matches:
        with open(args.rust_matches) as f:
            rust = {p["id"]: np.array(p["matches0"], np.int32) for p in json.load(f)["pairs"]}
        eq = tot = full = 0
        matched_eq = matched_tot = 0
        for p, m in zip(pairs, matches):
            r = rust.get(p["id"])
            if r is None or len(r) != len(m):
                continue
            eq += int((r == m).sum())
            tot += len(m)
            full += int(np.array_equal(r, m))
            sel = (r >= 0) | (m >= 0)
            matched_eq += int((r[sel] == m[sel]).sum())
            matched_tot += int(sel.sum())
        out["equal_matches"] = {
            "keypoints_compared": tot,
            "fraction_equal": eq / tot if tot else None,
            "fraction_equal_among_matched": matched_eq / matched_tot if matched_tot else None,
            "pairs_identical": full,
            "pairs_compared": sum(1 for p in pairs if p["id"] in rust),
        }
    print(f"pytorch {torch.__version__}, {args.threads} threads: {out['throughput']:.2f} pairs/s "
          f"({len(times)} forwards in {total:.1f} s), forward p50 {out['latency_ms']['p50']:.1f} ms")
    if "equal_matches" in out:
        e = out["equal_matches"]
        fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
        print(f"  matches equal to the Rust engine's: {fmt(e['fraction_equal'])} of keypoints "
              f"({fmt(e['fraction_equal_among_matched'])} among matched), "
              f"{e['pairs_identical']}/{e['pairs_compared']} pairs identical")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()

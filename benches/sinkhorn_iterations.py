"""Sinkhorn iterations against time and accuracy through a running server: lone requests (the
default layout), the full model and early exit + pruning, each at 100 and at 20 Sinkhorn
iterations (`MatchOptions.sinkhorn_iterations`), on the LightGlue benchmark's real pairs
(Oxford graffiti 1-3 and the first 12 TUM fr3 office pairs) at 1024 and 2048 keypoints. Median
time per request over three timed passes after a warm-up pass, and the matches' precision.

    makegnn serve &
    python benches/sinkhorn_iterations.py --server 127.0.0.1:50051

Needs the training venv (torch, opencv) and the Python client on the path (as lightglue.py).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "train"))
sys.path.insert(0, os.path.join(ROOT, "clients", "python", "src"))
import eval as E  # noqa: E402
from makegnn_client import Client  # noqa: E402

VARIANTS = [("full, 100 iterations", {}),
            ("full, 20 iterations", {"sinkhorn_iterations": 20}),
            ("exit 0.3 + pruning 0.05, 100 iterations",
             {"exit_confidence": 0.3, "prune_threshold": 0.05}),
            ("exit 0.3 + pruning 0.05, 20 iterations",
             {"exit_confidence": 0.3, "prune_threshold": 0.05, "sinkhorn_iterations": 20})]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--tum-pairs", type=int, default=12)
    ap.add_argument("--passes", type=int, default=3)
    args = ap.parse_args()
    print("| keypoints | variant | median ms | precision | layers run |")
    print("|---|---|---|---|---|")
    for n in (1024, 2048):
        pairs = E.graf_set(n) + E.tum_set(n)[:args.tum_pairs]
        with Client(args.server) as c:
            for name, opts in VARIANTS:
                times, prec, layers = [], [], []
                for rep in range(args.passes + 1):
                    for p in pairs:
                        f0, f1 = p["f0"], p["f1"]
                        t = time.perf_counter()
                        r = c.match(f0["kpts"], f0["desc"], f0["size"], f1["kpts"], f1["desc"],
                                    f1["size"], **opts)
                        dt = time.perf_counter() - t
                        if rep == 0:
                            continue  # warm-up pass
                        times.append(dt)
                        if rep == 1:
                            m0 = np.asarray(r.matches0)
                            met = E.homography_metrics(p, m0) if "H" in p else E.pose_metrics(p, m0)
                            prec.append(met["precision"])
                            layers.append(r.layers_run)
                print(f"| {n} | {name} | {1000 * np.median(times):.0f} | "
                      f"{100 * np.mean(prec):.1f} | {np.mean(layers):.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Adaptive computation against time and accuracy through a running server: lone requests (the
default layout), the full model against pruning, early exit and both, and the full model at 20
Sinkhorn iterations (`MatchOptions.sinkhorn_iterations`), on the LightGlue benchmark's real pairs
(Oxford graffiti 1-3 and the first 12 TUM fr3 office pairs) at 1024 and 2048 keypoints.

Every pair runs every variant in turn (so that load drifts reach all variants alike), one warm-up
pass and then --passes timed passes. Per variant: the median time per request, the median over
pairs and passes of its time over the full model's on the same pair and pass, the matches'
precision, and the BCAS + MKACA layers run.

    makegnn serve &
    python benches/adaptive.py --server 127.0.0.1:50051 [--doc docs/benchmarks.md]

Needs the training venv (torch, opencv) and the Python client on the path (as lightglue.py).
With --doc it rewrites that file's section between the adaptive:begin/end markers.
"""
from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "train"))
sys.path.insert(0, os.path.join(ROOT, "clients", "python", "src"))
import eval as E  # noqa: E402
from makegnn_client import Client  # noqa: E402

VARIANTS = [("full", {}),
            ("full, 20 Sinkhorn iterations", {"sinkhorn_iterations": 20}),
            ("pruning 0.1", {"prune_threshold": 0.1}),
            ("exit 0.3", {"exit_confidence": 0.3}),
            ("exit 0.3 + pruning 0.05", {"exit_confidence": 0.3, "prune_threshold": 0.05}),
            ("exit 0.3 + pruning 0.1", {"exit_confidence": 0.3, "prune_threshold": 0.1})]
BEGIN, END = "<!-- adaptive:begin -->", "<!-- adaptive:end -->"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--tum-pairs", type=int, default=12)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--doc", default=None)
    args = ap.parse_args()
    rows = ["| keypoints | variant | median ms | time / full (median) | precision | layers run |",
            "|---|---|---|---|---|---|"]
    with Client(args.server, timeout=600.0) as c:
        c.wait_for_ready(60)
        info = c.model_info()
        for n in (1024, 2048):
            pairs = E.graf_set(n) + E.tum_set(n)[:args.tum_pairs]
            times = {name: [] for name, _ in VARIANTS}
            ratios = {name: [] for name, _ in VARIANTS}
            prec = {name: [] for name, _ in VARIANTS}
            layers = {name: [] for name, _ in VARIANTS}
            for rep in range(args.passes + 1):
                for p in pairs:
                    f0, f1 = p["f0"], p["f1"]
                    got = {}
                    for name, opts in VARIANTS:
                        t = time.perf_counter()
                        r = c.match(f0["kpts"], f0["desc"], f0["size"], f1["kpts"], f1["desc"],
                                    f1["size"], keypoint_scores0=f0["scores"],
                                    keypoint_scores1=f1["scores"], **opts)
                        got[name] = time.perf_counter() - t
                        if rep == 1:
                            m0 = np.asarray(r.matches0)
                            met = E.homography_metrics(p, m0) if "H" in p else E.pose_metrics(p, m0)
                            prec[name].append(met["precision"])
                            layers[name].append(r.layers_run)
                    if rep == 0:
                        continue  # warm-up pass
                    for name in got:
                        times[name].append(got[name])
                        ratios[name].append(got[name] / got["full"])
                print(f"{n}: pass {rep} done", file=sys.stderr, flush=True)
            for name, _ in VARIANTS:
                rows.append(f"| {n} | {name} | {1000 * np.median(times[name]):.0f} | "
                            f"{np.median(ratios[name]):.2f} | {100 * np.mean(prec[name]):.1f} | "
                            f"{np.mean(layers[name]):.2f} |")
    table = "\n".join(rows)
    print(table)
    if not args.doc:
        return
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo")
                if l.startswith("model name")), "?")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=ROOT).stdout.strip()
    when = datetime.datetime.now(datetime.timezone.utc)
    section = "\n".join([
        BEGIN, "## Adaptive computation on real pairs", "",
        "    makegnn serve &",
        f"    python benches/adaptive.py --server 127.0.0.1:50051 --tum-pairs {args.tum_pairs} "
        f"--passes {args.passes} --doc docs/benchmarks.md", "",
        f"Written on {when:%Y-%m-%d %H:%M UTC} (commit `{commit}`), {cpu}, {os.cpu_count()} "
        f"cores, nothing else running; weights `{info.name}` `{info.version}`; lone requests "
        "(the default layout: a lone request spreads over the cores), time at the client "
        f"including gRPC. Oxford graffiti 1-3 and the first {args.tum_pairs} TUM fr3 office "
        f"pairs, RootSIFT; each pair runs every variant in turn, {args.passes} timed passes "
        "after a warm-up pass. 'time / full' is the median over pairs and passes of a "
        "variant's time over the full model's on the same pair in the same pass. Precision "
        "as in the LightGlue section (3 px; epipolar 5e-4).", "",
        table, "", END])
    doc = open(args.doc).read()
    if BEGIN in doc:
        a, b = doc.index(BEGIN), doc.index(END) + len(END)
        doc = doc[:a] + section + doc[b:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + section + "\n"
    open(args.doc, "w").write(doc)
    print(f"wrote {args.doc}", file=sys.stderr)


if __name__ == "__main__":
    main()

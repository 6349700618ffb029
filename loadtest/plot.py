"""Plots of a bench.sh results directory and of the engine bench, as PNG.

    python loadtest/plot.py RESULTS_DIR [--out docs/img] [--engine-json docs/bench_engine.json]
                            [--engine-md docs/bench_engine.md]

latency_vs_load.png            open-loop p50/p99/p99.9 of accepted requests and the rejected
                               fraction against the offered rate
throughput_vs_concurrency.png  closed-loop throughput (and p50/p99) against concurrency, with the
                               engine-only and PyTorch baselines
engine_latency_vs_keypoints.png  MaKeGNN vs SuperGlue config, engine latency per pair
peak_memory_vs_keypoints.png   peak heap per forward, both configs
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import load_engine_bench, load_results  # noqa: E402


def rejected_fraction(j):
    sent = j["sent"] or 1
    return sum(j["errors"].values()) / sent


def plot_latency_vs_load(r, out):
    runs = r["open"]
    if not runs:
        return None
    x = [j["offered"] for j in runs]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for key, label, style in (("p50", "p50", "o-"), ("p99", "p99", "s-"), ("p999", "p99.9", "^-")):
        ax.plot(x, [j["latency_ms"][key] for j in runs], style, label=f"{label} (accepted)")
    ax.set_yscale("log")
    ax.set_xlabel("offered load (requests/s, open loop)")
    ax.set_ylabel("latency from scheduled send (ms)")
    peak = r["meta"].get("peak")
    if peak:
        ax.axvline(peak, color="gray", ls="--", lw=1)
        ax.text(peak, ax.get_ylim()[1], " peak", va="top", color="gray")
    ax2 = ax.twinx()
    ax2.plot(x, [100 * rejected_fraction(j) for j in runs], "x:", color="tab:red", label="rejected %")
    ax2.set_ylabel("rejected (%)", color="tab:red")
    ax2.set_ylim(0, 100)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left")
    kp = runs[0]["run"]["keypoints"]
    ax.set_title(f"Latency vs load ({kp} keypoints per image)")
    fig.tight_layout()
    p = os.path.join(out, "latency_vs_load.png")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def plot_throughput(r, out):
    runs = r["closed"]
    if not runs:
        return None
    c = [j["run"]["concurrency"] for j in runs]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(c, [j["throughput"] for j in runs], "o-", label="server (gRPC, closed loop)")
    if r["engine"]:
        ax.axhline(r["engine"]["throughput"], color="tab:green", ls="--",
                   label=f"engine only ({r['engine']['throughput']:.1f}/s)")
        ax.axhline(0.9 * r["engine"]["throughput"], color="tab:green", ls=":", lw=1,
                   label="90% of engine only")
    if r["torch"]:
        ax.axhline(r["torch"]["throughput"], color="tab:purple", ls="--",
                   label=f"PyTorch reference ({r['torch']['throughput']:.2f}/s)")
    ax.set_xscale("log", base=2)
    ax.set_xticks(c, [str(v) for v in c])
    ax.set_xlabel("concurrency (requests in flight)")
    ax.set_ylabel("throughput (pairs/s)")
    ax.set_ylim(bottom=0)
    ax2 = ax.twinx()
    ax2.plot(c, [j["latency_ms"]["p50"] for j in runs], "s:", color="tab:orange", label="p50 ms")
    ax2.plot(c, [j["latency_ms"]["p99"] for j in runs], "^:", color="tab:red", label="p99 ms")
    ax2.set_ylabel("latency (ms)")
    ax2.set_ylim(bottom=0)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="lower right", fontsize=8)
    ax.set_title(f"Throughput vs concurrency ({runs[0]['run']['keypoints']} keypoints per image)")
    fig.tight_layout()
    p = os.path.join(out, "throughput_vs_concurrency.png")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def plot_engine(rows, out, key, ylabel, name, title):
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for cfg in sorted({r["config"] for r in rows}):
        for t in sorted({r["threads"] for r in rows}):
            sel = sorted((r for r in rows if r["config"] == cfg and r["threads"] == t),
                         key=lambda r: r["keypoints"])
            if sel:
                ax.plot([r["keypoints"] for r in sel], [r[key] for r in sel], "o-",
                        label=f"{cfg}, {t} thread{'s' if t > 1 else ''}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("keypoints per image")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    p = os.path.join(out, name)
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--engine-json", default="docs/bench_engine.json")
    ap.add_argument("--engine-md", default="docs/bench_engine.md")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    r = load_results(args.results)
    rows = load_engine_bench(args.engine_json, args.engine_md)
    made = [
        plot_latency_vs_load(r, args.out),
        plot_throughput(r, args.out),
        plot_engine(rows, args.out, "median_ms", "engine latency per pair (ms, median)",
                    "engine_latency_vs_keypoints.png", "Engine latency: MaKeGNN vs SuperGlue config"),
        plot_engine(rows, args.out, "peak_heap_mib", "peak heap per forward (MiB)",
                    "peak_memory_vs_keypoints.png", "Peak memory: MaKeGNN vs SuperGlue config"),
    ]
    for p in made:
        if p:
            print(f"wrote {p}")
    if not rows:
        print(f"no engine bench rows ({args.engine_json} / {args.engine_md}): "
              "run `cargo bench --bench engine` for the keypoint plots")


if __name__ == "__main__":
    main()

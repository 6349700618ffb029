"""Write a load section of docs/benchmarks.md from a bench.sh results directory and print the
load checks with PASS/FAIL (exit status 1 when a check fails or lacks data).

    python loadtest/report.py RESULTS_DIR [--doc docs/benchmarks.md] [--img docs/img] [--section load]

The section sits between `<!-- NAME:begin -->` and `<!-- NAME:end -->` (`load` for synthetic
features, `load-real` for real ones); the rest of the file is kept (the file is created when
missing). Plots are linked when they exist in --img.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import load_results  # noqa: E402

EQUAL_MATCHES_MIN = 0.99  # fraction of matched keypoints with the identical match


def fmt(v, d=2):
    return "-" if v is None else f"{v:.{d}f}"


def errs(j):
    return ", ".join(f"{k} {v}" for k, v in sorted(j["errors"].items())) or "none"


def checks(r):
    out = []  # (name, ok: bool|None, detail)
    eng, closed, opens, torch = r["engine"], r["closed"], r["open"], r["torch"]
    peak = max((j["throughput"] for j in closed), default=None)
    if eng and peak:
        ratio = peak / eng["throughput"]
        out.append(("server throughput >= 90% of engine-only", ratio >= 0.9,
                    f"peak {peak:.2f} pairs/s vs engine-only {eng['throughput']:.2f} = {100 * ratio:.1f}%"))
    else:
        out.append(("server throughput >= 90% of engine-only", None, "missing data"))
    by_pct = {j["pct"]: j for j in opens}
    j80 = by_pct.get(80)
    if j80 and j80["latency_ms"]["count"]:
        l = j80["latency_ms"]
        out.append(("at 80% of peak rate p99 <= 3x p50", l["p99"] <= 3 * l["p50"] and not j80["errors"],
                    f"p50 {l['p50']:.1f} ms, p99 {l['p99']:.1f} ms ({l['p99'] / max(l['p50'], 1e-9):.2f}x), errors: {errs(j80)}"))
    else:
        out.append(("at 80% of peak rate p99 <= 3x p50", None, "missing data"))
    j150 = by_pct.get(150)
    if j150 and peak:
        e = j150["errors"]
        rex = e.get("RESOURCE_EXHAUSTED", 0)
        other = {k: v for k, v in e.items() if k != "RESOURCE_EXHAUSTED"}
        lim = j150["run"].get("server_limits") or {}
        kp = 2 * max(int(k) for k in j150["latency_by_keypoints_ms"]) if j150["latency_by_keypoints_ms"] else 2048
        cap = min(lim.get("max_queued_requests", 64), lim.get("max_queued_keypoints", 32768) // max(kp, 1))
        c_lat = [j["latency_ms"]["p99"] for j in closed if j["run"]["concurrency"] <= 2]
        base = max(c_lat) if c_lat else 0.0
        # Worst queue wait a full queue can cause, plus service time, with 50% margin.
        bound = 1.5 * (1e3 * cap / peak + base)
        p99 = j150["latency_ms"]["p99"]
        tp_ok = j150["throughput"] >= 0.9 * peak
        ok = rex > 0 and not other and p99 <= bound and tp_ok
        out.append(("at 150% of peak: excess rejected with RESOURCE_EXHAUSTED, accepted p99 bounded", ok,
                    f"{rex} RESOURCE_EXHAUSTED of {j150['sent']} ({100 * rex / max(j150['sent'], 1):.1f}%), "
                    f"other errors: {other or 'none'}; accepted p99 {p99:.0f} ms <= bound {bound:.0f} ms "
                    f"(queue of {cap} pairs / peak + p99 at c<=2, x1.5); accepted throughput "
                    f"{j150['throughput']:.2f} ({100 * j150['throughput'] / peak:.0f}% of peak)"))
    else:
        out.append(("at 150% of peak: excess rejected with RESOURCE_EXHAUSTED, accepted p99 bounded", None, "missing data"))
    if eng and torch:
        ratio = eng["throughput"] / torch["throughput"]
        eq = (torch.get("equal_matches") or {}).get("fraction_equal_among_matched")
        ok = ratio >= 3 and eq is not None and eq >= EQUAL_MATCHES_MIN
        out.append(("Rust engine >= 3x PyTorch pair throughput, equal matches", ok,
                    f"{eng['throughput']:.2f} vs {torch['throughput']:.2f} pairs/s = {ratio:.1f}x; "
                    f"equal matches {fmt(eq, 4)} of matched keypoints "
                    f"({torch['equal_matches']['pairs_identical']}/{torch['equal_matches']['pairs_compared']} pairs identical; need >= {EQUAL_MATCHES_MIN})"))
    else:
        out.append(("Rust engine >= 3x PyTorch pair throughput, equal matches", None, "missing data"))
    return out, peak


def server_cols(j):
    s = j.get("server") or {}
    return (fmt(s.get("mean_batch_size")), fmt(s.get("mean_queue_ms"), 1), fmt(s.get("mean_compute_ms"), 1))


def acc(j):
    a = j.get("accuracy")
    return fmt(a and a.get("precision"), 3)


def raw_json(d: str) -> str:
    """Where the raw results are, as a repository path (never a path of this machine)."""
    rel = os.path.relpath(os.path.abspath(d), os.getcwd())
    return f"`{rel}`" if not rel.startswith("..") and not os.path.isabs(rel) else "the run's results directory (`OUT`, not committed)"


def section(r, results, peak, img_rel, name="load", img_dir="docs/img"):
    m = r["meta"]
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    title = "## Load test" if name == "load" else "## Load test on real RootSIFT features"
    L = [begin, title, ""]
    L.append(f"Written by `loadtest/bench.sh` on {m.get('date', '?')} (commit `{m.get('commit', '?')}`), "
             f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores; server `{m.get('server_cmd', '?')}`; "
             f"weights `{m.get('weights', 'weights/makegnn_rootsift.safetensors')}`; "
             f"{m.get('keypoints', '?')} keypoints per image, {m.get('features', 'synthetic (RootSIFT-like, 80% overlap)')} features, "
             f"{m.get('pairs', '?')} distinct pairs; the load generator runs on "
             f"the same cores at nice {m.get('client_nice', 0)}. Raw JSON: {raw_json(r['dir'])}.")
    L.append("")
    L.append("### Checks")
    L.append("")
    L.append("| check | result | detail |\n|---|---|---|")
    for name, ok, detail in results:
        L.append(f"| {name} | {'PASS' if ok else ('FAIL' if ok is False else 'NO DATA')} | {detail} |")
    L.append("")
    eng, torch = r["engine"], r["torch"]
    L.append("### Baselines")
    L.append("")
    L.append("| run | layout | pairs/s | forward p50 ms | p99 ms | correct matches |\n|---|---|---|---|---|---|")
    if eng:
        L.append(f"| engine only (`makegnn::engine::Model`, no gRPC) | {eng['workers']} workers x {eng['threads_per_worker']} thread | "
                 f"{eng['throughput']:.2f} | {eng['latency_ms']['p50']:.1f} | {eng['latency_ms']['p99']:.1f} | {acc(eng)} |")
    if torch:
        a = torch.get("accuracy") or {}
        L.append(f"| PyTorch reference (train/model.py, torch {torch['torch']}) | 1 process, set_num_threads({torch['threads']}) | "
                 f"{torch['throughput']:.2f} | {torch['latency_ms']['p50']:.1f} | {torch['latency_ms']['p99']:.1f} | {fmt(a.get('precision'), 3)} |")
    if eng and torch:
        L.append("")
        L.append(f"Rust engine / PyTorch: **{eng['throughput'] / torch['throughput']:.1f}x** pair throughput on the same pairs and 2 threads.")
    L.append("")
    L.append("### Concurrency sweep (closed loop, unary)")
    L.append("")
    L.append("| concurrency | pairs/s | % of engine-only | p50 ms | p90 | p99 | p99.9 | max | errors | mean batch | queue ms | compute ms | correct |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for j in r["closed"] + r["stream"]:
        l = j["latency_ms"]
        pct = f"{100 * j['throughput'] / eng['throughput']:.0f}%" if eng else "-"
        name = str(j["run"]["concurrency"]) + (" (MatchStream)" if j["run"]["api"] == "stream" else "")
        L.append(f"| {name} | {j['throughput']:.2f} | {pct} | {l['p50']:.1f} | {l['p90']:.1f} | {l['p99']:.1f} | "
                 f"{l['p999']:.1f} | {l['max']:.1f} | {errs(j)} | " + " | ".join(server_cols(j)) + f" | {acc(j)} |")
    L.append("")
    L.append(f"### Rate sweep (open loop, uniform arrivals, latency from the scheduled send time; peak = {fmt(peak)} pairs/s)")
    L.append("")
    L.append("| % of peak | offered req/s | accepted pairs/s | p50 ms | p90 | p99 | p99.9 | max | errors | send lag p99 ms | mean batch | queue ms | compute ms |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for j in r["open"]:
        l = j["latency_ms"]
        lag = (j.get("send_lag_ms") or {}).get("p99")
        L.append(f"| {j['pct']}% | {j['offered']:.2f} | {j['throughput']:.2f} | {l['p50']:.1f} | {l['p90']:.1f} | {l['p99']:.1f} | "
                 f"{l['p999']:.1f} | {l['max']:.1f} | {errs(j)} | {fmt(lag, 1)} | " + " | ".join(server_cols(j)) + " |")
    L.append("")
    L.append("Queue and compute times and batch sizes come from the server's `/metrics`, diffed over each measured window.")
    L.append("")
    for f, cap in (("throughput_vs_concurrency.png", "Throughput vs concurrency"),
                   ("latency_vs_load.png", "Latency vs load"),
                   ("engine_latency_vs_keypoints.png", "Engine latency vs keypoints, MaKeGNN vs SuperGlue config"),
                   ("peak_memory_vs_keypoints.png", "Peak memory vs keypoints")):
        if os.path.exists(os.path.join(img_dir, f)):
            L.append(f"![{cap}]({img_rel}/{f})")
            L.append("")
    L.append(end)
    return "\n".join(L)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("--doc", default="docs/benchmarks.md")
    ap.add_argument("--img", default="docs/img")
    ap.add_argument("--section", default="load", help="marker name: <!-- NAME:begin --> ... <!-- NAME:end -->")
    args = ap.parse_args()
    r = load_results(args.results)
    results, peak = checks(r)
    img_rel = os.path.relpath(args.img, os.path.dirname(os.path.abspath(args.doc)) or ".")
    sec = section(r, results, peak, img_rel, args.section, args.img)
    begin, end = f"<!-- {args.section}:begin -->", f"<!-- {args.section}:end -->"
    text = ""
    if os.path.exists(args.doc):
        with open(args.doc) as f:
            text = f.read()
    if begin in text and end in text:
        pre, rest = text.split(begin, 1)
        post = rest.split(end, 1)[1]
        text = pre + sec + post
    else:
        text = (text.rstrip() + "\n\n" if text else "# Benchmarks\n\n") + sec + "\n"
    with open(args.doc, "w") as f:
        f.write(text)
    print(f"wrote {args.doc}")
    print()
    bad = False
    for name, ok, detail in results:
        tag = "PASS" if ok else ("FAIL" if ok is False else "NO DATA")
        bad |= ok is not True
        print(f"[{tag}] {name}: {detail}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

"""Load the JSON files of a bench.sh results directory (shared by plot.py and report.py)."""

from __future__ import annotations

import glob
import json
import os
import re


def _load(path):
    with open(path) as f:
        return json.load(f)


def load_results(d: str) -> dict:
    r = {"dir": d, "closed": [], "open": [], "stream": [], "engine": None, "torch": None, "meta": {}}
    for p in sorted(glob.glob(os.path.join(d, "closed_c*.json"))):
        r["closed"].append(_load(p))
    r["closed"].sort(key=lambda x: x["run"]["concurrency"])
    for p in sorted(glob.glob(os.path.join(d, "open_p*.json"))):
        j = _load(p)
        m = re.search(r"open_p(\d+)", p)
        j["pct"] = int(m.group(1)) if m else None
        r["open"].append(j)
    r["open"].sort(key=lambda x: x["run"]["rate"])
    for p in sorted(glob.glob(os.path.join(d, "stream_*.json"))):
        r["stream"].append(_load(p))
    for key in ("engine", "torch", "meta"):
        p = os.path.join(d, f"{key}.json")
        if os.path.exists(p):
            r[key] = _load(p)
    return r


def load_engine_bench(json_path: str | None, md_path: str | None) -> list[dict]:
    """Rows {config, keypoints, threads, median_ms, peak_heap_mib} from the engine bench: the
    JSON (see loadtest/README.md for the format) when present, else the markdown table that
    `cargo bench --bench engine` writes to docs/bench_engine.md."""
    if json_path and os.path.exists(json_path):
        return _load(json_path)["rows"]
    rows = []
    if not md_path or not os.path.exists(md_path):
        return rows
    header = None
    with open(md_path) as f:
        for line in f:
            if not line.startswith("|"):
                header = None
                continue
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells
                continue
            if set(line.strip()) <= set("|-: "):
                continue
            if "config" in header and "median ms" in header and "peak heap MiB" in header:
                row = dict(zip(header, cells))
                try:
                    rows.append({"config": row["config"], "keypoints": int(row["keypoints"]),
                                 "threads": int(row["threads"]),
                                 "median_ms": float(row["median ms"]),
                                 "peak_heap_mib": float(row["peak heap MiB"])})
                except (KeyError, ValueError):
                    pass
    return rows

"""Calibrate a served weights file's default thresholds for pose: on the validation pairs of the
12 unseen photos (never the held-out warps or the dev sets), each kind of pair is swept over a
grid of thresholds and the threshold with the highest mean homography AUC@3px of RANSAC and
USAC-MAGSAC (`eval.py`'s estimators) is chosen, ties going to the lower threshold:

    cargo run --release -- serve --weights weights/makegnn_rootsift.safetensors &
    python train/pose_threshold.py --server 127.0.0.1:50051 --pairs 512 \\
        --weights weights/makegnn_rootsift.safetensors --write OUT.safetensors --version V

Two kinds of pair, two thresholds: pairs sent without SIFT geometry answer with the network's
Sinkhorn scores (the file's `match_threshold`); pairs sent with it answer with the rescored scores
(the `rescorer`'s threshold; its candidates are the network's matches above its floor). Every
mutual candidate comes back once per pair
and kind (request threshold 0) and is re-thresholded per grid point. `--write` copies `--weights`
with both chosen thresholds in its metadata (tensors unchanged). Needs the Python client
(`pip install -e clients/python`).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import eval as E  # noqa: E402
import rescore as R  # noqa: E402

KEYS = [key for key, *_ in E.ESTIMATORS]  # RANSAC and USAC-MAGSAC, as in eval.py
PLAIN, RESCORED = "without geometry", "with geometry (rescored)"  # the two kinds of pair


def grid(spec: str) -> list[float]:
    """``lo:hi:step`` (inclusive) or a comma-separated list."""
    if ":" in spec:
        lo, hi, step = (float(x) for x in spec.split(":"))
        return [round(lo + i * step, 4) for i in range(int(round((hi - lo) / step)) + 1)]
    return [float(x) for x in spec.split(",") if x]


def choose(table: dict[float, list[dict]]) -> float:
    """The declared rule: the highest mean AUC@3px of the two estimators, ties to the lower."""
    return max(table, key=lambda t: (round(E.mean_auc(table[t]), 12), -t))


def write(weights: str, out: str, plain: float, rescored: float | None,
          version: str | None) -> None:
    """``weights`` with ``match_threshold`` = ``plain`` and the rescorer's threshold =
    ``rescored`` (its other parameters kept); the tensors are copied unchanged."""
    from dataclasses import replace

    from export import copy_with_metadata, file_metadata

    meta = file_metadata(weights)
    update = {"match_threshold": f"{plain:g}"}
    if rescored is not None:
        if "rescorer" not in meta:
            raise SystemExit(f"{weights} has no rescorer to set a threshold for")
        r = R.Rescorer.loads(meta["rescorer"])
        update["rescorer"] = replace(r, threshold=rescored).dumps()
    if version:
        update["model_version"] = version
    copy_with_metadata(weights, out, update)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--grid", default="0.2:0.95:0.05", help="lo:hi:step or a comma list")
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--weights", help="the served file (for --write)")
    ap.add_argument("--write", metavar="OUT", help="write --weights with the chosen thresholds")
    ap.add_argument("--version", default=None, help="the written file's model_version")
    args = ap.parse_args()
    if args.write and not args.weights:
        raise SystemExit("--write needs --weights (the file the server runs)")
    ts = grid(args.grid)
    if not ts or not all(0.0 <= t <= 1.0 for t in ts):
        raise SystemExit(f"--grid {args.grid!r}: give thresholds in [0, 1]")
    from geometry_consistency import val_pairs
    from makegnn_client import Client

    pairs = val_pairs(args.pairs, args.n)
    base: dict[str, list[dict]] = {}
    with Client(args.server, timeout=120.0) as client:
        served = {PLAIN: E.served_matcher(client, geometry=False)}
        info = served[PLAIN].info
        if info.rescorer:
            served[RESCORED] = E.served_matcher(client)
        kinds: dict[str, dict[float, list[dict]]] = {kind: {} for kind in served}
        defaults = {kind: round(m.threshold, 4) for kind, m in served.items()}
        if args.write:
            from export import file_metadata

            sha = file_metadata(args.weights).get("tensors_sha256")
            if sha != info.metadata.get("tensors_sha256"):
                raise SystemExit(f"{args.weights} is not the file the server runs (tensors_sha256)")
        for p in pairs:
            f0, f1 = p["f0"], p["f1"]
            for kind, matcher in served.items():
                m0, s0 = matcher(f0, f1)
                if matcher.rescored[-1] != (kind == RESCORED):
                    raise SystemExit(f"the server answered a pair {kind} with rescored="
                                     f"{matcher.rescored[-1]}")
                for t in sorted(set(ts) | {defaults[kind]}):
                    kinds[kind].setdefault(t, []).append(
                        E.homography_metrics(p, np.where(s0 > t, m0, -1)))
            for name, m0 in (("NN + ratio 0.8", E.nn_match(f0["desc"], f1["desc"], 0.8, False)),
                             ("mutual NN", E.nn_match(f0["desc"], f1["desc"], None, True))):
                base.setdefault(name, []).append(E.homography_metrics(p, m0))
    print(f"{len(pairs)} validation pairs of the unseen photos, {args.n} keypoints; served: "
          f"{info.name} {info.version}\n")
    labels = [label for _, label, *_ in E.ESTIMATORS]
    print("| pairs | threshold | matches / pair | precision | " +
          " | ".join(f"AUC@3px {x}" for x in labels) + " | mean |")
    print("|---|---|---|---|" + "---|" * (len(labels) + 1))

    def row(kind: str, t: str, rs: list[dict]) -> str:
        cells = [f"{100 * E.auc([r[k] for r in rs], [3.0])[0]:.1f}" for k in KEYS]
        prec = 100 * sum(r["precision"] * r["matches"] for r in rs) / max(
            1, sum(r["matches"] for r in rs))
        return (f"| {kind} | {t} | {np.mean([r['matches'] for r in rs]):.0f} | {prec:.1f} | "
                + " | ".join(cells) + f" | {100 * E.mean_auc(rs):.1f} |")
    for name, rs in base.items():
        print(row(name, "", rs))
    chosen = {}
    for kind, table in kinds.items():
        chosen[kind] = choose({t: v for t, v in table.items() if t in ts})
        for t, rs in sorted(table.items()):
            mark = (" (chosen)" if t == chosen[kind] else "") + (
                " (default)" if t == defaults[kind] else "")
            print(row(kind, f"{t:g}{mark}", rs))
    boot = np.random.default_rng(1).integers(0, len(pairs), (args.resamples, len(pairs)))

    print("\n| difference | " + " | ".join(labels) + " |")
    print("|---|" + "---|" * len(labels))
    for kind, table in kinds.items():
        t, d = chosen[kind], defaults[kind]
        for other, rs in [(f"{kind} at {d:g}", table[d])] + list(base.items()):
            print(f"| {kind} at {t:g} - {other} | "
                  + " | ".join(E.auc_difference(table[t], rs, k, boot) for k in KEYS) + " |")
    print("\nchosen: " + ", ".join(f"{k} {v:g}" for k, v in chosen.items()))
    if args.write:
        write(args.weights, args.write, chosen[PLAIN], chosen.get(RESCORED), args.version)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()

"""How much homography AUC any matcher can gain on the held-out warps: `eval.py`'s estimators
(OpenCV RANSAC and USAC-MAGSAC at 3 px, and RANSAC run to all its iterations) fed with match
sets that no matcher can beat, beside the baselines and a served weights file.

    cargo run --release -- serve --weights weights/makegnn_rootsift.safetensors &
    python train/pose_ceiling.py --server 127.0.0.1:50051 --pairs 400

Match sets, per pair (the same keypoints and ground truth as `eval.py`):
  GT                 every ground-truth correspondence (mutual nearest reprojections under 3 px):
                     a perfect matcher of these keypoints, the ceiling
  GT x ratio count   as many GT correspondences, drawn at random, as the ratio test finds correct
  NN + ratio 0.8, mutual NN, the served file (its default scoring: rescored when the file carries a
                     rescorer, since SIFT sizes and orientations are sent; with --thresholds also
                     its answers thresholded higher), each as matched and keeping only its
                     correct matches ("correct only")
Prints AUC@3px per set and estimator, and paired differences with 95% bootstrap intervals over the
pairs: the served file against each baseline, and the ceiling against mutual NN (the headroom
above the strongest baseline). Needs the Python client (`pip install -e clients/python`).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import eval as E  # noqa: E402

ESTIMATORS = E.ESTIMATORS + [E.RANSAC_FULL]


def corner_errors(pair: dict, m0: np.ndarray) -> dict[str, float]:
    m = E.homography_metrics(pair, m0)
    return {key: m[key] for key, *_ in ESTIMATORS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--set", choices=["holdout", "val"], default="holdout",
                    help="the held-out warps, or the validation pairs of the unseen photos "
                    "(pick.py's; where a threshold may be chosen)")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--thresholds", default="",
                    help="also the served matches above these scores (comma separated): the same "
                    "answers thresholded higher, a diagnostic only (thresholds are calibrated on "
                    "validation pairs, never here)")
    args = ap.parse_args()
    from makegnn_client import Client

    E.ESTIMATORS[:] = ESTIMATORS  # homography_metrics runs every estimator listed there
    if args.set == "val":
        from geometry_consistency import val_pairs
        pairs = val_pairs(args.pairs, args.n)
    else:
        pairs = E.holdout_set(400, args.n)[: args.pairs]
    rng = np.random.default_rng(0)
    sets: dict[str, list[dict]] = {}
    with Client(args.server, timeout=120.0) as client:
        serve = E.served_matcher(client)
        served = f"{serve.info.name} {serve.info.version}"
        for p in pairs:
            f0, f1 = p["f0"], p["f1"]
            k0, k1, H = f0["kpts"], f1["kpts"], p["H"]
            gt0 = E.gt_matches(p)
            m_srv, s_srv = serve(f0, f1)
            matched = {"NN + ratio 0.8": E.nn_match(f0["desc"], f1["desc"], 0.8, False),
                       "mutual NN": E.nn_match(f0["desc"], f1["desc"], None, True),
                       served: np.where(s_srv > serve.threshold, m_srv, -1)}
            for t in [float(x) for x in args.thresholds.split(",") if x]:
                matched[f"{served} @ {t:g}"] = np.where(s_srv > t, m_srv, -1)
            rows = {"GT": gt0}
            for name, m0 in matched.items():
                i, j, err = E.match_errors(k0, k1, H, m0)
                only = np.full(len(m0), -1, np.int64)
                only[i[err < D.MATCH_PX]] = j[err < D.MATCH_PX]
                rows[name] = m0
                rows[f"{name}, correct only"] = only
            count = int((rows["NN + ratio 0.8, correct only"] >= 0).sum())
            g = np.nonzero(gt0 >= 0)[0]
            keep = rng.choice(g, size=min(count, len(g)), replace=False)
            sub = np.full(len(gt0), -1, np.int64)
            sub[keep] = gt0[keep]
            rows["GT x ratio count"] = sub
            for name, m0 in rows.items():
                sets.setdefault(name, []).append(
                    corner_errors(p, m0) | {"matches": int((m0 >= 0).sum())})
    what = "validation pairs" if args.set == "val" else "held-out warps"
    print(f"{len(pairs)} {what}, {args.n} keypoints; served: {served}\n")
    print("| match set | matches / pair | " + " | ".join(f"AUC@3px {label}" for _, label, *_
                                                       in ESTIMATORS) + " |")
    print("|---|---|" + "---|" * len(ESTIMATORS))
    for name, rs in sets.items():
        cells = [f"{100 * E.auc([r[key] for r in rs], [3.0])[0]:.1f}" for key, *_ in ESTIMATORS]
        print(f"| {name} | {np.mean([r['matches'] for r in rs]):.0f} | " + " | ".join(cells) + " |")
    mean = {name: E.mean_auc(sets[name]) for name in sets
            if name == served or (name.startswith(f"{served} @ ") and not name.endswith("only"))}
    best = max(mean, key=lambda k: (mean[k], k))
    print(f"\nhighest mean AUC@3px of RANSAC and USAC-MAGSAC among the served thresholds: {best} "
          f"({100 * mean[best]:.1f})")
    boot = np.random.default_rng(1).integers(0, len(pairs), (args.resamples, len(pairs)))

    print("\n| difference | " + " | ".join(label for _, label, *_ in ESTIMATORS) + " |")
    print("|---|" + "---|" * len(ESTIMATORS))
    extra = [s for s in sets if s.startswith(f"{served} @ ") and not s.endswith("correct only")]
    for a, b in ((served, "NN + ratio 0.8"), (served, "mutual NN"), ("GT", "mutual NN"),
                 ("GT", served), ("mutual NN, correct only", "mutual NN"),
                 (f"{served}, correct only", served),
                 *[(x, base) for x in extra for base in ("NN + ratio 0.8", "mutual NN")]):
        print(f"| {a} - {b} | " + " | ".join(E.auc_difference(sets[a], sets[b], key, boot)
                                               for key, *_ in ESTIMATORS) + " |")


if __name__ == "__main__":
    main()

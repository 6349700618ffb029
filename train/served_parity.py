"""The served matcher against this reference on real held-out warps: a running `makegnn serve`
(the Rust engine) and `eval.py`'s matcher for the same weights file, on the same features, with
SIFT sizes and orientations, so that a file with a rescorer is rescored on both sides.

    cargo run --release -- serve --weights weights/makegnn_rootsift.safetensors &
    python train/served_parity.py --weights weights/makegnn_rootsift.safetensors --pairs 100

Reports, over the pairs: how many matches the two agree on, those only one side keeps, the
largest score difference on agreed matches, and precision and recall of each side at the
served defaults. The engine and PyTorch round f32 differently, so a match whose score lies
within rounding of a threshold (or a Sinkhorn near-tie) may fall either way; everything else
must agree. Precision and recall are counted as eval.py counts them (pooled over the pairs
here). Needs the Python client (`pip install -e clients/python`).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import eval as E  # noqa: E402
import rescore as R  # noqa: E402
from export import default_threshold, file_metadata  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="weights/makegnn_rootsift.safetensors")
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--pairs", type=int, default=100, help="the first PAIRS of the 400 warps")
    ap.add_argument("--n", type=int, default=1024)
    args = ap.parse_args()
    from makegnn_client import Client

    meta = file_metadata(args.weights)
    model = E.load_any(args.weights)
    ref = E.model_matcher(model, 128.0 / 2000.0, 0.0)
    rescorer = R.Rescorer.loads(meta["rescorer"]) if "rescorer" in meta else None
    if rescorer is not None:
        ref = E.rescored_matcher(ref, rescorer, rescorer.threshold)
        threshold = rescorer.threshold
    else:
        threshold = default_threshold(args.weights)
    pairs = E.holdout_set(400, args.n)[: args.pairs]
    agree = only_ref = only_served = 0
    worst = 0.0
    precise = {"reference": 0, "served": 0}
    recalled = {"reference": 0, "served": 0}
    found = {"reference": 0, "served": 0}
    truth = 0
    with Client(args.server, timeout=120.0) as client:
        served = E.served_matcher(client)
        if served.info.version != meta.get("model_version"):
            sys.exit(f"the server runs {served.info.version}, not {meta.get('model_version')}")
        for p in pairs:
            f0, f1 = p["f0"], p["f1"]
            m_ref, s_ref = ref(f0, f1)
            m_ref = np.where(s_ref > threshold, m_ref, -1)
            m_srv, s_srv = served(f0, f1)
            if served.rescored[-1] != (rescorer is not None):
                sys.exit(f"{p['name']}: served rescored={served.rescored[-1]}")
            m_srv = np.where(s_srv > served.threshold, m_srv, -1)
            both = (m_ref >= 0) & (m_ref == m_srv)
            agree += int(both.sum())
            only_ref += int(((m_ref >= 0) & ~both).sum())
            only_served += int(((m_srv >= 0) & ~both).sum())
            if both.any():
                worst = max(worst, float(np.abs(s_ref[both] - s_srv[both]).max()))
            # eval.py's counting: precision by reprojection error, recall against the GT matches
            gt0 = E.gt_matches(p)
            truth += int((gt0 >= 0).sum())
            for side, m in (("reference", m_ref), ("served", m_srv)):
                _, _, err = E.match_errors(f0["kpts"], f1["kpts"], p["H"], m)
                found[side] += len(err)
                precise[side] += int((err < D.MATCH_PX).sum())
                recalled[side] += int(((m == gt0) & (gt0 >= 0)).sum())
    print(f"{args.weights} ({meta.get('model_version')}), {len(pairs)} held-out warps at "
          f"{args.n} keypoints, threshold {threshold}{', rescored' if rescorer else ''}")
    print(f"matches agreed {agree}, reference only {only_ref}, served only {only_served}; "
          f"largest score difference on agreed matches {worst:.2e}")
    for side in ("reference", "served"):
        print(f"{side}: {found[side] / len(pairs):.1f} matches per pair, precision "
              f"{100 * precise[side] / max(1, found[side]):.2f}, "
              f"recall {100 * recalled[side] / max(1, truth):.2f}")


if __name__ == "__main__":
    main()

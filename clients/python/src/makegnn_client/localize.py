"""makegnn-localize: the pose of a query image in a COLMAP model, matched through the service.

    makegnn-localize MODEL QUERY.jpg --server 127.0.0.1:50051
    makegnn-localize MODEL --leave-one-out --server 127.0.0.1:50051

MODEL is a `makegnn-reconstruct` output folder (features.h5 with the keypoints the model's
observations index, and sparse/<k>). The query's RootSIFT features go to the server once, with
the K reference images (`--references`, else the `--top` registered images with the most 3D
points), in one MatchOneToMany call. Every match onto a reference keypoint that observes a 3D
point gives a 2D-3D correspondence (the best-scoring one per query keypoint); pycolmap's
LO-RANSAC absolute pose with non-linear refinement gives the camera pose.

`--leave-one-out` localizes every registered image of the model against the others and reports
rotation and position errors against the model's own poses (an optimistic check: those images'
observations helped triangulate the points), with the time of one MatchOneToMany call against
K separate Match calls, one after another and all at once, and the bytes each sends.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import pb
from .client import Client, MatchResult, build_request, encode_image
from .match_pairs import FeatureFile
from .reconstruct import _imports, rootsift


@dataclass
class Pose:
    query: str
    references: int
    correspondences: int
    inliers: int
    rotation_xyzw: List[float]
    translation: List[float]
    match_seconds: float


def load_model(model_dir: str):
    """The largest reconstruction under MODEL/sparse and the features file beside it."""
    _, pycolmap = _imports()
    sparse = os.path.join(model_dir, "sparse")
    best = None
    for k in sorted(os.listdir(sparse)) if os.path.isdir(sparse) else []:
        path = os.path.join(sparse, k)
        if not os.path.isdir(path):
            continue
        rec = pycolmap.Reconstruction(path)
        if best is None or rec.num_reg_images() > best.num_reg_images():
            best = rec
    if best is None:
        raise SystemExit(f"{model_dir}: no reconstruction under sparse/ (run makegnn-reconstruct first)")
    features = os.path.join(model_dir, "features.h5")
    if not os.path.isfile(features):
        raise SystemExit(f"{model_dir}: no features.h5")
    return best, features


def registered(rec) -> Dict[str, object]:
    return {im.name: im for im in rec.images.values() if im.has_pose}


def pick_references(rec, top: int, exclude: Sequence[str] = ()) -> List[str]:
    """The `top` registered images observing the most 3D points (a stand-in for retrieval)."""
    ims = [im for name, im in registered(rec).items() if name not in set(exclude)]
    ims.sort(key=lambda im: (-im.num_points3D, im.name))
    return [im.name for im in ims[:top]]


def correspondences(rec, ref_names: Sequence[str], results: Sequence[MatchResult], query_kpts: np.ndarray):
    """2D (query, COLMAP pixel convention) - 3D pairs, the best-scoring one per query keypoint."""
    best: Dict[int, Tuple[float, int]] = {}
    for name, r in zip(ref_names, results):
        im = rec.find_image_with_name(name)
        pts = im.points2D
        for qi in np.flatnonzero(r.matches0 >= 0):
            p = pts[int(r.matches0[qi])]
            if not p.has_point3D():
                continue
            s = float(r.scores0[qi])
            if qi not in best or s > best[qi][0]:
                best[int(qi)] = (s, int(p.point3D_id))
    q = sorted(best)
    p2d = (query_kpts[q].astype(np.float64) + 0.5).reshape(-1, 2)
    p3d = np.array([rec.points3D[best[i][1]].xyz for i in q], np.float64).reshape(-1, 3)
    return p2d, p3d


def estimate(p2d: np.ndarray, p3d: np.ndarray, camera) -> Optional[dict]:
    _, pycolmap = _imports()
    if len(p2d) < 4:
        return None
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = 8.0
    return pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera, estimation_options=opts)


def query_image(kpts: np.ndarray, desc: np.ndarray, size, f16: bool) -> "pb.Image":
    return encode_image(kpts, desc, size, None, f16, "query")


def localize(client: Client, rec, feats: FeatureFile, name: str, kpts, desc, size, camera,
             ref_names: Sequence[str], f16: bool = True,
             geometry: Optional[Tuple[np.ndarray, np.ndarray]] = None,
             threshold: Optional[float] = None) -> Tuple[Pose, Optional[dict]]:
    """`geometry`: the query's SIFT sizes and orientations; sent, with each reference's from the
    features file where it has them, so a server with a rescorer rescores those pairs.
    `threshold`: the match threshold (None: the model's default)."""
    refs = []
    for n in ref_names:
        f = feats.get(n)
        extra = (None, *f.geometry) if geometry is not None and f.geometry is not None else ()
        refs.append((f.keypoints, f.descriptors, f.size, *extra))
    query = (kpts, desc, size, *((None, *geometry) if geometry is not None else ()))
    t = time.perf_counter()
    results = client.match_one_to_many(query, refs, id=name, f16=f16, threshold=threshold)
    dt = time.perf_counter() - t
    p2d, p3d = correspondences(rec, ref_names, results, kpts)
    est = estimate(p2d, p3d, camera)
    if est is None:
        return Pose(name, len(ref_names), len(p2d), 0, [], [], dt), None
    cfw = est["cam_from_world"]
    pose = Pose(name, len(ref_names), len(p2d), int(est["num_inliers"]), [float(x) for x in cfw.rotation.quat],
                [float(x) for x in cfw.translation], dt)
    return pose, est


def pose_errors(est_cfw, true_cfw) -> Tuple[float, float]:
    """(rotation error in degrees, camera-centre distance in model units)."""
    R = est_cfw.rotation.matrix() @ true_cfw.rotation.matrix().T
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    c_est = -est_cfw.rotation.matrix().T @ est_cfw.translation
    c_true = -true_cfw.rotation.matrix().T @ true_cfw.translation
    return ang, float(np.linalg.norm(c_est - c_true))


def time_single_calls(client: Client, query, refs, f16: bool,
                      threshold: Optional[float] = None) -> Tuple[float, float, int, int]:
    """(seconds for K sequential Match calls, seconds for K concurrent ones, bytes of the K
    MatchRequests, bytes of the one OneToManyRequest)."""
    reqs = [build_request(*query, *r, id=f"s{k}", f16=f16, threshold=threshold)
            for k, r in enumerate(refs)]
    t = time.perf_counter()
    for r in reqs:
        client.match_request(r)
    seq = time.perf_counter() - t
    t = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(reqs)) as ex:
        list(ex.map(client.match_request, reqs))
    par = time.perf_counter() - t
    one = pb.OneToManyRequest(query=encode_image(*query, None, f16, "query"),
                              references=[encode_image(*r, None, f16, "r") for r in refs])
    return seq, par, sum(r.ByteSize() for r in reqs), one.ByteSize()


def leave_one_out(args) -> int:
    rec, features = load_model(args.model)
    feats = FeatureFile(features)
    regs = registered(rec)
    # Scene scale: the median distance from the cameras to the points they observe.
    depths = []
    for im in regs.values():
        for p in im.points2D:
            if p.has_point3D():
                depths.append(float(np.linalg.norm(im.cam_from_world() * rec.points3D[p.point3D_id].xyz)))
    scale = float(np.median(depths)) if depths else 1.0
    rows = []
    with Client(args.server, timeout=120.0) as client:
        for name in sorted(regs):
            im = regs[name]
            f = feats.get(name)
            ref_names = pick_references(rec, args.top, exclude=[name])
            pose, est = localize(client, rec, feats, name, f.keypoints, f.descriptors, f.size,
                                 rec.cameras[im.camera_id], ref_names, geometry=f.geometry,
                                 threshold=args.threshold)
            row = asdict(pose)
            if est is not None:
                rot, pos = pose_errors(est["cam_from_world"], im.cam_from_world())
                row.update(rotation_error_deg=rot, position_error_rel=pos / scale)
            if args.compare_single:
                refs = [(feats.get(n).keypoints, feats.get(n).descriptors, feats.get(n).size) for n in ref_names]
                seq, par, single_bytes, one_bytes = time_single_calls(client, (f.keypoints, f.descriptors, f.size), refs, True,
                                                                        args.threshold)
                row.update(sequential_seconds=seq, concurrent_seconds=par, single_bytes=single_bytes, one_bytes=one_bytes)
            rows.append(row)
            err = (f"rotation {row['rotation_error_deg']:.2f} deg, position {100 * row['position_error_rel']:.2f}% of depth"
                   if "rotation_error_deg" in row else "not localized")
            print(f"{name}: {pose.inliers} inliers of {pose.correspondences}, {err}, one call {pose.match_seconds:.2f}s", file=sys.stderr)
    feats.close()
    ok = [r for r in rows if "rotation_error_deg" in r]
    med = lambda k, rs=ok: float(np.median([r[k] for r in rs])) if rs else float("nan")  # noqa: E731
    summary = {
        "queries": len(rows), "localized": len(ok),
        "within_1deg_1pct": sum(r["rotation_error_deg"] < 1 and r["position_error_rel"] < 0.01 for r in ok),
        "median_rotation_error_deg": med("rotation_error_deg"), "median_position_error_rel": med("position_error_rel"),
        "median_inliers": med("inliers"), "references": args.top, "median_one_call_seconds": med("match_seconds", rows),
    }
    if args.compare_single:
        summary.update(
            median_sequential_seconds=med("sequential_seconds", rows), median_concurrent_seconds=med("concurrent_seconds", rows),
            median_sequential_over_one=float(np.median([r["sequential_seconds"] / r["match_seconds"] for r in rows])),
            median_concurrent_over_one=float(np.median([r["concurrent_seconds"] / r["match_seconds"] for r in rows])),
            bytes_single_over_one=float(np.median([r["single_bytes"] / r["one_bytes"] for r in rows])),
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"summary": summary, "queries": rows}, fh, indent=2)
    print(json.dumps(summary, indent=2))
    return 0 if ok else 1


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="makegnn-localize", description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="a makegnn-reconstruct output folder")
    ap.add_argument("query", nargs="?", help="the query image")
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--references", nargs="+", help="reference image names (default: --top of the model)")
    ap.add_argument("--top", type=int, default=16, help="references chosen by the number of 3D points they see")
    ap.add_argument("--num-keypoints", type=int, default=2048)
    ap.add_argument("--threshold", type=float, help="match threshold (default: the model's)")
    ap.add_argument("--leave-one-out", action="store_true", help="localize every registered image against the others")
    ap.add_argument("--compare-single", action="store_true", help="also time K separate Match calls (with --leave-one-out)")
    ap.add_argument("--json", help="write the per-query results and the summary here")
    args = ap.parse_args(argv)
    if args.leave_one_out:
        return leave_one_out(args)
    if not args.query:
        ap.error("give a query image, or --leave-one-out")
    cv2, pycolmap = _imports()
    rec, features = load_model(args.model)
    gray = cv2.imread(args.query, cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise SystemExit(f"{args.query}: not an image OpenCV can read")
    kpts, desc, _, sizes, oris = rootsift(gray, args.num_keypoints)
    size = (gray.shape[1], gray.shape[0])
    cam = next(iter(rec.cameras.values()))
    if (cam.width, cam.height) != size:
        cam = pycolmap.infer_camera_from_image(args.query)
    ref_names = args.references or pick_references(rec, args.top)
    feats = FeatureFile(features)
    with Client(args.server, timeout=120.0) as client:
        pose, _ = localize(client, rec, feats, os.path.basename(args.query), kpts, desc, size, cam, ref_names,
                           geometry=(sizes, oris), threshold=args.threshold)
    feats.close()
    print(json.dumps(asdict(pose), indent=2))
    return 0 if pose.inliers else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""makegnn-reconstruct: images in, COLMAP model out, matched through makegnn servers.

    makegnn-reconstruct IMAGES OUT --server 127.0.0.1:50051 [--compare-colmap]

1. RootSIFT with OpenCV (the features the shipped weights were trained on), top
   `--num-keypoints` by response, written as an hloc features file (OUT/features.h5);
2. pairs: every pair of images (or `--pairs FILE`, hloc's format), OUT/pairs.txt;
3. matching through the service (`makegnn-match-pairs`' code: fan-out, retries, resume),
   OUT/matches.h5;
4. a COLMAP database (OUT/database.db): images, keypoints (COLMAP's pixel-centre convention,
   +0.5) and the matches; geometric verification and incremental mapping with pycolmap;
5. the models in OUT/sparse/<k> (the largest is named in the output), and a summary: registered images, 3D points,
   mean track length, mean reprojection error.

`--compare-colmap` also runs COLMAP's own pipeline on the same images (SIFT extraction with the
same keypoint budget, exhaustive matching with the ratio test and cross-check, the same mapper)
into OUT/colmap and prints both summaries side by side. Steps 1-3 are skipped when their output
is already complete, so a rerun after an interruption resumes.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .match_pairs import Pair, _h5py, match_pairs, names_to_pair, read_pairs, unique_pairs

log = logging.getLogger("makegnn.reconstruct")

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def _imports():
    try:
        import cv2
        import pycolmap
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit("makegnn-reconstruct needs pycolmap and OpenCV: pip install 'makegnn-client[reconstruct]'") from e
    return cv2, pycolmap


def list_images(root: str) -> List[str]:
    """Image files under `root`, as sorted names relative to it (sub-folders included)."""
    out = []
    for d, _, files in os.walk(root):
        for f in files:
            if f.lower().endswith(IMAGE_EXTENSIONS):
                out.append(os.path.relpath(os.path.join(d, f), root).replace(os.sep, "/"))
    return sorted(out)


def rootsift(gray: np.ndarray, n: int) -> Tuple[np.ndarray, ...]:
    """(keypoints (N, 2) OpenCV pixel coordinates, RootSIFT descriptors (N, 128), responses,
    sizes (N,) px, orientations (N,) radians): the n strongest SIFT keypoints, descriptors
    L1-normalised, square-rooted (unit L2 norm)."""
    from .client import keypoint_geometry

    cv2, _ = _imports()
    sift = cv2.SIFT_create(nfeatures=n)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        z = np.zeros(0, np.float32)
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), z, z, z
    resp = np.array([k.response for k in kps], np.float32)
    order = np.argsort(-resp, kind="stable")[:n]
    pts = np.array([k.pt for k in kps], np.float32)[order]
    d = desc[order].astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.sqrt(d)
    sizes, oris = keypoint_geometry([kps[i] for i in order])
    return pts, d, resp[order], sizes, oris


def extract(image_dir: str, names: Sequence[str], path: str, n: int) -> None:
    """Write (or complete) an hloc features file of the images."""
    cv2, _ = _imports()
    h5py = _h5py()
    with h5py.File(path, "a") as fd:
        todo = [name for name in names if name not in fd or "orientations" not in fd[name]]
        for i, name in enumerate(todo):
            gray = cv2.imread(os.path.join(image_dir, name), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise SystemExit(f"{os.path.join(image_dir, name)}: not an image OpenCV can read")
            k, d, s, sizes, oris = rootsift(gray, n)
            if name in fd and "descriptors" in fd[name]:
                # A file written before sizes and orientations were kept: add them only where the
                # same keypoints come out again, since matches already written index them.
                if np.array_equal(fd[name]["keypoints"][()], k):
                    fd[name].create_dataset("sizes", data=sizes)
                    fd[name].create_dataset("orientations", data=oris)
                continue
            if name in fd:
                del fd[name]
            g = fd.create_group(name)
            g.create_dataset("keypoints", data=k)
            g.create_dataset("descriptors", data=d.T.astype(np.float16))
            g.create_dataset("scores", data=s)
            g.create_dataset("sizes", data=sizes)
            g.create_dataset("orientations", data=oris)
            g.create_dataset("image_size", data=np.array([gray.shape[1], gray.shape[0]]))
            if (i + 1) % 10 == 0 or i + 1 == len(todo):
                log.info("RootSIFT: %d / %d images", i + 1, len(todo))


def exhaustive_pairs(names: Sequence[str]) -> List[Pair]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def write_pairs(path: str, pairs: Sequence[Pair]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for a, b in pairs:
            f.write(f"{a} {b}\n")


def read_matches(fd, a: str, b: str) -> np.ndarray:
    """(M, 2) matches of a pair from an hloc matches file, indices of (a, b)."""
    key = names_to_pair(a, b)
    if key in fd:
        m = fd[key]["matches0"][()]
        i = np.flatnonzero(m >= 0)
        return np.stack([i, m[i]], 1).astype(np.uint32)
    key = names_to_pair(b, a)
    m = fd[key]["matches0"][()]
    i = np.flatnonzero(m >= 0)
    return np.stack([m[i], i], 1).astype(np.uint32)


def camera_mode(name: str):
    _, pycolmap = _imports()
    return {
        "auto": pycolmap.CameraMode.AUTO,
        "single": pycolmap.CameraMode.SINGLE,
        "per_folder": pycolmap.CameraMode.PER_FOLDER,
        "per_image": pycolmap.CameraMode.PER_IMAGE,
    }[name]


def build_database(db_path: str, image_dir: str, names: Sequence[str], features: str, matches: str,
                   pairs: Sequence[Pair], mode: str) -> None:
    """A COLMAP database of the images with our keypoints and matches (not yet verified)."""
    _, pycolmap = _imports()
    h5py = _h5py()
    if os.path.exists(db_path):
        os.remove(db_path)
    pycolmap.Database.open(db_path).close()  # import_images wants an existing database
    pycolmap.import_images(db_path, image_dir, camera_mode(mode), image_names=list(names))
    db = pycolmap.Database.open(db_path)
    try:
        ids = {img.name: img.image_id for img in db.read_all_images()}
        with h5py.File(features, "r") as fd:
            for name in names:
                k = fd[name]["keypoints"][()].astype(np.float32) + 0.5  # COLMAP: pixel centres at .5
                db.write_keypoints(ids[name], k)
        with h5py.File(matches, "r") as fd:
            for a, b in pairs:
                m = read_matches(fd, a, b)
                db.write_matches(ids[a], ids[b], m)
    finally:
        db.close()


@dataclass
class ModelSummary:
    method: str
    images: int
    registered: int
    points3d: int
    mean_track_length: float
    mean_reprojection_error: float
    observations_per_image: float
    seconds: Dict[str, float]
    model: str = ""  # folder of the largest model

    def row(self) -> str:
        total = sum(self.seconds.values())
        return (f"| {self.method} | {self.registered} / {self.images} | {self.points3d} | {self.mean_track_length:.2f} | "
                f"{self.mean_reprojection_error:.3f} | {self.observations_per_image:.0f} | {total:.1f} |")


def summarise(method: str, recs: Dict[int, object], images: int, seconds: Dict[str, float], out: str) -> ModelSummary:
    """The largest of the models (incremental_mapping writes model k to out/k)."""
    if not recs:
        return ModelSummary(method, images, 0, 0, 0.0, 0.0, 0.0, seconds)
    k, best = max(recs.items(), key=lambda kv: (kv[1].num_reg_images(), kv[1].num_points3D()))
    return ModelSummary(
        method, images, best.num_reg_images(), best.num_points3D(), float(best.compute_mean_track_length()),
        float(best.compute_mean_reprojection_error()), float(best.compute_mean_observations_per_reg_image()), seconds,
        os.path.join(out, str(k)),
    )


def map_database(db_path: str, image_dir: str, out: str, min_model_size: int):
    _, pycolmap = _imports()
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(out)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_model_size = min_model_size
    return pycolmap.incremental_mapping(db_path, image_dir, out, options=opts)


def reconstruct(
    image_dir: str,
    out: str,
    servers: Sequence[str],
    *,
    pairs_file: Optional[str] = None,
    num_keypoints: int = 2048,
    mode: str = "single",
    options: Optional[dict] = None,
    client_kwargs: Optional[dict] = None,
    progress: bool = True,
) -> ModelSummary:
    os.makedirs(out, exist_ok=True)
    names = list_images(image_dir)
    if len(names) < 2:
        raise SystemExit(f"{image_dir}: {len(names)} images; a reconstruction needs at least 2")
    seconds: Dict[str, float] = {}
    t = time.monotonic()
    features = os.path.join(out, "features.h5")
    extract(image_dir, names, features, num_keypoints)
    seconds["features"] = time.monotonic() - t

    pairs = unique_pairs(read_pairs(pairs_file)) if pairs_file else exhaustive_pairs(names)
    unknown = sorted({n for p in pairs for n in p} - set(names))
    if unknown:
        raise SystemExit(f"{pairs_file}: images not under {image_dir}: {unknown[:3]}")
    write_pairs(os.path.join(out, "pairs.txt"), pairs)
    t = time.monotonic()
    matches = os.path.join(out, "matches.h5")
    s = match_pairs(features, pairs, matches, servers, options=options, client_kwargs=client_kwargs, progress=progress)
    if s.interrupted or s.failed:
        raise SystemExit(f"matching stopped: {s.computed + s.skipped} of {s.pairs} pairs written, "
                         f"{len(s.failed)} failed; rerun to resume")
    seconds["matching"] = time.monotonic() - t

    t = time.monotonic()
    db = os.path.join(out, "database.db")
    build_database(db, image_dir, names, features, matches, pairs, mode)
    _, pycolmap = _imports()
    pycolmap.verify_matches(db, os.path.join(out, "pairs.txt"))
    seconds["verification"] = time.monotonic() - t
    t = time.monotonic()
    sparse = os.path.join(out, "sparse")
    recs = map_database(db, image_dir, sparse, min_model_size=min(10, max(2, len(names) // 2)))
    seconds["mapping"] = time.monotonic() - t
    return summarise("makegnn", recs, len(names), seconds, sparse)


def reconstruct_colmap(image_dir: str, out: str, *, num_keypoints: int = 2048, mode: str = "single") -> ModelSummary:
    """COLMAP's own pipeline on the same images: SIFT, exhaustive matching (ratio test 0.8 and
    cross-check, its defaults), geometric verification, the same incremental mapper."""
    _, pycolmap = _imports()
    os.makedirs(out, exist_ok=True)
    names = list_images(image_dir)
    db = os.path.join(out, "database.db")
    if os.path.exists(db):
        os.remove(db)
    pycolmap.Database.open(db).close()
    seconds: Dict[str, float] = {}
    t = time.monotonic()
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = num_keypoints
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=camera_mode(mode), extraction_options=ext,
                              device=pycolmap.Device.cpu)
    seconds["features"] = time.monotonic() - t
    t = time.monotonic()
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    seconds["matching"] = time.monotonic() - t
    t = time.monotonic()
    sparse = os.path.join(out, "sparse")
    recs = map_database(db, image_dir, sparse, min_model_size=min(10, max(2, len(names) // 2)))
    seconds["mapping"] = time.monotonic() - t
    return summarise("COLMAP SIFT + ratio test", recs, len(names), seconds, sparse)


TABLE_HEAD = ("| method | registered | 3D points | mean track length | mean reprojection error (px) | "
              "observations / image | seconds |\n|---|---|---|---|---|---|---|")


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="makegnn-reconstruct", description=__doc__.split("\n\n")[0])
    ap.add_argument("images", help="folder of images (sub-folders included)")
    ap.add_argument("out", help="output folder: features.h5, pairs.txt, matches.h5, database.db, sparse/")
    ap.add_argument("--server", action="append", required=True, metavar="HOST:PORT", help="a matcher replica (repeatable)")
    ap.add_argument("--pairs", help="hloc pairs file (default: every pair of images)")
    ap.add_argument("--num-keypoints", type=int, default=2048)
    ap.add_argument("--camera-mode", choices=["auto", "single", "per_folder", "per_image"], default="single",
                    help="COLMAP camera sharing (default: one camera for all images)")
    ap.add_argument("--threshold", type=float, help="match threshold (default: the model's)")
    ap.add_argument("--token", default=os.environ.get("MAKEGNN_TOKEN"))
    ap.add_argument("--compare-colmap", action="store_true", help="also run COLMAP's own matching into OUT/colmap")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    client_kwargs = {"f16": True, "token": args.token}
    summaries = [reconstruct(args.images, args.out, args.server, pairs_file=args.pairs, num_keypoints=args.num_keypoints,
                             mode=args.camera_mode, options={"threshold": args.threshold},
                             client_kwargs=client_kwargs, progress=not args.no_progress)]
    if args.compare_colmap:
        summaries.append(reconstruct_colmap(args.images, os.path.join(args.out, "colmap"),
                                            num_keypoints=args.num_keypoints, mode=args.camera_mode))
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump([asdict(s) for s in summaries], f, indent=2)
    print(TABLE_HEAD)
    for s in summaries:
        print(s.row())
    for s in summaries:
        print(f"{s.method}: model {s.model or '(none)'}")
    print(f"summary: {os.path.join(args.out, 'summary.json')}")
    return 0 if summaries[0].registered >= 2 else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

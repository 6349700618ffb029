"""Extract RootSIFT features (OpenCV SIFT) from images into a makegnn-loadtest pairs file.

    python loadtest/extract_features.py IMG [IMG ...] --out pairs.mkgp [--keypoints 1024]
        [--mode homography|consecutive] [--per-image 2] [--seed 0]

--mode homography (default): each image is paired with random homographic warps of itself, so
the true correspondences are known (a keypoint of image 0 whose projection lies within 3 px of
a keypoint of the warp, mutually nearest) and the load generator reports the fraction of
correct matches. --mode consecutive pairs image i with image i+1 (no truth).
With no image given, the sample photos bundled with matplotlib are used.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pairs_io import write_pairs  # noqa: E402


def rootsift(img: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sift = cv2.SIFT_create(nfeatures=n)
    kps, desc = sift.detectAndCompute(img, None)
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32)
    order = np.argsort([-k.response for k in kps])[:n]
    kps = [kps[i] for i in order]
    desc = desc[order].astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)  # L1
    desc = np.sqrt(desc)  # RootSIFT: unit L2 norm
    xy = np.array([k.pt for k in kps], np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    scores = resp / max(float(resp.max()), 1e-12)
    return xy, desc, scores


def random_homography(w: int, h: int, rng: np.random.Generator, strength: float) -> np.ndarray:
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    jitter = rng.uniform(-strength, strength, size=(4, 2)) * np.float32([w, h])
    return cv2.getPerspectiveTransform(src, (src + jitter).astype(np.float32))


def truth_for(xy0, xy1, hmat, tol=3.0) -> np.ndarray:
    t = np.full(len(xy0), -1, np.int32)
    if len(xy0) == 0 or len(xy1) == 0:
        return t
    proj = cv2.perspectiveTransform(xy0.reshape(-1, 1, 2).astype(np.float64), hmat).reshape(-1, 2)
    d = np.linalg.norm(proj[:, None, :] - xy1[None, :, :], axis=2)
    nn01 = d.argmin(1)
    nn10 = d.argmin(0)
    for i, j in enumerate(nn01):
        if nn10[j] == i and d[i, j] <= tol:
            t[i] = j
    return t


def image_dict(xy, desc, scores, w, h):
    return {"keypoints": xy, "descriptors": desc, "scores": scores, "width": w, "height": h}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", nargs="*")
    ap.add_argument("--out", required=True)
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--mode", choices=["homography", "consecutive"], default="homography")
    ap.add_argument("--per-image", type=int, default=2, help="homography mode: warps per image")
    ap.add_argument("--strength", type=float, default=0.12, help="corner jitter, fraction of size")
    ap.add_argument("--max-side", type=int, default=640, help="resize so the longer side is this")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    images = args.images
    if not images:
        import matplotlib
        base = os.path.join(matplotlib.get_data_path(), "sample_data")
        images = [os.path.join(base, f) for f in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")]
        images = [p for p in images if os.path.exists(p)]
        print(f"no images given; using matplotlib's bundled samples: {images}")
    rng = np.random.default_rng(args.seed)
    loaded = []
    for p in images:
        img = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        if img is None:
            sys.exit(f"cannot read {p}")
        s = args.max_side / max(img.shape)
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        loaded.append((os.path.basename(p), img))
    pairs = []
    if args.mode == "homography":
        for name, img in loaded:
            h, w = img.shape
            xy0, d0, s0 = rootsift(img, args.keypoints)
            for k in range(args.per_image):
                hm = random_homography(w, h, rng, args.strength)
                warped = cv2.warpPerspective(img, hm, (w, h))
                xy1, d1, s1 = rootsift(warped, args.keypoints)
                pairs.append({"id": f"{name}-H{k}", "image0": image_dict(xy0, d0, s0, w, h),
                              "image1": image_dict(xy1, d1, s1, w, h),
                              "truth": truth_for(xy0, xy1, hm)})
    else:
        feats = [(name, img.shape, rootsift(img, args.keypoints)) for name, img in loaded]
        for (n0, sh0, f0), (n1, sh1, f1) in zip(feats, feats[1:]):
            pairs.append({"id": f"{n0}-{n1}", "image0": image_dict(*f0, sh0[1], sh0[0]),
                          "image1": image_dict(*f1, sh1[1], sh1[0]), "truth": None})
    if not pairs:
        sys.exit("no pairs (consecutive mode needs at least two images)")
    write_pairs(args.out, 128, pairs)
    for p in pairs:
        t = p["truth"]
        gt = "" if t is None else f", {int((t >= 0).sum())} true correspondences"
        print(f"{p['id']}: {len(p['image0']['keypoints'])} / {len(p['image1']['keypoints'])} keypoints{gt}")
    print(f"wrote {len(pairs)} pairs to {args.out}")


if __name__ == "__main__":
    main()

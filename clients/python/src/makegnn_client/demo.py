"""Match two pictures with a running `makegnn serve` and draw the result.

    makegnn-demo IMAGE0 IMAGE1 [--address 127.0.0.1:50051] [--out matches.png]

OpenCV SIFT (the detector settings the RootSIFT model was trained with) -> RootSIFT (L1
normalise, square root), the strongest --max-keypoints per image, one Match call with
return_sampled_indices, and a PNG: the two images side by side, every keypoint as a small grey
dot, the keypoints sampled as matchable by the last BCAS layer as cyan rings, and the matches as
lines coloured by score (colour bar at the bottom). Needs opencv-python-headless
(`pip install makegnn-client[demo]`).
"""
from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence, Tuple

import numpy as np

from .client import Client, MatchResult


def _cv2():
    try:
        import cv2
    except ImportError:  # pragma: no cover
        raise SystemExit("the demo needs OpenCV: pip install opencv-python-headless (or makegnn-client[demo])")
    return cv2


def rootsift_features(gray: np.ndarray, max_keypoints: int = 2048) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV SIFT -> RootSIFT, strongest `max_keypoints` by response.

    Returns keypoints (N, 2) float32 (x, y), descriptors (N, 128) float32, responses (N,)."""
    cv2 = _cv2()
    sift = cv2.SIFT_create(contrastThreshold=0.02)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    order = np.argsort(-resp, kind="stable")[:max_keypoints]
    pts = np.array([k.pt for k in kps], np.float32)[order]
    d = desc[order].astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)  # L1 (SIFT values are >= 0)
    return pts, np.sqrt(d), resp[order]


def _colour(scores: np.ndarray) -> np.ndarray:
    """BGR colours of scores in [0, 1] (OpenCV's turbo map: blue low, red high)."""
    cv2 = _cv2()
    v = np.clip(np.asarray(scores, np.float32) * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(v, cv2.COLORMAP_TURBO).reshape(-1, 3)


def draw_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    result: MatchResult,
    title: str = "",
    gap: int = 10,
) -> np.ndarray:
    """The picture: images side by side, keypoints, last-layer samples, matches by score."""
    cv2 = _cv2()

    def bgr(im: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) if im.ndim == 2 else im.copy()

    a, b = bgr(img0), bgr(img1)
    h = max(a.shape[0], b.shape[0])
    w = a.shape[1] + gap + b.shape[1]
    top, bar = 34, 46
    canvas = np.full((top + h + bar, w, 3), 255, np.uint8)
    canvas[top : top + a.shape[0], : a.shape[1]] = a
    off = np.array([a.shape[1] + gap, top], np.float32)
    canvas[top : top + b.shape[0], int(off[0]) : int(off[0]) + b.shape[1]] = b
    p0 = kpts0 + np.array([0, top], np.float32)
    p1 = kpts1 + off

    def pt(p: np.ndarray) -> Tuple[int, int]:
        return int(round(float(p[0]))), int(round(float(p[1])))

    for p in p0:
        cv2.circle(canvas, pt(p), 1, (150, 150, 150), -1, cv2.LINE_AA)
    for p in p1:
        cv2.circle(canvas, pt(p), 1, (150, 150, 150), -1, cv2.LINE_AA)
    if result.sampled:
        s0, s1 = result.sampled[-1]
        for i in s0:
            cv2.circle(canvas, pt(p0[i]), 4, (255, 255, 0), 1, cv2.LINE_AA)
        for i in s1:
            cv2.circle(canvas, pt(p1[i]), 4, (255, 255, 0), 1, cv2.LINE_AA)
    idx = np.flatnonzero(result.matches0 >= 0)
    idx = idx[np.argsort(result.scores0[idx], kind="stable")]  # best drawn last, on top
    colours = _colour(result.scores0[idx])
    for i, c in zip(idx, colours):
        j = result.matches0[i]
        col = tuple(int(x) for x in c)
        cv2.line(canvas, pt(p0[i]), pt(p1[j]), col, 1, cv2.LINE_AA)
        cv2.circle(canvas, pt(p0[i]), 2, col, -1, cv2.LINE_AA)
        cv2.circle(canvas, pt(p1[j]), 2, col, -1, cv2.LINE_AA)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(canvas, title, (6, 23), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    # colour bar and legend
    y = top + h + 10
    bw = min(256, w // 3)
    ramp = _colour(np.linspace(0, 1, bw)).reshape(1, bw, 3)
    canvas[y : y + 12, 40 : 40 + bw] = np.repeat(ramp, 12, axis=0)
    cv2.putText(canvas, "0", (26, y + 11), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "1  match score", (46 + bw, y + 11), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    lx = 40 + bw + 140
    cv2.circle(canvas, (lx, y + 6), 4, (255, 255, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "sampled matchable (last layer)", (lx + 10, y + 11), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    lx2 = lx + 245
    if lx2 + 80 < w:
        cv2.circle(canvas, (lx2, y + 6), 1, (150, 150, 150), -1, cv2.LINE_AA)
        cv2.putText(canvas, "keypoint", (lx2 + 8, y + 11), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def run(
    path0: str,
    path1: str,
    address: str = "127.0.0.1:50051",
    out: str = "matches.png",
    max_keypoints: int = 2048,
    threshold: Optional[float] = None,
    timeout: float = 60.0,
    client: Optional[Client] = None,
) -> MatchResult:
    cv2 = _cv2()
    imgs = []
    for p in (path0, path1):
        im = cv2.imread(p, cv2.IMREAD_COLOR)
        if im is None:
            raise SystemExit(f"cannot read image {p}")
        imgs.append(im)
    feats = [rootsift_features(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), max_keypoints) for im in imgs]
    own = client is None
    c = client or Client(address, timeout=timeout)
    try:
        info = c.model_info()
        (k0, d0, _), (k1, d1, _) = feats
        size0 = (imgs[0].shape[1], imgs[0].shape[0])
        size1 = (imgs[1].shape[1], imgs[1].shape[0])
        r = c.match(k0, d0, size0, k1, d1, size1, threshold=threshold, return_sampled_indices=True)
    finally:
        if own:
            c.close()
    ns = len(r.sampled[-1][0]) if r.sampled else 0
    title = (
        f"{info.name} {info.version}: {r.num_matches} matches of {len(k0)} / {len(k1)} RootSIFT keypoints; "
        f"{ns} sampled per image in the last layer; {r.compute_us / 1000:.0f} ms"
    )
    canvas = draw_matches(imgs[0], imgs[1], k0, k1, r, title)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 9] if out.lower().endswith(".png") else []
    if not cv2.imwrite(out, canvas, params):
        raise SystemExit(f"cannot write {out}")
    print(title)
    print(f"wrote {out}")
    return r


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="makegnn-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("image0")
    ap.add_argument("image1")
    ap.add_argument("--address", default="127.0.0.1:50051", help="server host:port (default %(default)s)")
    ap.add_argument("--out", default="matches.png", help="output PNG (default %(default)s)")
    ap.add_argument("--max-keypoints", type=int, default=2048, help="per image (default %(default)s)")
    ap.add_argument("--threshold", type=float, default=None, help="match score threshold (default: the model's)")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds (default %(default)s)")
    a = ap.parse_args(argv)
    run(a.image0, a.image1, a.address, a.out, a.max_keypoints, a.threshold, a.timeout)
    return 0


if __name__ == "__main__":
    sys.exit(main())

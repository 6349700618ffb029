"""Read and write makegnn-loadtest pairs files (.mkgp, version 1; see loadtest/src/pairs.rs).

    b"MKGPAIR1" | u64 LE header length | JSON header | data (little-endian arrays)

Each image: n, width, height and byte offsets (into the data section) of keypoints (n x 2 f32),
descriptors (n x dim f32) and optional scores (n f32); each pair an optional truth offset
(n0 i32: the true match in image 1 of each keypoint of image 0, or -1).
"""

from __future__ import annotations

import json
import struct

import numpy as np

MAGIC = b"MKGPAIR1"


def read_pairs(path: str) -> tuple[int, list[dict]]:
    with open(path, "rb") as f:
        buf = f.read()
    if buf[:8] != MAGIC:
        raise ValueError(f"{path}: not a pairs file")
    (hlen,) = struct.unpack("<Q", buf[8:16])
    header = json.loads(buf[16:16 + hlen])
    data = memoryview(buf)[16 + hlen:]
    dim = header["dim"]

    def arr(off, count, dtype="<f4"):
        return np.frombuffer(data, dtype=dtype, count=count, offset=off).copy()

    pairs = []
    for p in header["pairs"]:
        imgs = []
        for key in ("image0", "image1"):
            h = p[key]
            n = h["n"]
            imgs.append({
                "keypoints": arr(h["keypoints"], 2 * n).reshape(n, 2),
                "descriptors": arr(h["descriptors"], n * dim).reshape(n, dim),
                "scores": None if h.get("scores") is None else arr(h["scores"], n),
                "width": h["width"], "height": h["height"],
            })
        truth = None if p.get("truth") is None else arr(p["truth"], p["image0"]["n"], "<i4")
        pairs.append({"id": p["id"], "image0": imgs[0], "image1": imgs[1], "truth": truth})
    return dim, pairs


def write_pairs(path: str, dim: int, pairs: list[dict]) -> None:
    data = bytearray()

    def put(a, dtype="<f4"):
        off = len(data)
        data.extend(np.ascontiguousarray(a, dtype=dtype).tobytes())
        return off

    headers = []
    for p in pairs:
        hs = {}
        for key in ("image0", "image1"):
            im = p[key]
            n = len(im["keypoints"])
            assert im["descriptors"].shape == (n, dim)
            hs[key] = {
                "n": n, "width": float(im["width"]), "height": float(im["height"]),
                "keypoints": put(im["keypoints"]), "descriptors": put(im["descriptors"]),
                "scores": None if im.get("scores") is None else put(im["scores"]),
            }
        truth = None if p.get("truth") is None else put(p["truth"], "<i4")
        headers.append({"id": p["id"], **hs, "truth": truth})
    header = json.dumps({"format": "makegnn-pairs", "version": 1, "dim": dim,
                         "pairs": headers}).encode()
    with open(path, "wb") as f:
        f.write(MAGIC + struct.pack("<Q", len(header)) + header + bytes(data))

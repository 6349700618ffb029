"""A matcher with the inputs and outputs of hloc's matchers (hloc/matchers/*.py), backed by a
remote `makegnn serve`, so a pipeline swaps its local matcher for the server by configuration.

Inputs (a dict, as hloc's match_features.py builds it; batched B x ... or unbatched):
    keypoints0 / keypoints1     (B, N, 2) pixel coordinates (x, y)
    descriptors0 / descriptors1 (B, D, N) -- hloc's layout; (B, N, D) is detected when unambiguous
    image_size0 / image_size1   (B, 2) as (width, height), or image0 / image1 (B, C, H, W)
                                (only their shape is read, as hloc's FeaturePairsDataset passes)
    scores0 / scores1           optional detection scores (sent when conf["send_scores"])
    sizes0 / sizes1, orientations0 / orientations1
                                optional SIFT geometry (B, N) each: diameters in pixels as
                                OpenCV's KeyPoint.size, orientations in radians
                                (`makegnn_client.keypoint_geometry` converts OpenCV and COLMAP
                                keypoints); sent when present unless conf["send_geometry"] is False, so a
                                server whose weights carry a rescorer rescores the matches
Outputs:
    matches0 (B, N0) int64 (-1: unmatched), matching_scores0 (B, N0) float32, and likewise
    matches1 / matching_scores1, plus matchability0 / matchability1.

Inputs may be numpy arrays or torch tensors; with torch tensors the outputs are torch tensors on
the device of keypoints0 (so hloc's `pred["matches0"][0].cpu().short().numpy()` works), otherwise
numpy arrays. torch is never imported unless a tensor is passed in.

Standalone:

    from makegnn_client.hloc import MaKeGNNMatcher
    matcher = MaKeGNNMatcher({"address": "127.0.0.1:50051"})
    pred = matcher(data)

Inside hloc, put this file at hloc/matchers/makegnn.py (hloc loads matchers by module name and
wants a subclass of its BaseModel defined there):

    from makegnn_client.hloc import MaKeGNNMatcherMixin
    from ..utils.base_model import BaseModel

    class MaKeGNN(MaKeGNNMatcherMixin, BaseModel):
        pass

and add a configuration to hloc.match_features.confs (see docs/clients.md).
"""
from __future__ import annotations

import sys
from typing import Any, Dict, List, Optional

import numpy as np

from .client import Client, RetryPolicy

__all__ = ["MaKeGNNMatcher", "MaKeGNNMatcherMixin", "DEFAULT_CONF"]

DEFAULT_CONF: Dict[str, Any] = {
    # connection
    "address": "127.0.0.1:50051",
    "timeout": 30.0,  # seconds per pair, retries included
    "max_attempts": 6,  # RESOURCE_EXHAUSTED / UNAVAILABLE retries with exponential backoff
    "tls": None,  # None: from the address scheme / certificates
    "root_certificates": None,  # PEM path
    "private_key": None,  # PEM path (client certificate)
    "certificate_chain": None,  # PEM path (client certificate)
    "server_name": None,
    "token": None,  # bearer token
    "f16": False,  # send descriptors as float16
    # model options (None: the model's defaults)
    "threshold": None,
    "sinkhorn_iterations": None,
    "sampling_ratio": None,
    "k": None,
    "sinkhorn_tolerance": None,
    # input handling
    "descriptors_layout": "auto",  # "DN" (hloc), "ND", or "auto" (DN unless the shape says ND)
    "send_scores": False,  # send scores0/1 as detection scores (models with encoder_scores)
    "send_geometry": True,  # send sizes0/1 and orientations0/1 when the data carries them
    "clip_keypoints": True,  # clamp keypoints into [0, size]: hloc's (x + .5) * s - .5 can dip below 0
}

_MODEL_OPTIONS = ("threshold", "sinkhorn_iterations", "sampling_ratio", "k", "sinkhorn_tolerance")


def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _np(x: Any) -> np.ndarray:
    if _is_torch(x):
        return x.detach().cpu().float().numpy() if x.is_floating_point() else x.detach().cpu().numpy()
    return np.asarray(x)


class MaKeGNNMatcherMixin:
    """hloc's matcher protocol (`default_conf`, `required_inputs`, `_init`, `_forward`): mix it
    into hloc's BaseModel, or use MaKeGNNMatcher, which needs neither hloc nor torch."""

    default_conf = DEFAULT_CONF
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]

    def _init(self, conf: Dict[str, Any]) -> None:
        unknown = set(conf) - set(DEFAULT_CONF) - {"name"}
        if unknown:
            raise ValueError(f"unknown makegnn matcher option(s) {sorted(unknown)}; known: {sorted(DEFAULT_CONF)}")
        if conf["descriptors_layout"] not in ("auto", "DN", "ND"):
            raise ValueError('descriptors_layout must be "auto", "DN" or "ND"')
        self._client_conf = conf
        self._client: Optional[Client] = None

    @property
    def client(self) -> Client:
        if self._client is None:
            c = self._client_conf
            self._client = Client(
                c["address"],
                timeout=c["timeout"],
                retry=RetryPolicy(max_attempts=int(c["max_attempts"])),
                f16=bool(c["f16"]),
                tls=c["tls"],
                root_certificates=c["root_certificates"],
                private_key=c["private_key"],
                certificate_chain=c["certificate_chain"],
                server_name=c["server_name"],
                token=c["token"],
            )
        return self._client

    # -- input decoding

    def _descriptors(self, d: np.ndarray, n: int) -> np.ndarray:
        """(B, D, N) or (B, N, D) -> (B, N, D)."""
        layout = self._client_conf["descriptors_layout"]
        if layout == "auto":
            layout = "DN" if d.shape[-1] == n or d.shape[-2] != n else "ND"
        return np.swapaxes(d, -1, -2) if layout == "DN" else d

    def _sizes(self, data: Dict[str, Any], i: int, b: int) -> np.ndarray:
        if f"image_size{i}" in data:
            s = _np(data[f"image_size{i}"]).astype(np.float64).reshape(-1, 2)
        elif f"image{i}" in data:
            shape = tuple(data[f"image{i}"].shape)
            if len(shape) < 2:
                raise ValueError(f"image{i} must be (..., H, W), got shape {shape}")
            s = np.array([[shape[-1], shape[-2]]], dtype=np.float64)
        else:
            raise KeyError(f"missing image_size{i} (width, height) or image{i} (..., H, W) in data")
        if s.shape[0] == 1 and b > 1:
            s = np.repeat(s, b, axis=0)
        if s.shape[0] != b:
            raise ValueError(f"image_size{i}: {s.shape[0]} sizes for a batch of {b}")
        return s

    def _forward(self, data: Dict[str, Any]) -> Dict[str, Any]:
        k0, k1 = _np(data["keypoints0"]), _np(data["keypoints1"])
        batched = k0.ndim == 3
        if not batched:
            k0, k1 = k0[None], k1[None]
        d0, d1 = _np(data["descriptors0"]), _np(data["descriptors1"])
        if not batched:
            d0, d1 = d0[None], d1[None]
        if k0.ndim != 3 or k0.shape[-1] != 2 or k1.ndim != 3 or k1.shape[-1] != 2:
            raise ValueError(f"keypoints must be (B, N, 2), got {k0.shape} and {k1.shape}")
        b = k0.shape[0]
        d0 = self._descriptors(d0, k0.shape[1])
        d1 = self._descriptors(d1, k1.shape[1])
        s0, s1 = self._sizes(data, 0, b), self._sizes(data, 1, b)
        c = self._client_conf
        opts = {k: c[k] for k in _MODEL_OPTIONS if c[k] is not None}
        sc0 = sc1 = None
        if c["send_scores"] and "scores0" in data and "scores1" in data:
            sc0, sc1 = _np(data["scores0"]), _np(data["scores1"])
            if not batched:
                sc0, sc1 = sc0[None], sc1[None]
        geometry = None
        keys = ("sizes0", "orientations0", "sizes1", "orientations1")
        if c["send_geometry"] and all(k in data for k in keys):
            geometry = [_np(data[k]) for k in keys]
            if not batched:
                geometry = [g[None] for g in geometry]
        pairs: List[Dict[str, Any]] = []
        for j in range(b):
            kp0, kp1 = k0[j].astype(np.float32), k1[j].astype(np.float32)
            if c["clip_keypoints"]:
                kp0 = np.clip(kp0, 0.0, s0[j].astype(np.float32))
                kp1 = np.clip(kp1, 0.0, s1[j].astype(np.float32))
            p: Dict[str, Any] = dict(kpts0=kp0, desc0=d0[j], size0=s0[j], kpts1=kp1, desc1=d1[j], size1=s1[j])
            if sc0 is not None:
                p["keypoint_scores0"], p["keypoint_scores1"] = sc0[j], sc1[j]
            if geometry is not None:
                p.update({k: g[j] for k, g in zip(keys, geometry)})
            pairs.append(p)
        if b == 1:
            p = dict(pairs[0])
            args = [p.pop(k) for k in ("kpts0", "desc0", "size0", "kpts1", "desc1", "size1")]
            results = [self.client.match(*args, **p, **opts)]
        else:
            results = [r for _, r in self.client.match_many(pairs, timeout=None, **opts)]
        out = {
            "matches0": np.stack([r.matches0 for r in results]).astype(np.int64),
            "matches1": np.stack([r.matches1 for r in results]).astype(np.int64),
            "matching_scores0": np.stack([r.scores0 for r in results]).astype(np.float32),
            "matching_scores1": np.stack([r.scores1 for r in results]).astype(np.float32),
            "matchability0": np.stack([r.matchability0 for r in results]).astype(np.float32),
            "matchability1": np.stack([r.matchability1 for r in results]).astype(np.float32),
        }
        if not batched:
            out = {k: v[0] for k, v in out.items()}
        if _is_torch(data["keypoints0"]):
            import torch

            dev = data["keypoints0"].device
            return {k: torch.from_numpy(v).to(dev) for k, v in out.items()}
        return out


class MaKeGNNMatcher(MaKeGNNMatcherMixin):
    """hloc-style matcher without hloc or torch: `MaKeGNNMatcher(conf)(data) -> pred`."""

    def __init__(self, conf: Optional[Dict[str, Any]] = None):
        self.conf = conf = {**self.default_conf, **(conf or {})}
        self.required_inputs = list(self.required_inputs)
        self._init(conf)

    def forward(self, data: Dict[str, Any]) -> Dict[str, Any]:
        for key in self.required_inputs:
            if key not in data:
                raise KeyError(f"Missing key {key} in data")
        return self._forward(data)

    __call__ = forward

    # hloc calls Model(conf).eval().to(device)
    def eval(self) -> "MaKeGNNMatcher":
        return self

    def to(self, *args: Any, **kwargs: Any) -> "MaKeGNNMatcher":
        return self

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

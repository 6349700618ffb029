"""A small synchronous client for the makegnn.v1.Matcher service.

    from makegnn_client import Client

    with Client("127.0.0.1:50051") as c:
        r = c.match(kpts0, desc0, (w0, h0), kpts1, desc1, (w1, h1), threshold=0.2)
        r.matches0, r.scores0, r.matchability0, r.matchability1

Conventions follow proto/makegnn/v1/matcher.proto: keypoints are (N, 2) pixel coordinates
(x, y) with 0 <= x <= width and 0 <= y <= height, descriptors are (N, D) rows (one per
keypoint), image sizes are (width, height).
"""
from __future__ import annotations

import heapq
import itertools
import os
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import grpc
import numpy as np

from ._proto import matcher_pb2 as pb
from ._proto import matcher_pb2_grpc as pb_grpc

__all__ = [
    "Client",
    "MatchResult",
    "RetryPolicy",
    "MatchError",
    "InvalidArgumentError",
    "ResourceExhaustedError",
    "UnavailableError",
    "DeadlineExceededError",
    "OPTION_NAMES",
    "keypoint_geometry",
]

#: The keyword options of `Client.match` / `Client.match_many` (MatchOptions in the proto).
OPTION_NAMES = (
    "threshold",
    "sinkhorn_iterations",
    "sampling_ratio",
    "k",
    "return_sampled_indices",
    "sinkhorn_tolerance",
    "prune_threshold",
    "exit_confidence",
    "rescore",
)

PathOrBytes = Union[str, os.PathLike, bytes, None]


# ----------------------------------------------------------------------------------------- errors


class MatchError(Exception):
    """A request failed with a gRPC status. `code` is a `grpc.StatusCode`, `details` the server's
    message (for INVALID_ARGUMENT it starts `invalid <field>:`), `id` the request id if known."""

    def __init__(self, code: grpc.StatusCode, details: str, id: str = "", attempts: int = 1):
        self.code = code
        self.details = details
        self.id = id
        self.attempts = attempts
        where = f" (request {id!r})" if id else ""
        tries = f" after {attempts} attempts" if attempts > 1 else ""
        super().__init__(f"{code.name}{where}{tries}: {details}")


class InvalidArgumentError(MatchError, ValueError):
    """INVALID_ARGUMENT: the server rejected the input; `details` names the field."""


class ResourceExhaustedError(MatchError):
    """RESOURCE_EXHAUSTED: the server's queue was full (and the retries ran out)."""


class UnavailableError(MatchError):
    """UNAVAILABLE: server warming up, draining or unreachable (and the retries ran out)."""


class DeadlineExceededError(MatchError, TimeoutError):
    """DEADLINE_EXCEEDED: no answer within the deadline."""


_ERRORS = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceededError,
}
_CODE_BY_VALUE = {c.value[0]: c for c in grpc.StatusCode}


def _error(code: grpc.StatusCode, details: str, id: str = "", attempts: int = 1) -> MatchError:
    return _ERRORS.get(code, MatchError)(code, details, id, attempts)


# ---------------------------------------------------------------------------------------- retries


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff with jitter, for RESOURCE_EXHAUSTED and UNAVAILABLE only (every other
    code fails at once). Attempt n (1-based) that fails waits
    min(max_backoff, initial_backoff * multiplier ** (n - 1)) * (1 +- jitter) seconds, never past
    the call's deadline. `max_attempts=1` disables retries."""

    max_attempts: int = 6
    initial_backoff: float = 0.05
    max_backoff: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2
    retry_codes: frozenset = frozenset({grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE})

    def backoff(self, attempt: int) -> float:
        b = min(self.max_backoff, self.initial_backoff * self.multiplier ** max(0, attempt - 1))
        return max(0.0, b * (1.0 + self.jitter * (2.0 * random.random() - 1.0)))

    def retryable(self, code: grpc.StatusCode, attempt: int) -> bool:
        return code in self.retry_codes and attempt < self.max_attempts


NO_RETRY = RetryPolicy(max_attempts=1)


# ---------------------------------------------------------------------------------------- results


@dataclass
class MatchResult:
    """One matched pair, as numpy arrays.

    matches0 (N0,) int32: index in image1 of each keypoint of image0, or -1; matches1 likewise.
    scores0 / scores1 (float32): match confidences, 0 where unmatched.
    matchability0 / matchability1 (float32): per-keypoint matchability.
    sampled: one (indices0, indices1) uint32 pair per BCAS layer, when return_sampled_indices.
    """

    id: str
    matches0: np.ndarray
    matches1: np.ndarray
    scores0: np.ndarray
    scores1: np.ndarray
    matchability0: np.ndarray
    matchability1: np.ndarray
    sampled: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    queue_us: int = 0
    compute_us: int = 0
    batch_size: int = 0
    sinkhorn_iterations: int = 0
    attempts: int = 1
    #: BCAS + MKACA layers run (fewer than the model's after an early exit).
    layers_run: int = 0
    #: Whether the scores are the geometric-consistency rescoring's (both images sent SIFT sizes
    #: and orientations, and the server's weights carry a rescorer).
    rescored: bool = False

    @property
    def num_matches(self) -> int:
        return int((self.matches0 >= 0).sum())

    def pairs(self) -> np.ndarray:
        """(M, 2) int array of matched (index0, index1)."""
        i = np.flatnonzero(self.matches0 >= 0)
        return np.stack([i, self.matches0[i]], axis=1).astype(np.int64)

    @classmethod
    def from_proto(cls, r: "pb.MatchResponse", attempts: int = 1) -> "MatchResult":
        t = r.timing
        return cls(
            id=r.id,
            matches0=np.array(r.matches0, dtype=np.int32),
            matches1=np.array(r.matches1, dtype=np.int32),
            scores0=np.array(r.scores0, dtype=np.float32),
            scores1=np.array(r.scores1, dtype=np.float32),
            matchability0=np.array(r.matchability0, dtype=np.float32),
            matchability1=np.array(r.matchability1, dtype=np.float32),
            sampled=[
                (np.array(s.indices0, dtype=np.uint32), np.array(s.indices1, dtype=np.uint32)) for s in r.sampled
            ],
            queue_us=t.queue_us,
            compute_us=t.compute_us,
            batch_size=t.batch_size,
            sinkhorn_iterations=r.sinkhorn_iterations,
            attempts=attempts,
            layers_run=r.layers_run,
            rescored=r.rescored,
        )


# ------------------------------------------------------------------------------------ encoding


def _read(x: PathOrBytes) -> Optional[bytes]:
    if x is None or isinstance(x, bytes):
        return x
    with open(x, "rb") as f:
        return f.read()


def _size(size: Any, which: str) -> Tuple[float, float]:
    s = np.asarray(size, dtype=np.float64).reshape(-1)
    if s.shape != (2,):
        raise ValueError(f"{which}: image size must be (width, height), got {size!r}")
    return float(s[0]), float(s[1])


def encode_image(
    keypoints: Any,
    descriptors: Any,
    size: Any,
    keypoint_scores: Any = None,
    f16: bool = False,
    which: str = "image",
    sizes: Any = None,
    orientations: Any = None,
) -> "pb.Image":
    """An `Image` message from (N, 2) keypoints, (N, D) descriptors and (width, height).

    sizes / orientations: optional SIFT geometry, (N,) each and both or neither: the keypoint's
    diameter in pixels as OpenCV's `KeyPoint.size` (`keypoint_geometry` converts OpenCV and
    COLMAP keypoints) and its orientation in radians. They let a server whose weights carry a
    rescorer rescore the pair's matches for geometric consistency."""
    k = np.asarray(keypoints, dtype=np.float32)
    if k.size == 0:
        k = k.reshape(0, 2)
    if k.ndim != 2 or k.shape[1] != 2:
        raise ValueError(f"{which}: keypoints must be an (N, 2) array of (x, y), got shape {k.shape}")
    n = k.shape[0]
    d = np.asarray(descriptors, dtype=np.float32)
    if n == 0 and d.size == 0:
        d = d.reshape(0, 0)
    if d.ndim != 2 or d.shape[0] != n:
        hint = " (hloc stores D x N: transpose it, or use makegnn_client.hloc)" if d.ndim == 2 and d.shape[1] == n else ""
        raise ValueError(f"{which}: descriptors must be (N, D) with N = {n} rows, got shape {d.shape}{hint}")
    w, h = _size(size, which)
    img = pb.Image(width=w, height=h)
    img.keypoints.extend(k.reshape(-1).tolist())
    if n:
        if f16:
            img.f16_le = np.ascontiguousarray(d, dtype="<f2").tobytes()
        else:
            img.f32_le = np.ascontiguousarray(d, dtype="<f4").tobytes()
    if keypoint_scores is not None:
        s = np.asarray(keypoint_scores, dtype=np.float32).reshape(-1)
        if s.shape[0] != n:
            raise ValueError(f"{which}: {s.shape[0]} keypoint scores for {n} keypoints")
        img.scores.extend(s.tolist())
    if (sizes is None) != (orientations is None):
        raise ValueError(f"{which}: send sizes and orientations together")
    if sizes is not None:
        for name, v in (("sizes", sizes), ("orientations", orientations)):
            a = np.asarray(v, dtype=np.float32).reshape(-1)
            if a.shape[0] != n:
                raise ValueError(f"{which}: {a.shape[0]} {name} for {n} keypoints")
            getattr(img, name).extend(a.tolist())
    return img


def keypoint_geometry(keypoints: Any, convention: str = "opencv") -> Tuple[np.ndarray, np.ndarray]:
    """(sizes, orientations) as the service takes them, from a detector's keypoints.

    convention "opencv": a list of `cv2.KeyPoint` (size is the diameter; angle in degrees).
    "colmap": COLMAP / pycolmap keypoints, an (N, 4) array of (x, y, scale, orientation in
    radians) or an (N, 6) array of (x, y, a11, a12, a21, a22) affine shapes (scale: the mean norm
    of the shape's columns, orientation: atan2(a21, a11), as COLMAP computes them); COLMAP's
    scale is the detection's Gaussian sigma, half OpenCV's diameter. Keypoints without an
    orientation (OpenCV's angle -1) are refused."""
    if convention == "opencv":
        if any(k.angle < 0 for k in keypoints):
            raise ValueError("a keypoint has no orientation (angle -1): detect with orientations")
        sizes = np.array([k.size for k in keypoints], dtype=np.float32)
        oris = np.deg2rad(np.array([k.angle for k in keypoints], dtype=np.float64)).astype(np.float32)
        return sizes, oris
    if convention != "colmap":
        raise ValueError('convention must be "opencv" or "colmap"')
    k = np.asarray(keypoints, dtype=np.float64)
    if k.ndim != 2 or k.shape[1] not in (4, 6):
        raise ValueError(f"COLMAP keypoints must be (N, 4) or (N, 6), got shape {k.shape}")
    if k.shape[1] == 4:
        scale, ori = k[:, 2], k[:, 3]
    else:  # COLMAP's FeatureKeypoint::ComputeScale and ComputeOrientation
        a11, a12, a21, a22 = k[:, 2], k[:, 3], k[:, 4], k[:, 5]
        scale = (np.hypot(a11, a21) + np.hypot(a12, a22)) / 2
        ori = np.arctan2(a21, a11)
    return (2 * scale).astype(np.float32), ori.astype(np.float32)


def encode_options(options: Mapping[str, Any]) -> Optional["pb.MatchOptions"]:
    unknown = set(options) - set(OPTION_NAMES)
    if unknown:
        raise TypeError(f"unknown match option(s) {sorted(unknown)}; known: {', '.join(OPTION_NAMES)}")
    set_ = {k: v for k, v in options.items() if v is not None}
    if not set_:
        return None
    o = pb.MatchOptions()
    for k, v in set_.items():
        if k in ("return_sampled_indices", "rescore"):
            setattr(o, k, bool(v))
        elif k in ("sinkhorn_iterations", "k"):
            setattr(o, k, int(v))
        else:
            setattr(o, k, float(v))
    return o


def build_request(
    kpts0: Any,
    desc0: Any,
    size0: Any,
    kpts1: Any,
    desc1: Any,
    size1: Any,
    *,
    id: str = "",
    keypoint_scores0: Any = None,
    keypoint_scores1: Any = None,
    sizes0: Any = None,
    orientations0: Any = None,
    sizes1: Any = None,
    orientations1: Any = None,
    f16: bool = False,
    **options: Any,
) -> "pb.MatchRequest":
    """A `MatchRequest` from numpy-like inputs (see `Client.match`)."""
    return pb.MatchRequest(
        id=id,
        image0=encode_image(kpts0, desc0, size0, keypoint_scores0, f16, "image0", sizes0, orientations0),
        image1=encode_image(kpts1, desc1, size1, keypoint_scores1, f16, "image1", sizes1, orientations1),
        options=encode_options(options),
    )


_PAIR_KEYS = ("kpts0", "desc0", "size0", "kpts1", "desc1", "size1")
_PAIR_EXTRA = ("id", "keypoint_scores0", "keypoint_scores1", "sizes0", "orientations0", "sizes1", "orientations1")


def _pair_request(pair: Any, index: int, f16: bool, options: Mapping[str, Any]) -> "pb.MatchRequest":
    if isinstance(pair, pb.MatchRequest):
        req = pb.MatchRequest()
        req.CopyFrom(pair)
        if not req.id:
            req.id = str(index)
        merged = encode_options(options)
        if merged is not None:  # the call's options, under those the request sets itself
            if req.HasField("options"):
                merged.MergeFrom(req.options)
            req.options.CopyFrom(merged)
        return req
    if isinstance(pair, Mapping):
        missing = [k for k in _PAIR_KEYS if k not in pair]
        if missing:
            raise ValueError(f"pair {index}: missing {missing} (keys: {', '.join(_PAIR_KEYS + _PAIR_EXTRA)})")
        extra = {k: pair[k] for k in _PAIR_EXTRA if k in pair}
        extra.setdefault("id", str(index))
        opts = {**options, **{k: pair[k] for k in OPTION_NAMES if k in pair}}
        return build_request(*(pair[k] for k in _PAIR_KEYS), f16=pair.get("f16", f16), **extra, **opts)
    if len(pair) != 6:
        raise ValueError(f"pair {index}: expected (kpts0, desc0, size0, kpts1, desc1, size1), a dict or a MatchRequest")
    return build_request(*pair, id=str(index), f16=f16, **options)


# ----------------------------------------------------------------------------------------- client


def _parse_address(address: str) -> Tuple[str, Optional[bool]]:
    for scheme, tls in (("https://", True), ("http://", False), ("grpcs://", True), ("grpc://", False)):
        if address.startswith(scheme):
            return address[len(scheme) :].rstrip("/"), tls
    return address, None


class Client:
    """A connection to a `makegnn serve`.

    address: "host:port" (also "http://host:port"; "https://..." turns TLS on).
    timeout: default deadline in seconds of one `match` call, retries included (None: none).
    retry: a RetryPolicy (RESOURCE_EXHAUSTED / UNAVAILABLE only); `max_attempts=1` disables.
    f16: send descriptors as float16 (half the bytes; the server widens them to float32).
    tls: use a secure channel. root_certificates: PEM (path or bytes) to trust instead of the
        system roots; private_key + certificate_chain: a client certificate (mutual TLS);
        server_name: override the name checked in the server's certificate.
    token: bearer token, sent as `authorization: Bearer <token>` metadata on every call.
    metadata: extra (key, value) metadata for every call.
    max_message_bytes: largest message sent or received (the server's default limit is 32 MiB).
    channel_options: extra grpc channel options; channel: use this channel instead.
    """

    def __init__(
        self,
        address: str = "127.0.0.1:50051",
        *,
        timeout: Optional[float] = 30.0,
        retry: RetryPolicy = RetryPolicy(),
        f16: bool = False,
        tls: Optional[bool] = None,
        root_certificates: PathOrBytes = None,
        private_key: PathOrBytes = None,
        certificate_chain: PathOrBytes = None,
        server_name: Optional[str] = None,
        token: Optional[str] = None,
        metadata: Sequence[Tuple[str, str]] = (),
        max_message_bytes: int = 64 << 20,
        channel_options: Sequence[Tuple[str, Any]] = (),
        channel: Optional[grpc.Channel] = None,
    ):
        target, scheme_tls = _parse_address(address)
        if tls is None:
            tls = bool(scheme_tls) or any(x is not None for x in (root_certificates, private_key, certificate_chain))
        if (private_key is None) != (certificate_chain is None):
            raise ValueError("a client certificate needs both private_key and certificate_chain")
        self.address = target
        self.timeout = timeout
        self.retry = retry
        self.f16 = f16
        self.tls = tls
        opts = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ]
        if server_name:
            opts.append(("grpc.ssl_target_name_override", server_name))
        opts.extend(channel_options)
        if channel is not None:
            self._channel = channel
        elif tls:
            creds = grpc.ssl_channel_credentials(
                root_certificates=_read(root_certificates),
                private_key=_read(private_key),
                certificate_chain=_read(certificate_chain),
            )
            self._channel = grpc.secure_channel(target, creds, options=opts)
        else:
            self._channel = grpc.insecure_channel(target, options=opts)
        md = list(metadata)
        if token:
            md.append(("authorization", f"Bearer {token}"))
        self._metadata = tuple(md)
        self._stub = pb_grpc.MatcherStub(self._channel)
        self._health = self._channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=lambda service: b"\n" + bytes([len(service)]) + service.encode() if service else b"",
            response_deserializer=lambda b: b,
        )
        self._info: Optional["pb.ModelInfo"] = None

    # -- lifecycle

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- health and info

    def health(self, service: str = "", timeout: float = 5.0) -> str:
        """The grpc.health.v1 status: "SERVING", "NOT_SERVING", "UNKNOWN" or "SERVICE_UNKNOWN"."""
        raw = self._health(service, timeout=timeout, metadata=self._metadata)
        # HealthCheckResponse { ServingStatus status = 1; } -> b"\x08<status>" (absent: UNKNOWN)
        status = raw[1] if len(raw) >= 2 and raw[0] == 0x08 else 0
        return {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}.get(status, "UNKNOWN")

    def wait_for_ready(self, timeout: float = 30.0, service: str = "makegnn.v1.Matcher") -> None:
        """Block until health reports SERVING (the model is loaded and warmed up)."""
        deadline = time.monotonic() + timeout
        last = "no answer"
        while True:
            try:
                last = self.health(service, timeout=max(0.05, min(2.0, deadline - time.monotonic())))
                if last == "SERVING":
                    return
            except grpc.RpcError as e:
                last = f"{e.code().name}: {e.details()}"
            if time.monotonic() >= deadline:
                raise UnavailableError(grpc.StatusCode.UNAVAILABLE, f"{self.address} not SERVING after {timeout}s ({last})")
            time.sleep(0.05)

    def model_info(self, refresh: bool = False) -> "pb.ModelInfo":
        """GetModelInfo (cached): model name, version, descriptor_dim, server limits, metadata."""
        if self._info is None or refresh:
            self._info = self._call(self._stub.GetModelInfo, pb.GetModelInfoRequest(), self.timeout, "")[0]
        return self._info

    # -- one pair

    def match(
        self,
        kpts0: Any,
        desc0: Any,
        size0: Any,
        kpts1: Any,
        desc1: Any,
        size1: Any,
        *,
        keypoint_scores0: Any = None,
        keypoint_scores1: Any = None,
        sizes0: Any = None,
        orientations0: Any = None,
        sizes1: Any = None,
        orientations1: Any = None,
        id: str = "",
        timeout: Any = "default",
        f16: Optional[bool] = None,
        **options: Any,
    ) -> MatchResult:
        """Match one pair.

        kpts0 / kpts1: (N, 2) keypoints (x, y) in pixels; desc0 / desc1: (N, D) descriptors;
        size0 / size1: (width, height). keypoint_scores0/1: optional detection scores (N,).
        sizes0/1, orientations0/1: optional SIFT geometry (N,) each (see `encode_image`); with
        them a server whose weights carry a rescorer rescores the matches (`MatchResult.rescored`).
        Options (unset: model defaults): threshold, sinkhorn_iterations, sampling_ratio, k,
        return_sampled_indices, sinkhorn_tolerance, prune_threshold, exit_confidence, rescore.
        timeout: deadline in seconds for the whole call including retries (default: the client's).
        Raises InvalidArgumentError, ResourceExhaustedError, UnavailableError,
        DeadlineExceededError or MatchError.
        """
        req = build_request(
            kpts0,
            desc0,
            size0,
            kpts1,
            desc1,
            size1,
            id=id,
            keypoint_scores0=keypoint_scores0,
            keypoint_scores1=keypoint_scores1,
            sizes0=sizes0,
            orientations0=orientations0,
            sizes1=sizes1,
            orientations1=orientations1,
            f16=self.f16 if f16 is None else f16,
            **options,
        )
        return self.match_request(req, timeout=timeout)

    def match_request(self, request: "pb.MatchRequest", *, timeout: Any = "default") -> MatchResult:
        """Send a prepared `MatchRequest` (with retries); returns a MatchResult."""
        resp, attempts = self._call(self._stub.Match, request, self.timeout if timeout == "default" else timeout, request.id)
        return MatchResult.from_proto(resp, attempts)

    def _call(self, method: Any, request: Any, timeout: Optional[float], id: str) -> Tuple[Any, int]:
        deadline = None if timeout is None else time.monotonic() + timeout
        attempt = 0
        while True:
            attempt += 1
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceededError(grpc.StatusCode.DEADLINE_EXCEEDED, f"deadline of {timeout}s passed", id, attempt - 1)
            try:
                return method(request, timeout=remaining, metadata=self._metadata), attempt
            except grpc.RpcError as e:
                code, details = e.code(), e.details() or ""
                if not self.retry.retryable(code, attempt):
                    raise _error(code, details, id, attempt) from None
                pause = self.retry.backoff(attempt)
                if deadline is not None and time.monotonic() + pause >= deadline:
                    raise _error(code, details + f" (no time left for a retry within {timeout}s)", id, attempt) from None
                time.sleep(pause)

    # -- one query, many references

    def match_one_to_many(
        self,
        query: Any,
        references: Sequence[Any],
        *,
        id: str = "",
        timeout: Any = "default",
        f16: Optional[bool] = None,
        **options: Any,
    ) -> List[MatchResult]:
        """Match one query image against K references in one call (MatchOneToMany): the query is
        sent once and the K pairs are admitted and queued together. `query` and each reference
        are (kpts, desc, size), (kpts, desc, size, keypoint_scores) or (kpts, desc, size,
        keypoint_scores, sizes, orientations) tuples (keypoint_scores may be None), or `pb.Image`.
        Returns K MatchResults in reference order (query = image0, reference = image1).
        Options as in `match`. Retried as a whole on RESOURCE_EXHAUSTED / UNAVAILABLE."""
        use_f16 = self.f16 if f16 is None else f16

        def image(x: Any, which: str) -> "pb.Image":
            if isinstance(x, pb.Image):
                return x
            if len(x) not in (3, 4, 6):
                raise ValueError(
                    f"{which}: expected (kpts, desc, size[, keypoint_scores[, sizes, orientations]]) or a pb.Image"
                )
            geometry = (x[4], x[5]) if len(x) == 6 else (None, None)
            return encode_image(x[0], x[1], x[2], x[3] if len(x) >= 4 else None, use_f16, which, *geometry)

        req = pb.OneToManyRequest(
            id=id,
            query=image(query, "query"),
            references=[image(r, f"references[{k}]") for k, r in enumerate(references)],
            options=encode_options(options),
        )
        resp, attempts = self._call(
            self._stub.MatchOneToMany, req, self.timeout if timeout == "default" else timeout, id
        )
        return [MatchResult.from_proto(r, attempts) for r in resp.results]

    # -- many pairs

    def match_many(
        self,
        pairs: Iterable[Any],
        *,
        window: Optional[int] = None,
        ordered: bool = True,
        return_exceptions: bool = False,
        timeout: Optional[float] = None,
        f16: Optional[bool] = None,
        **options: Any,
    ) -> Iterator[Tuple[int, Union[MatchResult, MatchError]]]:
        """Match many pairs over one MatchStream; yields (index, MatchResult) per pair.

        pairs: an iterable (read lazily, so it may be a generator over thousands of pairs) of
            (kpts0, desc0, size0, kpts1, desc1, size1) tuples, dicts with those keys (plus
            optional id, keypoint_scores0/1 and per-pair options), or MatchRequest messages (the
            call's options fill in those a message leaves unset; return_sampled_indices, a plain
            bool, is on where either sets it).
        window: most requests in flight at once (default: twice the server's stream_window).
            Memory stays bounded by the window, also with ordered=True.
        ordered: yield in input order (default) or as answers arrive.
        return_exceptions: yield a MatchError for a pair that failed instead of raising it.
        timeout: deadline of the whole stream in seconds (default: none).
        Pairs answered RESOURCE_EXHAUSTED / UNAVAILABLE are resent after a backoff (per the
        client's RetryPolicy); if the stream itself breaks with one of those codes it is reopened
        and the unanswered pairs are resent.
        """
        if window is None:
            try:
                window = 2 * max(1, int(self.model_info().limits.stream_window))
            except MatchError:
                window = 32
        if window < 1:
            raise ValueError("window must be >= 1")
        state = _StreamState(
            pairs=iter(pairs),
            window=window,
            f16=self.f16 if f16 is None else f16,
            options=options,
            retry=self.retry,
        )
        deadline = None if timeout is None else time.monotonic() + timeout
        stream_attempt = 0
        ready: Dict[int, Union[MatchResult, MatchError]] = {}
        next_out = 0
        try:
            while True:
                stream_attempt += 1
                state.start_stream()
                remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
                call = self._stub.MatchStream(state.requests(), timeout=remaining, metadata=self._metadata)
                state.call = call
                try:
                    for resp in call:
                        done = state.on_response(resp)
                        if done is None:
                            continue
                        index, result = done
                        if isinstance(result, MatchError) and not return_exceptions:
                            raise result
                        if not ordered:
                            state.release()
                            yield index, result
                            continue
                        ready[index] = result
                        while next_out in ready:
                            r = ready.pop(next_out)
                            state.release()
                            yield next_out, r
                            next_out += 1
                    state.raise_source_error()
                    if state.finished():
                        return
                    raise _error(grpc.StatusCode.INTERNAL, "MatchStream ended with pairs unanswered")
                except grpc.RpcError as e:
                    state.raise_source_error()
                    code, details = e.code(), e.details() or ""
                    if not self.retry.retryable(code, stream_attempt):
                        raise _error(code, f"MatchStream: {details}", "", stream_attempt) from None
                    pause = self.retry.backoff(stream_attempt)
                    if deadline is not None and time.monotonic() + pause >= deadline:
                        raise _error(code, f"MatchStream: {details}", "", stream_attempt) from None
                    time.sleep(pause)
                    state.requeue_unanswered()
        finally:
            state.close()


class _StreamState:
    """Shared between the request generator (run by a grpc thread) and the response loop."""

    def __init__(self, pairs: Iterator[Any], window: int, f16: bool, options: Mapping[str, Any], retry: RetryPolicy):
        self.pairs = pairs
        self.window = window
        self.f16 = f16
        self.options = dict(options)
        self.retry = retry
        self.cond = threading.Condition()
        self.index = 0
        self.exhausted = False
        self.source_error: Optional[BaseException] = None
        self.slots = 0  # pairs read from the source and not yet released to the caller
        self.unanswered: Dict[str, Tuple[int, "pb.MatchRequest", int]] = {}  # id -> (index, req, attempt)
        self.retry_heap: List[Tuple[float, int, str]] = []
        self.seq = itertools.count()
        self.closed = False
        self.generation = 0
        self.call: Any = None

    def start_stream(self) -> None:
        with self.cond:
            self.generation += 1

    def requests(self) -> Iterator["pb.MatchRequest"]:
        gen = self.generation
        while True:
            with self.cond:
                while True:
                    if self.closed or gen != self.generation:
                        return
                    now = time.monotonic()
                    if self.retry_heap and self.retry_heap[0][0] <= now:
                        _, _, id = heapq.heappop(self.retry_heap)
                        if id in self.unanswered:
                            req = self.unanswered[id][1]
                            break
                        continue
                    if not self.exhausted and self.slots < self.window:
                        try:
                            pair = next(self.pairs)
                        except StopIteration:
                            self.exhausted = True
                            continue
                        except BaseException as e:  # the caller's iterable failed: stop cleanly
                            self.source_error = e
                            self.exhausted = True
                            self.closed = True
                            return
                        try:
                            req = _pair_request(pair, self.index, self.f16, self.options)
                        except BaseException as e:
                            self.source_error = e
                            self.exhausted = True
                            self.closed = True
                            return
                        if req.id in self.unanswered:
                            self.source_error = ValueError(f"pair {self.index}: duplicate request id {req.id!r}")
                            self.closed = True
                            return
                        self.unanswered[req.id] = (self.index, req, 1)
                        self.index += 1
                        self.slots += 1
                        break
                    if self.exhausted and not self.unanswered:
                        return  # half-close: the server answers what is in flight and ends
                    wait = None
                    if self.retry_heap:
                        wait = max(0.0, self.retry_heap[0][0] - now)
                    self.cond.wait(timeout=wait if wait is not None else 0.5)
            yield req

    def on_response(self, resp: "pb.MatchStreamResponse") -> Optional[Tuple[int, Union[MatchResult, MatchError]]]:
        with self.cond:
            entry = self.unanswered.get(resp.id)
            if entry is None:
                return None  # a late duplicate after a stream restart
            index, req, attempt = entry
            if resp.WhichOneof("result") == "error":
                code = _CODE_BY_VALUE.get(resp.error.code, grpc.StatusCode.UNKNOWN)
                if self.retry.retryable(code, attempt):
                    self.unanswered[resp.id] = (index, req, attempt + 1)
                    heapq.heappush(self.retry_heap, (time.monotonic() + self.retry.backoff(attempt), next(self.seq), resp.id))
                    self.cond.notify_all()
                    return None
                result: Union[MatchResult, MatchError] = _error(code, resp.error.message, resp.id, attempt)
            else:
                result = MatchResult.from_proto(resp.response, attempt)
            del self.unanswered[resp.id]
            self.cond.notify_all()
            return index, result

    def release(self) -> None:
        with self.cond:
            self.slots -= 1
            self.cond.notify_all()

    def requeue_unanswered(self) -> None:
        with self.cond:
            self.retry_heap = []
            now = time.monotonic()
            for id in self.unanswered:
                heapq.heappush(self.retry_heap, (now, next(self.seq), id))
            self.cond.notify_all()

    def finished(self) -> bool:
        with self.cond:
            return self.exhausted and not self.unanswered

    def raise_source_error(self) -> None:
        if self.source_error is not None:
            raise self.source_error

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()
        if self.call is not None and not self.finished():
            self.call.cancel()

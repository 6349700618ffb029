"""makegnn-match-pairs: hloc's `match_features` workflow against one or many makegnn servers.

    makegnn-match-pairs --features feats.h5 --pairs pairs.txt --matches matches.h5 \\
        --server matcher-0:50051 --server matcher-1:50051

Input: an hloc features file (HDF5, one group per image name holding `keypoints` (N, 2),
`descriptors` (D, N), `image_size` (2,) as width, height, optional `scores` (N,), optional
`sizes` and `orientations` (N,), SIFT geometry as `Client.match` takes it, sent when both are
present) and an hloc pairs file (two image names a line). Output: an hloc matches file: one group per pair, named as
hloc's `names_to_pair` names it (`name0/name1`, with "/" inside a name replaced by "-"), holding
`matches0` (N0,) (int16 as hloc writes it, int32 past 32767 keypoints; -1 unmatched) and
`matching_scores0` (N0,) float16. hloc's `find_pair` / `get_matches`, pixsfm and
`hloc.reconstruction` read it as they read hloc's own.

- Fan-out: every `--server` is a replica (a name that resolves to several addresses, such as a
  Kubernetes headless Service, is one replica per address). Each replica pulls pairs from one
  shared queue over its own `MatchStream`, so a faster replica takes more. Answers
  RESOURCE_EXHAUSTED / UNAVAILABLE are retried; a replica whose stream fails hands its unanswered
  pairs back to the queue, and is tried again later.
- Resumable: pairs already in the output file (either order) are skipped; results are written and
  the file closed every `--flush-every` pairs or `--flush-secs` seconds, so an interrupted run
  loses at most the pairs in flight. SIGINT / SIGTERM stop the run after writing what has arrived.
- `--shard I/N` keeps every N-th pair of the de-duplicated list starting at I, so N independent
  processes (a Kubernetes Indexed Job) split one pairs file; `makegnn-match-pairs merge OUT IN...`
  joins their outputs.
"""
from __future__ import annotations

import argparse
import collections
import ipaddress
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Set, Tuple

import grpc
import numpy as np

from ._proto import matcher_pb2 as pb
from .client import Client, MatchError, MatchResult, RetryPolicy, build_request

log = logging.getLogger("makegnn.match_pairs")

Pair = Tuple[str, str]

#: Codes after which a pair goes back to the shared queue instead of failing.
REQUEUE_CODES = frozenset({grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE})
#: Codes of a failed stream that no retry or other replica fixes: the run stops.
FATAL_CODES = frozenset(
    {grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED, grpc.StatusCode.UNIMPLEMENTED}
)


def _h5py():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit("makegnn-match-pairs needs h5py: pip install 'makegnn-client[hloc]'") from e
    return h5py


# ------------------------------------------------------------------------------ hloc's naming


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """The group name hloc gives the pair (hloc.utils.io.names_to_pair)."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's earlier, flat pair names (still read by its find_pair)."""
    return names_to_pair(name0, name1, separator="_")


def pair_in_file(fd, name0: str, name1: str) -> bool:
    """Whether the file holds matches of the pair, in either order or hloc's older naming."""
    for key in (
        names_to_pair(name0, name1),
        names_to_pair(name1, name0),
        names_to_pair_old(name0, name1),
        names_to_pair_old(name1, name0),
    ):
        if key in fd and "matches0" in fd[key]:
            return True
    return False


def read_pairs(path: str) -> List[Pair]:
    """An hloc pairs file: two image names per line (blank lines and '#' comments skipped)."""
    pairs = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 2:
                raise ValueError(f"{path}:{lineno}: expected two image names, got {len(parts)} fields")
            pairs.append((parts[0], parts[1]))
    return pairs


def unique_pairs(pairs: Iterable[Pair]) -> List[Pair]:
    """Drop repeats, treating (a, b) and (b, a) as one pair (as hloc does), keeping first order."""
    seen: Set[Pair] = set()
    out = []
    for a, b in pairs:
        if (a, b) in seen or (b, a) in seen:
            continue
        seen.add((a, b))
        out.append((a, b))
    return out


def parse_shard(text: str) -> Tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard wants I/N (for example 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text}: need 0 <= I < N")
    return i, n


def select_shard(pairs: Sequence[Pair], shard: Tuple[int, int]) -> List[Pair]:
    i, n = shard
    return list(pairs[i::n])


# ------------------------------------------------------------------------------- features


@dataclass
class ImageFeatures:
    keypoints: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, D), float16 or float32 as stored
    size: Tuple[float, float]  # (width, height)
    scores: Optional[np.ndarray]  # (N,) float32
    #: SIFT geometry, the `sizes` (diameter, px) and `orientations` (radians) datasets, when the
    #: file has both (N,) float32
    geometry: Optional[Tuple[np.ndarray, np.ndarray]] = None


class FeatureFile:
    """Reads images of an hloc features file, keeping the most recent `cache` in memory (a
    pairs list visits an image many times). Thread-safe."""

    def __init__(self, path: str, cache: int = 256):
        self._fd = _h5py().File(path, "r")
        self._path = path
        self._cache: "collections.OrderedDict[str, ImageFeatures]" = collections.OrderedDict()
        self._capacity = max(1, cache)
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._fd.close()

    def __contains__(self, name: str) -> bool:
        with self._lock:
            return name in self._fd

    def num_keypoints(self, name: str) -> Optional[int]:
        """Keypoints of an image from the dataset's shape, nothing read (None: no keypoints
        dataset; `get` reports that)."""
        with self._lock:
            g = self._fd[name]
            return int(g["keypoints"].shape[0]) if "keypoints" in g else None

    def get(self, name: str) -> ImageFeatures:
        with self._lock:
            hit = self._cache.get(name)
            if hit is not None:
                self._cache.move_to_end(name)
                return hit
            if name not in self._fd:
                raise KeyError(f"{self._path}: no image {name!r}")
            g = self._fd[name]
            for key in ("keypoints", "descriptors"):
                if key not in g:
                    raise ValueError(f"{self._path}: image {name!r} has no {key!r}")
            kpts = np.asarray(g["keypoints"][()], dtype=np.float32).reshape(-1, 2)
            desc = np.asarray(g["descriptors"][()])
            n = len(kpts)
            if desc.ndim != 2 or desc.shape[1] != n:
                raise ValueError(
                    f"{self._path}: image {name!r}: descriptors {desc.shape} are not (D, N) for {n} keypoints"
                )
            desc = np.ascontiguousarray(desc.T)
            if desc.dtype not in (np.float16, np.float32):
                desc = desc.astype(np.float32)
            if "image_size" in g:
                w, h = (float(x) for x in np.asarray(g["image_size"][()]).reshape(-1)[:2])
            else:
                raise ValueError(f"{self._path}: image {name!r} has no 'image_size' (width, height)")
            scores = np.asarray(g["scores"][()], dtype=np.float32).reshape(-1) if "scores" in g else None
            if scores is not None and len(scores) != n:
                scores = None
            geometry = None
            if "sizes" in g and "orientations" in g:
                z, o = (np.asarray(g[k][()], dtype=np.float32).reshape(-1) for k in ("sizes", "orientations"))
                if len(z) != n or len(o) != n:
                    raise ValueError(f"{self._path}: image {name!r}: sizes/orientations are not one per keypoint")
                geometry = (z, o)
            feat = ImageFeatures(kpts, desc, (w, h), scores, geometry)
            self._cache[name] = feat
            if len(self._cache) > self._capacity:
                self._cache.popitem(last=False)
            return feat


# ------------------------------------------------------------------------------- replicas


def resolve_servers(values: Sequence[str], resolve: bool = True) -> List[Tuple[str, Optional[str]]]:
    """(target, tls server name) per replica. A host name that resolves to several addresses
    (a headless Service) becomes one replica per address; IPs and single answers stay as given."""
    out: List[Tuple[str, Optional[str]]] = []
    for value in values:
        scheme = ""
        rest = value
        for s in ("https://", "http://", "grpcs://", "grpc://"):
            if rest.startswith(s):
                scheme, rest = s, rest[len(s) :]
        rest = rest.rstrip("/")
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"--server {value!r}: expected HOST:PORT")
        host = host.strip("[]")
        try:
            ipaddress.ip_address(host)
            is_ip = True
        except ValueError:
            is_ip = False
        if not resolve or is_ip:
            out.append((value, None))
            continue
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
        except socket.gaierror as e:
            raise ValueError(f"--server {value!r}: cannot resolve {host!r}: {e}") from None
        addrs = []
        for info in infos:
            ip = info[4][0]
            if ip not in addrs:
                addrs.append(ip)
        if len(addrs) <= 1:
            out.append((value, None))
            continue
        for ip in addrs:
            shown = f"[{ip}]" if ":" in ip else ip
            out.append((f"{scheme}{shown}:{port}", host))
    seen: Set[str] = set()
    unique = []
    for target, name in out:
        if target not in seen:
            seen.add(target)
            unique.append((target, name))
    return unique


@dataclass
class Outcome:
    """One pair's answer, as the writer sees it."""

    index: int
    result: Optional[MatchResult] = None
    error: Optional[MatchError] = None
    replica: str = ""


class WorkQueue:
    """The pairs still to compute, shared by the replicas. A pair taken by a replica is in that
    replica's flight until it is answered or handed back."""

    def __init__(self, indices: Iterable[int]):
        self._pending = collections.deque(indices)
        self._flight: Dict[str, Set[int]] = collections.defaultdict(set)
        self._cond = threading.Condition()
        self.stopped = False

    def take(self, replica: str) -> Optional[int]:
        with self._cond:
            if self.stopped or not self._pending:
                return None
            i = self._pending.popleft()
            self._flight[replica].add(i)
            return i

    def done(self, replica: str, index: int) -> None:
        with self._cond:
            self._flight[replica].discard(index)
            self._cond.notify_all()

    def give_back(self, replica: str, indices: Optional[Iterable[int]] = None) -> int:
        """Put pairs back at the front of the queue (all of the replica's flight by default)."""
        with self._cond:
            flight = self._flight[replica]
            back = sorted(flight if indices is None else set(indices) & flight)
            for i in reversed(back):
                self._pending.appendleft(i)
            flight.difference_update(back)
            self._cond.notify_all()
            return len(back)

    def wait_for_work(self, timeout: float) -> bool:
        """Block until pairs are pending (True), or until `timeout` passes or nothing is left
        anywhere (False)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self.stopped and not self._pending and any(self._flight.values()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            return bool(self._pending) and not self.stopped

    def finished(self) -> bool:
        with self._cond:
            return self.stopped or (not self._pending and not any(self._flight.values()))

    def stop(self) -> None:
        with self._cond:
            self.stopped = True
            self._cond.notify_all()


class Replica(threading.Thread):
    """Streams pairs from the WorkQueue to one server until the queue is empty."""

    def __init__(
        self,
        target: str,
        server_name: Optional[str],
        work: WorkQueue,
        request_of: Callable[[int], "pb.MatchRequest"],
        results: "queue.Queue[Outcome]",
        client_kwargs: dict,
        options: dict,
        window: Optional[int],
        down_backoff: Tuple[float, float] = (0.5, 15.0),
    ):
        super().__init__(name=f"replica {target}", daemon=True)
        self.target = target
        self.server_name = server_name
        self.work = work
        self.request_of = request_of
        self.results = results
        self.client_kwargs = dict(client_kwargs)
        if server_name:
            self.client_kwargs["server_name"] = server_name
        self.options = options
        self.window = window
        self.down_backoff = down_backoff
        self.up = True
        self.answered = 0
        self.failures = 0
        self._client: Optional[Client] = None

    def _requests(self) -> Iterator["pb.MatchRequest"]:
        while True:
            i = self.work.take(self.target)
            if i is None:
                return
            try:
                req = self.request_of(i)
            except (KeyError, ValueError, OSError) as e:
                self.work.done(self.target, i)
                self.results.put(Outcome(i, error=MatchError(grpc.StatusCode.INVALID_ARGUMENT, str(e), str(i)), replica=self.target))
                continue
            req.id = str(i)
            yield req

    def run(self) -> None:
        pause = self.down_backoff[0]
        while not self.work.finished():
            if not self.work.wait_for_work(timeout=1.0):
                continue
            try:
                if self._client is None:
                    self._client = Client(self.target, timeout=30.0, **self.client_kwargs)
                for _, r in self._client.match_many(
                    self._requests(), window=self.window, ordered=False, return_exceptions=True, **self.options
                ):
                    i = int(r.id)
                    if isinstance(r, MatchError) and r.code in REQUEUE_CODES:
                        self.work.give_back(self.target, [i])
                        continue
                    self.work.done(self.target, i)
                    self.answered += 1
                    self.results.put(
                        Outcome(i, result=r if isinstance(r, MatchResult) else None,
                                error=r if isinstance(r, MatchError) else None, replica=self.target)
                    )
                if not self.up:
                    log.info("replica %s is back", self.target)
                self.up = True
                pause = self.down_backoff[0]
            except (MatchError, grpc.RpcError, ValueError) as e:
                back = self.work.give_back(self.target)
                if isinstance(e, MatchError) and e.code in FATAL_CODES:
                    self.results.put(Outcome(-1, error=e, replica=self.target))
                    return
                self.failures += 1
                if self.up:
                    log.warning("replica %s failed (%s); %d pairs handed back, retrying in %.1fs", self.target, e, back, pause)
                self.up = False
                if self._client is not None:
                    self._client.close()
                    self._client = None
                stop_at = time.monotonic() + pause
                while time.monotonic() < stop_at and not self.work.finished():
                    time.sleep(0.05)
                pause = min(self.down_backoff[1], pause * 2)
        self.work.give_back(self.target)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()


# ------------------------------------------------------------------------------ progress


class Progress:
    """A one-line progress bar on a terminal, a log line every `every` seconds otherwise."""

    def __init__(self, total: int, stream=sys.stderr, every: float = 10.0, enabled: bool = True):
        self.total = total
        self.done = 0
        self.failed = 0
        self.start = time.monotonic()
        self.stream = stream
        self.tty = enabled and hasattr(stream, "isatty") and stream.isatty()
        self.enabled = enabled
        self.every = every
        self._last = 0.0

    def line(self, replicas_up: int, replicas: int) -> str:
        el = max(1e-9, time.monotonic() - self.start)
        rate = self.done / el
        left = self.total - self.done - self.failed
        eta = left / rate if rate > 0 else float("inf")
        eta_s = "?" if eta == float("inf") else _hms(eta)
        pct = 100.0 * (self.done + self.failed) / max(1, self.total)
        fail = f", {self.failed} failed" if self.failed else ""
        return (f"{self.done + self.failed}/{self.total} pairs ({pct:.1f}%{fail}) {rate:.1f} pairs/s "
                f"ETA {eta_s} replicas {replicas_up}/{replicas} up")

    def update(self, replicas_up: int, replicas: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty:
            if force or now - self._last >= 0.2:
                self.stream.write("\r" + self.line(replicas_up, replicas) + "\x1b[K")
                self.stream.flush()
                self._last = now
        elif force or now - self._last >= self.every:
            log.info("%s", self.line(replicas_up, replicas))
            self._last = now

    def finish(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


# ------------------------------------------------------------------------------- writing


def write_matches(fd, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
    """One pair's group, as hloc's match_features writer makes it."""
    key = names_to_pair(name0, name1)
    if key in fd:
        del fd[key]
    grp = fd.create_group(key)
    m = np.asarray(matches0)
    dtype = np.int16 if (len(m) == 0 or int(m.max()) < np.iinfo(np.int16).max) else np.int32
    grp.create_dataset("matches0", data=m.astype(dtype))
    grp.create_dataset("matching_scores0", data=np.asarray(scores0).astype(np.float16))


@dataclass
class Summary:
    pairs: int = 0  # in this shard after de-duplication
    skipped: int = 0  # already in the output file
    computed: int = 0
    failed: List[Tuple[str, str, str]] = field(default_factory=list)  # (name0, name1, reason)
    interrupted: bool = False
    seconds: float = 0.0
    per_replica: Dict[str, int] = field(default_factory=dict)


def match_pairs(
    features: str,
    pairs: Sequence[Pair],
    matches: str,
    servers: Sequence[str],
    *,
    options: Optional[dict] = None,
    client_kwargs: Optional[dict] = None,
    window: Optional[int] = None,
    flush_every: int = 64,
    flush_secs: float = 5.0,
    resolve: bool = True,
    stall_timeout: float = 300.0,
    progress: bool = True,
    stop: Optional[threading.Event] = None,
    on_written: Optional[Callable[[int], None]] = None,
) -> Summary:
    """Match `pairs` (already de-duplicated and sharded) of `features` into `matches` through
    `servers`. `stop` (set it, or SIGINT/SIGTERM in the CLI) ends the run after writing what has
    arrived; `on_written(n)` is called after each flush with the pairs written so far."""
    h5py = _h5py()
    options = {k: v for k, v in (options or {}).items() if v is not None}
    stop = stop or threading.Event()
    summary = Summary(pairs=len(pairs))
    t0 = time.monotonic()

    todo: List[int] = []
    if os.path.exists(matches):
        try:
            with h5py.File(matches, "r") as fd:
                for i, (a, b) in enumerate(pairs):
                    if pair_in_file(fd, a, b):
                        summary.skipped += 1
                    else:
                        todo.append(i)
        except OSError as e:
            raise SystemExit(f"{matches}: exists but is not a readable HDF5 file ({e}); move it away to start over")
    else:
        todo = list(range(len(pairs)))
        os.makedirs(os.path.dirname(os.path.abspath(matches)), exist_ok=True)
        with h5py.File(matches, "a"):
            pass
    if summary.skipped:
        log.info("%d of %d pairs already in %s", summary.skipped, len(pairs), matches)
    if not todo:
        summary.seconds = time.monotonic() - t0
        return summary

    feats = FeatureFile(features)
    try:
        names = {n for p in pairs for n in p}
        missing = sorted(n for n in names if n not in feats)
        if missing:
            raise SystemExit(f"{features}: {len(missing)} images of the pairs are missing, e.g. {missing[:3]}")
        f16 = bool((client_kwargs or {}).get("f16", False))

        def request_of(i: int) -> "pb.MatchRequest":
            a, b = pairs[i]
            fa, fb = feats.get(a), feats.get(b)
            geometry = {}
            if fa.geometry is not None and fb.geometry is not None:
                geometry = dict(sizes0=fa.geometry[0], orientations0=fa.geometry[1],
                                sizes1=fb.geometry[0], orientations1=fb.geometry[1])
            return build_request(
                fa.keypoints, fa.descriptors, fa.size, fb.keypoints, fb.descriptors, fb.size,
                id=str(i), keypoint_scores0=fa.scores, keypoint_scores1=fb.scores, f16=f16, **geometry,
            )

        # Pairs with an image without keypoints have no matches; hloc still writes them.
        empty: List[int] = []
        work_list: List[int] = []
        counts = {n: feats.num_keypoints(n) for n in names}
        for i in todo:
            a, b = pairs[i]
            (empty if 0 in (counts[a], counts[b]) else work_list).append(i)

        targets = resolve_servers(servers, resolve=resolve)
        if not targets:
            raise SystemExit("no --server given")
        log.info("%d pairs to match on %d replicas: %s", len(todo), len(targets), ", ".join(t for t, _ in targets))
        results: "queue.Queue[Outcome]" = queue.Queue()
        for i in empty:
            n0 = counts[pairs[i][0]]
            results.put(Outcome(i, result=MatchResult("", np.full(n0, -1, np.int32), np.zeros(0, np.int32),
                                                      np.zeros(n0, np.float32), np.zeros(0, np.float32),
                                                      np.zeros(n0, np.float32), np.zeros(0, np.float32))))
        work = WorkQueue(work_list)
        kwargs = {k: v for k, v in (client_kwargs or {}).items()}
        kwargs.setdefault("retry", RetryPolicy(max_attempts=4, max_backoff=1.0))
        replicas = [Replica(t, name, work, request_of, results, kwargs, options, window) for t, name in targets]
        for r in replicas:
            r.start()

        bar = Progress(len(todo), enabled=progress)
        batch: List[Outcome] = []
        last_flush = time.monotonic()
        last_answer = time.monotonic()
        expected = len(todo)
        received = 0

        def flush() -> None:
            nonlocal last_flush
            if batch:
                for attempt in range(100):  # a reader holding HDF5's file lock blocks us briefly
                    try:
                        fd = h5py.File(matches, "a")
                        break
                    except OSError:
                        if attempt == 99:
                            raise
                        time.sleep(0.1)
                with fd:
                    for o in batch:
                        a, b = pairs[o.index]
                        assert o.result is not None
                        write_matches(fd, a, b, o.result.matches0, o.result.scores0)
                summary.computed += len(batch)
                batch.clear()
                if on_written is not None:
                    on_written(summary.computed)
            last_flush = time.monotonic()

        try:
            while received < expected and not stop.is_set():
                try:
                    o = results.get(timeout=0.2)
                except queue.Empty:
                    o = None
                if o is not None and o.index < 0:
                    assert o.error is not None
                    raise SystemExit(f"{o.replica}: {o.error.code.name}: {o.error.details}")
                if o is not None:
                    received += 1
                    last_answer = time.monotonic()
                    if o.error is not None:
                        a, b = pairs[o.index]
                        summary.failed.append((a, b, f"{o.error.code.name}: {o.error.details}"))
                        log.error("pair %s %s failed: %s: %s", a, b, o.error.code.name, o.error.details)
                        bar.failed += 1
                    else:
                        batch.append(o)
                        bar.done += 1
                        if o.replica:
                            summary.per_replica[o.replica] = summary.per_replica.get(o.replica, 0) + 1
                if len(batch) >= flush_every or (batch and time.monotonic() - last_flush >= flush_secs):
                    flush()
                up = sum(r.up for r in replicas)
                bar.update(up, len(replicas))
                if time.monotonic() - last_answer > stall_timeout:
                    log.error("no answer for %.0fs from any replica (%d of %d up); stopping", stall_timeout, up, len(replicas))
                    summary.interrupted = True
                    break
            if stop.is_set():
                summary.interrupted = True
        finally:
            work.stop()
            flush()
            bar.update(sum(r.up for r in replicas), len(replicas), force=True)
            bar.finish()
            for r in replicas:
                r.close()
    finally:
        feats.close()
    summary.seconds = time.monotonic() - t0
    return summary


# -------------------------------------------------------------------------------- merging


def iter_pair_groups(fd) -> Iterator[Tuple[str, object]]:
    """(key, group) of every pair group of an hloc matches file (both naming schemes)."""
    for k0, g0 in fd.items():
        if not hasattr(g0, "keys"):
            continue
        if "matches0" in g0:  # the older, flat naming
            yield k0, g0
            continue
        for k1, g1 in g0.items():
            if hasattr(g1, "keys") and "matches0" in g1:
                yield f"{k0}/{k1}", g1


def merge(out: str, inputs: Sequence[str]) -> Tuple[int, int]:
    """Copy every pair of `inputs` into `out` (created or appended); a pair already there (in
    either order) is kept. Returns (copied, already present)."""
    h5py = _h5py()
    copied = dup = 0
    with h5py.File(out, "a") as dst:
        for path in inputs:
            with h5py.File(path, "r") as src:
                for key, grp in iter_pair_groups(src):
                    parts = key.split("/")
                    rev = "/".join(reversed(parts)) if len(parts) == 2 else None
                    if (key in dst and "matches0" in dst[key]) or (rev and rev in dst and "matches0" in dst[rev]):
                        dup += 1
                        continue
                    if key in dst:
                        del dst[key]
                    parent = dst.require_group(parts[0]) if len(parts) == 2 else dst
                    src.copy(grp, parent, name=parts[-1])
                    copied += 1
    return copied, dup


# ---------------------------------------------------------------------------------- CLI


def _match_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="makegnn-match-pairs",
        description="Match an hloc pairs list through makegnn servers into an hloc matches file "
        "(`makegnn-match-pairs merge OUT IN...` joins shard outputs).",
    )
    ap.add_argument("--features", required=True, help="hloc features file (HDF5)")
    ap.add_argument("--pairs", required=True, help="hloc pairs file: two image names a line")
    ap.add_argument("--matches", required=True, help="hloc matches file to write (appended; resumable)")
    ap.add_argument("--server", action="append", required=True, metavar="HOST:PORT",
                    help="a replica (repeatable); a name resolving to several addresses is one replica each")
    ap.add_argument("--no-resolve", action="store_true", help="use each --server as given (one replica each)")
    ap.add_argument("--shard", type=parse_shard, default=(0, 1), metavar="I/N", help="this process's share of the pairs")
    ap.add_argument("--threshold", type=float, help="match threshold (default: the model's)")
    ap.add_argument("--sinkhorn-iterations", type=int, help="Sinkhorn iterations (default: the model's)")
    ap.add_argument("--f16", action="store_true", help="send descriptors as float16 (half the bytes)")
    ap.add_argument("--window", type=int, help="requests in flight per replica (default: twice the server's stream window)")
    ap.add_argument("--flush-every", type=int, default=64, help="write and close the file every N pairs")
    ap.add_argument("--flush-secs", type=float, default=5.0, help="... or every S seconds")
    ap.add_argument("--stall-timeout", type=float, default=300.0, help="give up after S seconds without an answer")
    ap.add_argument("--token", default=os.environ.get("MAKEGNN_TOKEN"), help="bearer token (default: $MAKEGNN_TOKEN)")
    ap.add_argument("--tls", action="store_true", help="TLS to the servers")
    ap.add_argument("--root-certificates", help="PEM file of the CA to trust")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar or progress log lines")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _merge_main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="makegnn-match-pairs merge", description="Join hloc matches files into one.")
    ap.add_argument("out")
    ap.add_argument("inputs", nargs="+")
    args = ap.parse_args(argv)
    copied, dup = merge(args.out, args.inputs)
    print(f"{args.out}: {copied} pairs copied, {dup} already present", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    if argv and argv[0] == "merge":
        return _merge_main(argv[1:])
    args = _match_parser().parse_args(argv)
    if args.verbose:
        log.setLevel(logging.DEBUG)
    try:
        all_pairs = unique_pairs(read_pairs(args.pairs))
    except (OSError, ValueError) as e:
        print(f"makegnn-match-pairs: {e}", file=sys.stderr)
        return 2
    pairs = select_shard(all_pairs, args.shard)
    if args.shard[1] > 1:
        log.info("shard %d/%d: %d of %d pairs", args.shard[0], args.shard[1], len(pairs), len(all_pairs))
    stop = threading.Event()

    def on_signal(signum, _frame):
        if stop.is_set():
            raise KeyboardInterrupt
        log.warning("%s: writing what has arrived and stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    client_kwargs = {"f16": args.f16, "token": args.token}
    if args.tls or args.root_certificates:
        client_kwargs["tls"] = True
        if args.root_certificates:
            client_kwargs["root_certificates"] = args.root_certificates
    try:
        summary = match_pairs(
            args.features, pairs, args.matches, args.server,
            options={"threshold": args.threshold, "sinkhorn_iterations": args.sinkhorn_iterations},
            client_kwargs=client_kwargs, window=args.window, flush_every=args.flush_every,
            flush_secs=args.flush_secs, resolve=not args.no_resolve, stall_timeout=args.stall_timeout,
            progress=not args.no_progress, stop=stop,
        )
    except ValueError as e:
        print(f"makegnn-match-pairs: {e}", file=sys.stderr)
        return 2
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    rate = summary.computed / summary.seconds if summary.seconds > 0 else 0.0
    spread = ", ".join(f"{k}: {v}" for k, v in sorted(summary.per_replica.items()))
    log.info(
        "%s: %d pairs written (%.1f pairs/s%s), %d already there, %d failed, of %d",
        args.matches, summary.computed, rate, f"; {spread}" if spread else "", summary.skipped,
        len(summary.failed), summary.pairs,
    )
    if summary.interrupted:
        log.warning("interrupted: rerun the same command to match the %d pairs left",
                    summary.pairs - summary.skipped - summary.computed - len(summary.failed))
        return 130
    return 1 if summary.failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Start real `makegnn serve` processes for the tests (the tiny fixture model, D = 32).

The binary: $MAKEGNN_BIN, else <repo>/target/release/makegnn (cargo build --release --bin makegnn).
"""
import os
import pathlib
import socket
import subprocess
import time

import numpy as np
import pytest

from makegnn_client import Client

REPO = pathlib.Path(__file__).resolve().parents[3]
BIN = pathlib.Path(os.environ.get("MAKEGNN_BIN", REPO / "target" / "release" / "makegnn"))
TINY = REPO / "tests" / "fixtures" / "tiny_makegnn.safetensors"
DIM = 32


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, *flags, weights=TINY):
        if not BIN.exists():
            pytest.fail(f"{BIN} missing: run `cargo build --release --bin makegnn` or set MAKEGNN_BIN")
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        cmd = [str(BIN), "serve", "--weights", str(weights), "--addr", self.address, "--metrics-addr", "off",
               "--warmup-keypoints", "16", "--log", "warn", *flags]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            with Client(self.address) as c:
                c.wait_for_ready(timeout=30)
        except Exception:
            self.stop()
            raise

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="session")
def server():
    s = Server("--workers", "1", "--threads-per-worker", "1")
    yield s
    s.stop()


@pytest.fixture(scope="session")
def tight_server():
    """One worker and room for one queued request: concurrent calls get RESOURCE_EXHAUSTED."""
    s = Server("--workers", "1", "--threads-per-worker", "1", "--max-queued-requests", "1", "--stream-window", "4")
    yield s
    s.stop()


@pytest.fixture
def client(server):
    with Client(server.address, timeout=20) as c:
        yield c


def synthetic_pair(n=64, extra=16, dim=DIM, seed=0, size=(640.0, 480.0)):
    """Image 1 = image 0 shifted by (+12, +7) with slightly perturbed descriptors, plus distractors
    (as examples/match_pair.rs): keypoint i of image 0 should match keypoint i of image 1."""
    rng = np.random.default_rng(seed)
    w, h = size
    k0 = (rng.random((n, 2)) * [w - 20, h - 20]).astype(np.float32)
    d0 = rng.random((n, dim)).astype(np.float32) - 0.5
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    k1 = np.concatenate([k0 + [12, 7], rng.random((extra, 2)) * [w, h]]).astype(np.float32)
    d1 = np.concatenate([d0 + 0.05 * (rng.random((n, dim)) - 0.5), rng.random((extra, dim)) - 0.5]).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    return k0, d0, size, k1, d1, size

"""Metadata, TLS and the retry policy against a scripted in-process gRPC server (the real server
has no TLS or auth yet; these check what the client sends and how it reacts to each code)."""
import shutil
import subprocess
from concurrent import futures

import grpc
import pytest

from conftest import synthetic_pair
from makegnn_client import Client, MatchError, RetryPolicy, UnavailableError, pb


class Scripted:
    """Match answers the codes in `script` in turn, then OK; records each call's metadata."""

    def __init__(self, script=()):
        self.script = list(script)
        self.metadata = []

    def match(self, request, context):
        self.metadata.append(dict(context.invocation_metadata()))
        if self.script:
            code = self.script.pop(0)
            context.abort(code, f"scripted {code.name}")
        return pb.MatchResponse(id=request.id, matches0=[-1] * (len(request.image0.keypoints) // 2))


def start(handler, credentials=None):
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    rpc = grpc.unary_unary_rpc_method_handler(
        handler.match,
        request_deserializer=pb.MatchRequest.FromString,
        response_serializer=pb.MatchResponse.SerializeToString,
    )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("makegnn.v1.Matcher", {"Match": rpc}),))
    if credentials is None:
        port = server.add_insecure_port("127.0.0.1:0")
    else:
        port = server.add_secure_port("127.0.0.1:0", credentials)
    server.start()
    return server, port


FAST = RetryPolicy(max_attempts=4, initial_backoff=0.01, max_backoff=0.02)


def test_bearer_token_and_metadata_sent():
    h = Scripted()
    server, port = start(h)
    try:
        with Client(f"127.0.0.1:{port}", token="s3cret", metadata=[("x-team", "mapping")]) as c:
            c.match(*synthetic_pair(n=4))
        assert h.metadata[0]["authorization"] == "Bearer s3cret"
        assert h.metadata[0]["x-team"] == "mapping"
        with Client(f"127.0.0.1:{port}") as c:
            c.match(*synthetic_pair(n=4))
        assert "authorization" not in h.metadata[1]
    finally:
        server.stop(None)


@pytest.mark.parametrize("code", [grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE])
def test_retries_transient_codes(code):
    h = Scripted([code, code])
    server, port = start(h)
    try:
        with Client(f"127.0.0.1:{port}", retry=FAST) as c:
            r = c.match(*synthetic_pair(n=4))
        assert r.attempts == 3 and len(h.metadata) == 3
    finally:
        server.stop(None)


@pytest.mark.parametrize("code", [grpc.StatusCode.INTERNAL, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNKNOWN])
def test_other_codes_are_not_retried(code):
    h = Scripted([code])
    server, port = start(h)
    try:
        with Client(f"127.0.0.1:{port}", retry=FAST) as c:
            with pytest.raises(MatchError) as e:
                c.match(*synthetic_pair(n=4))
        assert e.value.code == code and e.value.attempts == 1 and len(h.metadata) == 1
    finally:
        server.stop(None)


def test_retries_run_out():
    h = Scripted([grpc.StatusCode.UNAVAILABLE] * 10)
    server, port = start(h)
    try:
        with Client(f"127.0.0.1:{port}", retry=FAST) as c:
            with pytest.raises(UnavailableError) as e:
                c.match(*synthetic_pair(n=4))
        assert e.value.attempts == 4 and len(h.metadata) == 4
    finally:
        server.stop(None)


def test_backoff_is_exponential_and_capped():
    p = RetryPolicy(initial_backoff=0.1, multiplier=2.0, max_backoff=0.5, jitter=0.0)
    assert [p.backoff(n) for n in range(1, 6)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    j = RetryPolicy(initial_backoff=0.1, jitter=0.2)
    assert all(0.08 <= j.backoff(1) <= 0.12 for _ in range(50))


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(d / "key.pem"), "-out", str(d / "cert.pem")],
        check=True, capture_output=True,
    )
    return d / "key.pem", d / "cert.pem"


def test_tls_with_root_certificates(certs):
    key, cert = certs
    h = Scripted()
    server, port = start(h, grpc.ssl_server_credentials([(key.read_bytes(), cert.read_bytes())]))
    try:
        with Client(f"localhost:{port}", root_certificates=cert, token="t") as c:
            assert c.tls
            c.match(*synthetic_pair(n=4))
        assert h.metadata[0]["authorization"] == "Bearer t"
        with Client(f"localhost:{port}", timeout=2, retry=RetryPolicy(max_attempts=1)) as plain:
            with pytest.raises(MatchError):  # plaintext against a TLS port fails
                plain.match(*synthetic_pair(n=4))
    finally:
        server.stop(None)


def test_mutual_tls_client_certificate(certs):
    key, cert = certs
    creds = grpc.ssl_server_credentials(
        [(key.read_bytes(), cert.read_bytes())], root_certificates=cert.read_bytes(), require_client_auth=True
    )
    h = Scripted()
    server, port = start(h, creds)
    try:
        with Client(f"https://localhost:{port}", root_certificates=cert, private_key=key, certificate_chain=cert) as c:
            c.match(*synthetic_pair(n=4))
        assert len(h.metadata) == 1
        with Client(f"https://localhost:{port}", root_certificates=cert, timeout=2, retry=RetryPolicy(max_attempts=1)) as c:
            with pytest.raises(MatchError):  # no client certificate: refused
                c.match(*synthetic_pair(n=4))
    finally:
        server.stop(None)
    with pytest.raises(ValueError, match="both private_key and certificate_chain"):
        Client("localhost:1", private_key=key)


class ScriptedStream:
    """MatchStream: the first stream breaks with UNAVAILABLE after `break_after` answers; the
    first attempt of every request whose id is in `busy` is answered RESOURCE_EXHAUSTED in-stream."""

    def __init__(self, break_after=3, busy=()):
        self.break_after = break_after
        self.busy = set(busy)
        self.streams = 0
        self.seen = []

    def stream(self, requests, context):
        self.streams += 1
        first = self.streams == 1
        for i, req in enumerate(requests):
            self.seen.append(req.id)
            if first and i == self.break_after:
                context.abort(grpc.StatusCode.UNAVAILABLE, "draining")
            if req.id in self.busy:
                self.busy.discard(req.id)
                yield pb.MatchStreamResponse(id=req.id, error=pb.Error(code=grpc.StatusCode.RESOURCE_EXHAUSTED.value[0], message="queue full"))
                continue
            n = len(req.image0.keypoints) // 2
            yield pb.MatchStreamResponse(id=req.id, response=pb.MatchResponse(id=req.id, matches0=[-1] * n))


def test_stream_reopens_after_unavailable_and_retries_in_stream_errors():
    h = ScriptedStream(break_after=3, busy={"5", "9"})
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    rpc = grpc.stream_stream_rpc_method_handler(
        h.stream, request_deserializer=pb.MatchRequest.FromString, response_serializer=pb.MatchStreamResponse.SerializeToString
    )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("makegnn.v1.Matcher", {"MatchStream": rpc}),))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with Client(f"127.0.0.1:{port}", retry=FAST) as c:
            out = list(c.match_many((synthetic_pair(n=4 + i, seed=i) for i in range(12)), window=2))
        assert [i for i, _ in out] == list(range(12))
        assert all(len(r.matches0) == 4 + i for i, r in out)
        assert h.streams == 2
        assert dict(out)[5].attempts == 2 and dict(out)[9].attempts == 2
        with Client(f"127.0.0.1:{port}", retry=RetryPolicy(max_attempts=1)) as c:
            h.streams = 0
            with pytest.raises(UnavailableError, match="MatchStream"):
                list(c.match_many((synthetic_pair(n=4, seed=i) for i in range(12)), window=2))
    finally:
        server.stop(None)

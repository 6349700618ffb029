"""The Python client against the real Rust server with TLS, mutual TLS and a bearer token
(`makegnn serve --tls-cert/--tls-key/--tls-client-ca/--auth-token-file`)."""
import shutil
import subprocess

import grpc
import numpy as np
import pytest
from conftest import BIN, TINY, free_port, synthetic_pair

from makegnn_client import Client, MatchError
from makegnn_client.client import NO_RETRY


def openssl(*args):
    subprocess.run(["openssl", *args], check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a server certificate for localhost signed by it, and a client certificate."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("pki")
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=test CA",
            "-keyout", str(d / "ca.key"), "-out", str(d / "ca.pem"))
    for name, cn in [("server", "localhost"), ("client", "mapping-job")]:
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={cn}",
                "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"))
        ext = d / f"{name}.ext"
        ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n" if name == "server"
                       else "extendedKeyUsage=clientAuth\n")
        openssl("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / "ca.pem"), "-CAkey",
                str(d / "ca.key"), "-CAcreateserial", "-days", "1", "-extfile", str(ext),
                "-out", str(d / f"{name}.pem"))
    (d / "token").write_text("s3cret-token\n")
    return d


class SecureServer:
    def __init__(self, pki, mutual):
        self.port = free_port()
        flags = ["--tls-cert", str(pki / "server.pem"), "--tls-key", str(pki / "server.key"),
                 "--auth-token-file", str(pki / "token")]
        if mutual:
            flags += ["--tls-client-ca", str(pki / "ca.pem")]
        self.proc = subprocess.Popen(
            [str(BIN), "serve", "--weights", str(TINY), "--addr", f"127.0.0.1:{self.port}",
             "--metrics-addr", "off", "--warmup-keypoints", "16", "--log", "warn", *flags],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.uri = f"https://localhost:{self.port}"
        self.pki = pki
        self.mutual = mutual
        try:
            with self.client() as c:
                c.wait_for_ready(timeout=30)
        except Exception:
            self.stop()
            raise

    def client(self, **kw):
        opts = dict(root_certificates=self.pki / "ca.pem", token="s3cret-token", timeout=20)
        if self.mutual:
            opts.update(private_key=self.pki / "client.key", certificate_chain=self.pki / "client.pem")
        opts.update(kw)
        return Client(self.uri, **opts)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


@pytest.mark.parametrize("mutual", [False, True])
def test_tls_and_token_against_the_real_server(pki, mutual):
    s = SecureServer(pki, mutual)
    try:
        pair = synthetic_pair(n=48)
        with s.client() as c:
            r = c.match(*pair)
            assert (np.asarray(r.matches0)[:48] == np.arange(48)).mean() > 0.8
        with s.client(token=None, retry=NO_RETRY) as c:
            with pytest.raises(MatchError) as e:
                c.match(*pair)
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        with s.client(token="wrong", retry=NO_RETRY) as c:
            with pytest.raises(MatchError) as e:
                c.match(*pair)
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        if mutual:
            with s.client(private_key=None, certificate_chain=None, retry=NO_RETRY, timeout=5) as c:
                with pytest.raises(MatchError):  # no client certificate: refused at the handshake
                    c.match(*pair)
        with Client(f"127.0.0.1:{s.port}", token="s3cret-token", retry=NO_RETRY, timeout=5) as c:
            with pytest.raises(MatchError):  # plaintext against the TLS port
                c.match(*pair)
    finally:
        s.stop()

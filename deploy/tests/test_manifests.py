"""Cross-checks between deploy/ and the makegnn binary.

The ports, health service names, environment variables, metric names and timeouts named in the
Dockerfile, the rendered kustomizations, compose.yaml, Envoy's and Prometheus' configs must be
the ones the binary serves and accepts. Sources of truth: `makegnn serve --help` (when a built
binary is found: $MAKEGNN_BIN, else the newest of target/{release,debug}/makegnn) and the
constants in src/service/ and src/main.rs. With a binary and grpcio, `test_live_*` also starts
the server with the Deployment's environment and asks it for every probed health service and
every metric the autoscaling rules use.

Run by deploy/validate.sh; alone: `python -m pytest deploy/tests`.
Set MAKEGNN_DEPLOY_REQUIRE_BIN=1 (CI) to fail instead of skipping when no binary is found.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
sys.path.insert(0, str(DEPLOY / "tools"))
import render  # noqa: E402

KUSTOMIZATIONS = ["base", "overlays/example", "overlays/example-queue-time"]
DURATION_VARS = {"MAKEGNN_DRAIN_TIMEOUT", "MAKEGNN_MAX_QUEUE_DELAY", "MAKEGNN_MAX_CONNECTION_AGE"}


# ---------------------------------------------------------------- sources of truth


def _src(rel: str) -> str:
    return (ROOT / rel).read_text()


def find_binary() -> Path | None:
    if os.environ.get("MAKEGNN_BIN"):
        p = Path(os.environ["MAKEGNN_BIN"])
        return p if p.is_file() else None
    found = [ROOT / "target" / p / "makegnn" for p in ("release", "debug")]
    found = [p for p in found if p.is_file() and os.access(p, os.X_OK)]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


BIN = find_binary()


def need_binary() -> Path:
    if BIN is None:
        if os.environ.get("MAKEGNN_DEPLOY_REQUIRE_BIN") == "1":
            pytest.fail("no makegnn binary (build it, or set MAKEGNN_BIN)")
        pytest.skip("no makegnn binary built (set MAKEGNN_BIN or build target/debug/makegnn)")
    return BIN


def source_env_vars() -> dict[str, str]:
    """MAKEGNN_* variable -> long flag, from the clap attributes in src/main.rs."""
    text = _src("src/main.rs")
    out = {}
    for m in re.finditer(r'#\[arg\(([^\]]*?)env\s*=\s*"(MAKEGNN_[A-Z_]+)"[^\]]*\)\]\s*(\w+)\s*:', text, re.S):
        out[m.group(2)] = "--" + m.group(3).replace("_", "-")
    return out


def help_env_vars() -> dict[str, str]:
    """MAKEGNN_* variable -> long flag, from `makegnn serve --help`."""
    text = subprocess.run([str(need_binary()), "serve", "--help"], capture_output=True, text=True, check=True).stdout
    out, flag = {}, None
    for line in text.splitlines():
        m = re.match(r"\s+(?:-\w, )?(--[a-z0-9-]+)", line)
        if m:
            flag = m.group(1)
        for env in re.findall(r"\[env: (MAKEGNN_[A-Z_]+)=", line):
            out[env] = flag
    return out


def accepted_env() -> dict[str, str]:
    return help_env_vars() if BIN is not None else source_env_vars()


def health_services() -> set[str]:
    text = _src("src/service/server.rs")
    name = re.search(r'pub const SERVICE_NAME: &str = "([^"]+)";', text).group(1)
    services = set()
    for arg in re.findall(r"set_service_status\(\s*([^,]+),", text):
        arg = arg.strip()
        services.add(name if arg == "SERVICE_NAME" else json.loads(arg))
    assert name in services, "the server no longer reports SERVICE_NAME"
    return services


def matcher_service() -> str:
    return re.search(r'pub const SERVICE_NAME: &str = "([^"]+)";', _src("src/service/server.rs")).group(1)


def metric_names() -> tuple[set[str], set[str]]:
    """(all metric names, histogram names) from src/service/metrics.rs."""
    text = _src("src/service/metrics.rs")
    consts = dict(re.findall(r'pub const (\w+): &str = "(makegnn_\w+)";', text))
    hist_block = re.search(r"for \(name, buckets\) in \[(.*?)\]", text, re.S).group(1)
    hist = {consts[c] for c in re.findall(r"\((\w+),\s*\w+_BUCKETS\)", hist_block)}
    assert hist, "no histograms found in metrics.rs"
    series = set(consts.values())
    for h in hist:
        series |= {h + s for s in ("_bucket", "_sum", "_count")}
    return series, hist


def default_drain_seconds() -> float:
    m = re.search(r'env = "MAKEGNN_DRAIN_TIMEOUT", default_value = "([^"]+)"', _src("src/main.rs"))
    return parse_duration(m.group(1))


def parse_duration(s: str) -> float:
    """The grammar of main.rs::parse_duration."""
    m = re.fullmatch(r"\s*([0-9.]+)\s*(us|µs|ms|s|m|min)?\s*", s)
    if not m:
        raise ValueError(f"`{s}` is not a makegnn duration")
    v = float(m.group(1))
    return v * {"us": 1e-6, "µs": 1e-6, None: 1e-3, "ms": 1e-3, "s": 1, "m": 60, "min": 60}[m.group(2)]


def k8s_duration(s: str) -> float:
    total, rest = 0.0, s
    for num, unit in re.findall(r"([0-9.]+)(ms|s|m|h)", s):
        total += float(num) * {"ms": 1e-3, "s": 1, "m": 60, "h": 3600}[unit]
        rest = rest.replace(num + unit, "", 1)
    assert rest == "", f"bad duration {s}"
    return total


# ---------------------------------------------------------------- what deploy/ says


RENDERED = {k: render.render(DEPLOY / "k8s" / k) for k in KUSTOMIZATIONS}


def objects(kind: str):
    for k, objs in RENDERED.items():
        for o in objs:
            if o["kind"] == kind:
                yield k, o


def containers():
    for k, d in objects("Deployment"):
        for c in d["spec"]["template"]["spec"]["containers"]:
            yield k, d, c


def env_of(c: dict) -> dict[str, dict]:
    return {e["name"]: e for e in c.get("env", [])}


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def envoy() -> dict:
    return yaml.safe_load((DEPLOY / "envoy" / "envoy.yaml").read_text())


def prometheus() -> dict:
    return yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())


def dockerfile_env() -> dict[str, str]:
    text = (DEPLOY / "Dockerfile").read_text().replace("\\\n", " ")
    out = {}
    for line in text.splitlines():
        if line.startswith("ENV "):
            for k, v in re.findall(r"(\w+)=(\S+)", line[4:]):
                out[k] = v
    return out


def port_of(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1])


def host_of(addr: str) -> str:
    return addr.rsplit(":", 1)[0]


def all_env_uses():
    """(where, name, value or None) for every MAKEGNN_* variable deploy/ sets."""
    for k, d, c in containers():
        for name, e in env_of(c).items():
            yield f"{k}: Deployment/{d['metadata']['name']}", name, e.get("value")
    for svc, spec in compose()["services"].items():
        for name, v in (spec.get("environment") or {}).items():
            yield f"compose.yaml: {svc}", name, str(v)
    for name, v in dockerfile_env().items():
        yield "Dockerfile", name, v


# ---------------------------------------------------------------- tests


def test_binary_matches_source():
    """The binary found is built from this source (same variables and flags)."""
    need_binary()
    assert help_env_vars() == source_env_vars()


def test_env_vars_are_accepted():
    """clap ignores variables it does not know: a misspelt one would silently do nothing."""
    accepted = accepted_env()
    for where, name, _ in all_env_uses():
        if name.startswith("MAKEGNN_"):
            assert name in accepted, f"{where}: {name} is not a variable `makegnn serve` reads"
    assert DURATION_VARS <= set(accepted)


def test_env_values_parse():
    flags = accepted_env()
    for where, name, value in all_env_uses():
        if value is None or not name.startswith("MAKEGNN_") or value.startswith("${"):
            continue
        if name.endswith("_ADDR"):
            assert re.fullmatch(r"[0-9.]+:\d+", value), f"{where}: {name}={value}"
        elif name in DURATION_VARS:
            parse_duration(value)
        elif name in ("MAKEGNN_WEIGHTS", "MAKEGNN_LOG"):
            assert value
        else:
            assert value.isdigit() and int(value) > 0, f"{where}: {name}={value} ({flags.get(name)})"


def test_probes_use_served_health_services():
    served = health_services()
    assert served == {"", matcher_service()}
    for k, d, c in containers():
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            p = c.get(probe)
            assert p and "grpc" in p, f"{k}: {probe} is not a gRPC probe"
            assert p["grpc"].get("service", "") in served, f"{k}: {probe} asks for an unserved service"
        # Readiness (and startup) must follow the model's warm-up and the drain.
        assert c["readinessProbe"]["grpc"]["service"] == matcher_service()
        assert c["startupProbe"]["grpc"]["service"] == matcher_service()
    hc = envoy()["static_resources"]["clusters"][0]["health_checks"][0]["grpc_health_check"]
    assert hc["service_name"] in served


def test_ports_agree():
    for k, d, c in containers():
        env = env_of(c)
        ports = {p["name"]: p["containerPort"] for p in c["ports"]}
        grpc_addr, metrics_addr = env["MAKEGNN_ADDR"]["value"], env["MAKEGNN_METRICS_ADDR"]["value"]
        # Reachable from the kubelet and other pods: not loopback (the binary's default).
        assert host_of(grpc_addr) == "0.0.0.0" and host_of(metrics_addr) == "0.0.0.0", k
        assert port_of(grpc_addr) == ports["grpc"], k
        assert port_of(metrics_addr) == ports["metrics"], k
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            assert c[probe]["grpc"]["port"] == ports["grpc"], f"{k}: {probe}"
        ann = d["spec"]["template"]["metadata"]["annotations"]
        assert ann["prometheus.io/scrape"] == "true"
        assert int(ann["prometheus.io/port"]) == ports["metrics"]
        assert ann["prometheus.io/path"] == "/metrics"
    df = dockerfile_env()
    expose = re.search(r"^EXPOSE (.+)$", (DEPLOY / "Dockerfile").read_text(), re.M).group(1).split()
    assert sorted(map(int, expose)) == sorted([port_of(df["MAKEGNN_ADDR"]), port_of(df["MAKEGNN_METRICS_ADDR"])])
    assert host_of(df["MAKEGNN_ADDR"]) == "0.0.0.0" and host_of(df["MAKEGNN_METRICS_ADDR"]) == "0.0.0.0"
    # compose / Envoy / Prometheus
    env = compose()["services"]["makegnn"]["environment"]
    ep = envoy()["static_resources"]["clusters"][0]["load_assignment"]["endpoints"][0]["lb_endpoints"][0]
    sa = ep["endpoint"]["address"]["socket_address"]
    assert sa["address"] == "makegnn" and sa["port_value"] == port_of(env["MAKEGNN_ADDR"])
    job = next(j for j in prometheus()["scrape_configs"] if j["job_name"] == "makegnn")
    assert job["metrics_path"] == "/metrics"
    assert job["dns_sd_configs"][0]["names"] == ["makegnn"]
    assert job["dns_sd_configs"][0]["port"] == port_of(env["MAKEGNN_METRICS_ADDR"])
    listener = envoy()["static_resources"]["listeners"][0]["address"]["socket_address"]["port_value"]
    assert f"50051:{listener}" in compose()["services"]["envoy"]["ports"]


def test_services_select_the_pods():
    for k, objs in RENDERED.items():
        deps = [o for o in objs if o["kind"] == "Deployment"]
        assert len(deps) == 1, k
        d = deps[0]
        pod_labels = d["spec"]["template"]["metadata"]["labels"]
        c = d["spec"]["template"]["spec"]["containers"][0]
        port_names = {p["name"] for p in c["ports"]}

        def selects(sel):
            return sel and all(pod_labels.get(a) == b for a, b in sel.items())

        svc = [o for o in objs if o["kind"] == "Service"]
        assert len(svc) == 1, k
        svc = svc[0]
        assert svc["spec"]["clusterIP"] == "None", f"{k}: the Service must be headless"
        assert selects(svc["spec"]["selector"]), k
        for p in svc["spec"]["ports"]:
            assert p["targetPort"] in port_names, f"{k}: Service port {p['name']}"
        grpc_port = next(p for p in svc["spec"]["ports"] if p["name"] == "grpc")
        assert grpc_port["appProtocol"] == "kubernetes.io/h2c"
        for o in objs:
            if o["kind"] == "PodDisruptionBudget":
                assert selects(o["spec"]["selector"]["matchLabels"]), k
            if o["kind"] == "HorizontalPodAutoscaler":
                ref = o["spec"]["scaleTargetRef"]
                assert (ref["kind"], ref["name"]) == ("Deployment", d["metadata"]["name"]), k
                assert o["spec"]["minReplicas"] >= 2, f"{k}: the PDB needs at least 2 replicas"
            if o["kind"] == "ServiceMonitor":
                sel = o["spec"]["selector"]["matchLabels"]
                assert all(svc["metadata"]["labels"].get(a) == b for a, b in sel.items()), k
                for ep in o["spec"]["endpoints"]:
                    assert ep["port"] in {p["name"] for p in svc["spec"]["ports"]}, k
                    assert ep["path"] == "/metrics"
        assert d["spec"]["selector"]["matchLabels"].items() <= pod_labels.items(), k


def test_workers_follow_the_cpu_limit():
    for k, d, c in containers():
        res = c["resources"]
        assert res["requests"] == res["limits"], f"{k}: requests must equal limits"
        cpu = str(res["limits"]["cpu"])
        assert re.fullmatch(r"[1-9][0-9]*", cpu), f"{k}: give an integer CPU limit (whole cores)"
        workers = env_of(c)["MAKEGNN_WORKERS"]["valueFrom"]["resourceFieldRef"]
        assert workers == {"containerName": c["name"], "resource": "limits.cpu", "divisor": "1"}, k
        assert env_of(c)["MAKEGNN_THREADS_PER_WORKER"]["value"] == "1", k
    comp = compose()["services"]["makegnn"]
    assert comp["environment"]["MAKEGNN_WORKERS"] == comp["deploy"]["resources"]["limits"]["cpus"]


def test_termination_grace_exceeds_the_drain():
    for k, d, c in containers():
        spec = d["spec"]["template"]["spec"]
        set_drain = env_of(c).get("MAKEGNN_DRAIN_TIMEOUT")
        drain = parse_duration(set_drain["value"]) if set_drain else default_drain_seconds()
        pre = c.get("lifecycle", {}).get("preStop", {}).get("sleep", {}).get("seconds", 0)
        assert spec["terminationGracePeriodSeconds"] >= pre + drain + 5, k
    comp = compose()["services"]["makegnn"]
    drain = parse_duration(comp["environment"]["MAKEGNN_DRAIN_TIMEOUT"])
    assert k8s_duration(comp["stop_grace_period"]) > drain


def test_autoscaling_metrics_exist():
    series, hist = metric_names()
    assert "makegnn_queue_duration_seconds" in hist
    values = yaml.safe_load((DEPLOY / "k8s/components/hpa-queue-time/prometheus-adapter-values.yaml").read_text())
    exposed = set()
    for rule in values["rules"]["custom"]:
        used = set(re.findall(r"\bmakegnn_\w+", rule["seriesQuery"] + rule["metricsQuery"]))
        assert used and used <= series, f"unknown metrics {sorted(used - series)}"
        assert {"namespace", "pod"} <= set(rule["resources"]["overrides"])
        exposed.add(rule["name"]["as"])
    hpa = next(o for o in RENDERED["overlays/example-queue-time"] if o["kind"] == "HorizontalPodAutoscaler")
    pods = [m["pods"]["metric"]["name"] for m in hpa["spec"]["metrics"] if m["type"] == "Pods"]
    assert pods and set(pods) <= exposed, pods
    # The plain overlays scale on CPU only.
    for k in ("base", "overlays/example"):
        hpa = next(o for o in RENDERED[k] if o["kind"] == "HorizontalPodAutoscaler")
        assert [m["type"] for m in hpa["spec"]["metrics"]] == ["Resource"]


def test_servicemonitor_schema():
    import jsonschema

    schema = json.loads((DEPLOY / "tools/schemas/servicemonitor.schema.json").read_text())
    found = 0
    for _, o in objects("ServiceMonitor"):
        jsonschema.validate(o, schema)
        found += 1
    assert found, "no ServiceMonitor rendered"


def test_dockerfile_and_context():
    text = (DEPLOY / "Dockerfile").read_text()
    code = "\n".join(l for l in text.splitlines() if not l.lstrip().startswith("#"))
    assert "target-cpu" not in code and "RUSTFLAGS" not in code
    for p in [ROOT / ".cargo/config.toml", ROOT / ".cargo/config"]:
        assert not p.exists() or "target-cpu=native" not in p.read_text()
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1].split(":")[0] not in ("0", "root")
    df = dockerfile_env()
    copies = []  # (source, destination) of every COPY from the build context or a stage
    for line in re.findall(r"^COPY (.+)$", text, re.M):
        args = [a for a in line.split() if not a.startswith("--") or a.startswith("--from")]
        stage = [a for a in args if a.startswith("--from")]
        args = [a for a in args if not a.startswith("--from")]
        copies += [(("--from " if stage else "") + a, args[-1]) for a in args[:-1]]
    assert ("weights/makegnn_rootsift.safetensors", df["MAKEGNN_WEIGHTS"]) in copies
    # Everything the build copies from the context passes .dockerignore.
    ignore = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines() if l.strip() and not l.startswith("#")]
    allowed = {l[1:].rstrip("/") for l in ignore if l.startswith("!")}
    assert ignore[0] == "*"
    context = [src for src, _ in copies if not src.startswith("--from")]
    assert {"Cargo.toml", "Cargo.lock", "build.rs", "proto", "src"} <= set(context)
    for src in context:
        assert src.rstrip("/") in allowed or any(src.startswith(a + "/") for a in allowed), src
        assert (ROOT / src).exists() or src.startswith("weights/"), src
    # The dependency layer loads the whole workspace: it must copy every member's manifest.
    manifest = _src("Cargo.toml")
    ws = re.search(r"^\[workspace\][^\[]*?members\s*=\s*\[([^\]]*)\]", manifest, re.M | re.S)
    members = {m for m in re.findall(r'"([^"]+)"', ws.group(1)) if m != "."} if ws else set()
    copied = {src[: -len("/Cargo.toml")] for src, _ in copies if src.endswith("/Cargo.toml")}
    assert copied == members, f"Dockerfile copies member manifests {sorted(copied)}, Cargo.toml has {sorted(members)}"
    for m in members:
        assert (ROOT / m / "Cargo.toml").is_file(), m
    if not (ROOT / "weights/makegnn_rootsift.safetensors").is_file():
        pytest.skip("weights/makegnn_rootsift.safetensors is absent: the image cannot be built here")


# ---------------------------------------------------------------- live checks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    """The binary, started with the base Deployment's environment, on loopback ports."""
    binary = need_binary()
    pytest.importorskip("grpc_health.v1.health_pb2")
    d = next(o for o in RENDERED["base"] if o["kind"] == "Deployment")
    c = d["spec"]["template"]["spec"]["containers"][0]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKEGNN_")}
    for name, e in env_of(c).items():
        if "value" in e:
            env[name] = e["value"]
    grpc_port, metrics_port = _free_port(), _free_port()
    env.update(
        MAKEGNN_ADDR=f"127.0.0.1:{grpc_port}",
        MAKEGNN_METRICS_ADDR=f"127.0.0.1:{metrics_port}",
        MAKEGNN_WORKERS="1",  # the downward API value; one keeps the check light
        MAKEGNN_WEIGHTS=str(ROOT / "tests/fixtures/tiny_makegnn.safetensors"),
        MAKEGNN_WARMUP_KEYPOINTS="16",
    )
    proc = subprocess.Popen(
        [str(binary), *c.get("command", []), *c["args"]],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    yield proc, grpc_port, metrics_port, c
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _health(port: int, service: str, wait_s: float = 20.0):
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + wait_s
    with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        while True:
            try:
                r = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2)
                if r.status == health_pb2.HealthCheckResponse.SERVING or time.monotonic() > deadline:
                    return health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.NOT_FOUND or time.monotonic() > deadline:
                    return e.code().name
            time.sleep(0.1)


def test_live_probes_answer_serving(server):
    proc, grpc_port, _, c = server
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        service = c[probe]["grpc"].get("service", "")
        assert _health(grpc_port, service) == "SERVING", f"{probe} ({service!r})"
    assert proc.poll() is None
    # Sanity: a name the server does not register is NOT_FOUND, so SERVING above means something.
    assert _health(grpc_port, "makegnn.v1.NoSuchService", wait_s=0) == "NOT_FOUND"


def test_live_metrics_serve_the_autoscaling_series(server):
    _, grpc_port, metrics_port, _ = server
    assert _health(grpc_port, matcher_service()) == "SERVING"
    body = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    served = set(re.findall(r"^(makegnn_\w+?)(?:\{| )", body, re.M))
    values = yaml.safe_load((DEPLOY / "k8s/components/hpa-queue-time/prometheus-adapter-values.yaml").read_text())
    for rule in values["rules"]["custom"]:
        for name in re.findall(r"\bmakegnn_\w+", rule["seriesQuery"] + rule["metricsQuery"]):
            assert name in served, f"/metrics lacks {name} (serves {sorted(served)})"


def test_live_sigterm_drains_within_the_grace_period(server):
    proc, grpc_port, _, c = server
    assert _health(grpc_port, matcher_service()) == "SERVING"
    proc.send_signal(signal.SIGTERM)
    d = next(o for o in RENDERED["base"] if o["kind"] == "Deployment")
    grace = d["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    try:
        rc = proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still running {grace} s after SIGTERM")
    assert rc == 0, proc.stderr.read()


# ---------------------------------------------------------------- the mapping Job


MAPPING = render.render(DEPLOY / "k8s" / "mapping")
MERGE_JOB = yaml.safe_load((DEPLOY / "k8s" / "mapping" / "merge-job.yaml").read_text())


def _expand(arg: str, env: dict) -> str:
    """Kubernetes' $(VAR) expansion of container args."""
    return re.sub(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", lambda m: env.get(m.group(1), m.group(0)), arg)


def _client_parser():
    sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))
    try:
        from makegnn_client.match_pairs import _match_parser
    except ImportError as e:  # grpcio / numpy missing in this venv
        pytest.skip(f"makegnn_client not importable here: {e}")
    return _match_parser()


def test_mapping_job_shards_cover_the_pairs_once():
    job = next(o for o in MAPPING if o["kind"] == "Job")
    spec = job["spec"]
    assert spec["completionMode"] == "Indexed"
    n = spec["completions"]
    c = spec["template"]["spec"]["containers"][0]
    env = {e["name"]: e for e in c["env"]}
    assert env["SHARDS"]["value"] == str(n), "SHARDS must equal spec.completions"
    assert env["SHARD_INDEX"]["valueFrom"]["fieldRef"]["fieldPath"] == (
        "metadata.annotations['batch.kubernetes.io/job-completion-index']"
    )
    assert spec["template"]["spec"]["restartPolicy"] == "Never"  # backoffLimitPerIndex needs it
    parser = _client_parser()
    outputs = set()
    shards = set()
    for i in range(n):
        values = {"SHARD_INDEX": str(i), "SHARDS": env["SHARDS"]["value"]}
        args = parser.parse_args([_expand(a, values) for a in c["args"]])
        assert args.shard == (i, n)
        shards.add(args.shard)
        outputs.add(args.matches)
        assert args.matches.startswith("/data/") and args.features.startswith("/data/")
    assert len(outputs) == n and len(shards) == n  # one file per shard, every shard once


def test_mapping_job_targets_the_matcher_service():
    job = next(o for o in MAPPING if o["kind"] == "Job")
    c = job["spec"]["template"]["spec"]["containers"][0]
    server = next(a.split("=", 1)[1] for a in c["args"] if a.startswith("--server="))
    host, port = server.rsplit(":", 1)
    svc = next(o for o in RENDERED["base"] if o["kind"] == "Service")
    assert host == svc["metadata"]["name"]
    assert svc["spec"]["clusterIP"] == "None", "the workers spread over pods by resolving the headless Service"
    assert int(port) in {p["port"] for p in svc["spec"]["ports"] if p["name"] == "grpc"}


def test_mapping_volume_and_images():
    pvc = next(o for o in MAPPING if o["kind"] == "PersistentVolumeClaim")
    for job in (next(o for o in MAPPING if o["kind"] == "Job"), MERGE_JOB):
        pod = job["spec"]["template"]["spec"]
        assert pod["volumes"][0]["persistentVolumeClaim"]["claimName"] == pvc["metadata"]["name"]
        c = pod["containers"][0]
        assert c["image"] == "makegnn-client:0.1.0"
        assert c["volumeMounts"][0]["mountPath"] == "/data"
        assert pod["securityContext"]["runAsNonRoot"] is True
    assert "ReadWriteMany" in pvc["spec"]["accessModes"]
    # the merge reads what the shards write
    merge_cmd = MERGE_JOB["spec"]["template"]["spec"]["containers"][0]["args"][0]
    job = next(o for o in MAPPING if o["kind"] == "Job")
    out = next(a.split("=", 1)[1] for a in job["spec"]["template"]["spec"]["containers"][0]["args"] if a.startswith("--matches="))
    assert out.replace("$(SHARD_INDEX)", "*") in merge_cmd


def test_client_dockerfile_installs_the_entry_point():
    text = (DEPLOY / "Dockerfile.client").read_text()
    assert 'ENTRYPOINT ["makegnn-match-pairs"]' in text
    pyproject = (ROOT / "clients" / "python" / "pyproject.toml").read_text()
    assert 'makegnn-match-pairs = "makegnn_client.match_pairs:main"' in pyproject
    assert "USER 65532" in text
    # What it copies passes its own ignore file (BuildKit: Dockerfile.client.dockerignore).
    ignore = [l.strip() for l in (DEPLOY / "Dockerfile.client.dockerignore").read_text().splitlines()
              if l.strip() and not l.startswith("#")]
    assert ignore[0] == "*"
    allowed = {l[1:].rstrip("/") for l in ignore if l.startswith("!")}
    for line in re.findall(r"^COPY (.+)$", text, re.M):
        src = line.split()[0]
        assert src.rstrip("/") in allowed and (ROOT / src).is_dir(), src

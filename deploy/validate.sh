#!/usr/bin/env bash
# Validate deploy/ without a cluster or a Docker engine:
#   1. hadolint on deploy/Dockerfile and deploy/Dockerfile.client;
#   2. every kustomization rendered (deploy/tools/render.py; kubectl kustomize is not needed) and
#      validated with kubernetes-validate --strict against the oldest Kubernetes the manifests
#      support (1.30: native preStop sleep) and the newest schemas shipped; CRD objects
#      (ServiceMonitor) have no upstream schema there and are checked by the tests in step 3;
#   3. deploy/tests (pytest): manifests vs. the binary (ports, health service names, env vars,
#      metric names, grace period), and, with a built binary, a live run of the server with the
#      Deployment's environment.
# Tools come from PyPI into a cached venv ($MAKEGNN_DEPLOY_VENV, default
# ~/.cache/makegnn-deploy-venv). The binary: $MAKEGNN_BIN, else target/{release,debug}/makegnn;
# MAKEGNN_DEPLOY_REQUIRE_BIN=1 makes a missing binary a failure instead of skipped live tests.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${MAKEGNN_DEPLOY_VENV:-$HOME/.cache/makegnn-deploy-venv}"
REQ=deploy/requirements.txt
if ! cmp -s "$REQ" "$VENV/.requirements.txt" 2>/dev/null; then
  echo "== installing validators into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r "$REQ"
  cp "$REQ" "$VENV/.requirements.txt"
fi
PY="$VENV/bin/python"
K8S_VERSIONS="${MAKEGNN_K8S_VERSIONS:-1.30.0 1.37.0}"

echo "== hadolint deploy/Dockerfile deploy/Dockerfile.client"
"$VENV/bin/hadolint" --failure-threshold info deploy/Dockerfile
"$VENV/bin/hadolint" --failure-threshold info deploy/Dockerfile.client
echo "ok"

OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT
mkdir "$OUT/builtin"
echo "== kustomizations (rendered) -> kubernetes-validate --strict ($K8S_VERSIONS)"
for k in base overlays/example overlays/example-queue-time mapping; do
  name="${k//\//-}"
  "$PY" deploy/tools/render.py "deploy/k8s/$k" > "$OUT/$name.all.yaml"
  # Built-in kinds only; CRDs (monitoring.coreos.com) are validated by deploy/tests.
  "$PY" - "$OUT/$name.all.yaml" "$OUT/builtin/$name.yaml" <<'PYEOF'
import sys, yaml
docs = [d for d in yaml.safe_load_all(open(sys.argv[1])) if d]
builtin = [d for d in docs if "." not in d["apiVersion"].split("/")[0] or d["apiVersion"].split("/")[0].endswith(".k8s.io")]
yaml.safe_dump_all(builtin, open(sys.argv[2], "w"), sort_keys=False)
print(f"  {sys.argv[2].rsplit('/', 1)[1]}: {len(builtin)} objects ({', '.join(d['kind'] for d in builtin)}); "
      f"{len(docs) - len(builtin)} CRD objects checked by the tests")
PYEOF
done
for v in $K8S_VERSIONS; do
  log="$OUT/kv-$v.log"
  if ! "$VENV/bin/kubernetes-validate" --strict --quiet -k "$v" "$OUT"/builtin/*.yaml deploy/k8s/base/{deployment,service,pdb,hpa}.yaml \
       deploy/k8s/overlays/example/namespace.yaml deploy/k8s/mapping/merge-job.yaml > "$log" 2>&1 || grep -q "Couldn't find schema" "$log"; then
    cat "$log"
    echo "kubernetes-validate failed for $v"
    exit 1
  fi
  echo "  Kubernetes $v: ok"
done

echo "== deploy/tests (manifests vs. the binary)"
"$PY" -m pytest -q -p no:cacheprovider deploy/tests

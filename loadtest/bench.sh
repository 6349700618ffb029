#!/usr/bin/env bash
# One-command benchmark of the matching service: builds release, exports the pairs,
# measures the engine-only baseline, starts the server with the shipped weights, runs a
# concurrency sweep, a rate sweep at fractions of the measured peak and one MatchStream run,
# stops the server, runs the PyTorch reference on the same pairs and threads, then writes the
# plots and the load section of docs/benchmarks.md and prints the checks with PASS/FAIL.
#
#     loadtest/bench.sh                    # about 8 minutes after the build, on 2 cores
#
# Knobs (environment): PYTHON (default python3; the training venv of train/README.md has torch, numpy,
# matplotlib, opencv), WEIGHTS, KEYPOINTS (1024), PAIRS (16 distinct pairs), FEATURES (synthetic:
# RootSIFT-like pairs with known matches; real: OpenCV RootSIFT of the REAL_IMAGES photos, each
# paired with PAIRS / images random homographic warps of itself, so matches are still checked;
# its section and plots go beside the synthetic ones), REAL_IMAGES (the ../shared/data/dev photos), DURATION (20s per run),
# WARMUP (3s), OVERLOAD_WARMUP (15s, for runs above the peak so the queue fills first),
# CONCURRENCY ("1 2 4 8 16"), RATES ("25 50 80 100 110 150", % of peak), TORCH_SECONDS (30),
# PORT (50051), METRICS_PORT (9464), CLIENT_NICE (10: the load generator's nice level), SERVER_ARGS (extra `makegnn serve` flags), OUT (results
# directory, default loadtest/results/<UTC time>), DOC (docs/benchmarks.md), IMG (docs/img),
# LT / MAKEGNN (binaries), SKIP_BUILD=1, ENGINE_BENCH=1 (also run
# `cargo bench --bench engine` first for the keypoint plots; long).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PYTHON=${PYTHON:-python3}
WEIGHTS=${WEIGHTS:-weights/makegnn_rootsift.safetensors}
KEYPOINTS=${KEYPOINTS:-1024}
PAIRS=${PAIRS:-16}
FEATURES=${FEATURES:-synthetic}
REAL_IMAGES=${REAL_IMAGES:-"../shared/data/dev/graf/graf1.png ../shared/data/dev/graf/graf3.png ../shared/data/dev/motorcycle_stereo/motorcycle_left.png ../shared/data/dev/motorcycle_stereo/motorcycle_right.png $(ls ../shared/data/dev/tum_fr3_office/*.png 2>/dev/null | awk 'NR % 4 == 1' | head -4 | tr '\n' ' ')"}
DURATION=${DURATION:-20s}
WARMUP=${WARMUP:-3s}
OVERLOAD_WARMUP=${OVERLOAD_WARMUP:-15s}
CONCURRENCY=${CONCURRENCY:-"1 2 4 8 16"}
RATES=${RATES:-"25 50 80 100 110 150"}
TORCH_SECONDS=${TORCH_SECONDS:-30}
PORT=${PORT:-50051}
METRICS_PORT=${METRICS_PORT:-9464}
SERVER_ARGS=${SERVER_ARGS:-}
CLIENT_NICE=${CLIENT_NICE:-10}
OUT=${OUT:-loadtest/results/$(date -u +%Y%m%dT%H%M%SZ)}
TARGET=http://127.0.0.1:$PORT
METRICS=http://127.0.0.1:$METRICS_PORT/metrics
LT=${LT:-target/release/makegnn-loadtest}
MAKEGNN=${MAKEGNN:-target/release/makegnn}
DOC=${DOC:-docs/benchmarks.md}
if [ "$FEATURES" = real ]; then IMG=${IMG:-docs/img/real}; SECTION=load-real; else IMG=${IMG:-docs/img}; SECTION=load; fi
mkdir -p "$OUT" "$IMG"
log() { printf '\n== %s\n' "$*" >&2; }

"$PYTHON" -c 'import torch, numpy, matplotlib' || { echo "PYTHON=$PYTHON lacks torch/numpy/matplotlib" >&2; exit 2; }
if [ "${SKIP_BUILD:-0}" != 1 ]; then
  log "building release"
  cargo build --release --workspace --bins
fi
if [ "${ENGINE_BENCH:-0}" = 1 ]; then
  log "engine bench (docs/bench_engine.md)"
  cargo bench --bench engine -- --out docs/bench_engine.md
fi

PAIRS_FILE=$OUT/pairs.mkgp
case $FEATURES in
  synthetic)
    log "exporting $PAIRS synthetic pairs of $KEYPOINTS keypoints"
    $LT export --weights "$WEIGHTS" --keypoints "$KEYPOINTS" --pairs "$PAIRS" --out "$PAIRS_FILE"
    FEATURES_TEXT="synthetic (RootSIFT-like, 80% overlap)" ;;
  real)
    # shellcheck disable=SC2086
    set -- $REAL_IMAGES
    per=$(( (PAIRS + $# - 1) / $# ))
    log "RootSIFT of $# photos, $per warps each, $KEYPOINTS keypoints"
    "$PYTHON" loadtest/extract_features.py "$@" --keypoints "$KEYPOINTS" --per-image "$per" --out "$PAIRS_FILE"
    FEATURES_TEXT="real RootSIFT (OpenCV SIFT of $# photos: $(for f in "$@"; do basename "$f"; done | tr '\n' ' ' | sed 's/ $//'); each paired with $per random homographic warps of itself)" ;;
  *) echo "FEATURES must be synthetic or real" >&2; exit 2 ;;
esac
COMMON=(--features "$PAIRS_FILE" -q)

log "engine-only baseline (server's default worker layout)"
$LT engine --weights "$WEIGHTS" "${COMMON[@]}" --warmup "$WARMUP" --duration "$DURATION" \
  --matches-out "$OUT/rust_matches.json" --json "$OUT/engine.json"

log "starting the server"
SERVER_CMD="$MAKEGNN serve --weights $WEIGHTS --addr 127.0.0.1:$PORT --metrics-addr 127.0.0.1:$METRICS_PORT $SERVER_ARGS"
# shellcheck disable=SC2086
$SERVER_CMD > "$OUT/server.log" 2>&1 &
SERVER_PID=$!
stop_server() {
  if [ -n "${SERVER_PID:-}" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID"; wait "$SERVER_PID" || true
  fi
  SERVER_PID=
}
trap stop_server EXIT
$LT wait --target "$TARGET" --timeout 120s

# The load generator shares the 2 cores with the server; at a lower CPU priority it takes only
# what the server leaves, as a client on another machine would (at 150% of peak, a client at the
# same priority slowed the engine's forwards by ~12%).
run() { nice -n "$CLIENT_NICE" $LT run --target "$TARGET" --metrics-url "$METRICS" "${COMMON[@]}" "$@"; }
for c in $CONCURRENCY; do
  log "closed loop, concurrency $c"
  run --mode closed --concurrency "$c" --warmup "$WARMUP" --duration "$DURATION" --json "$OUT/closed_c$c.json"
done
log "MatchStream, concurrency 8"
run --api stream --mode closed --concurrency 8 --warmup "$WARMUP" --duration "$DURATION" --json "$OUT/stream_c8.json"

PEAK=$("$PYTHON" - "$OUT" <<'PY'
import glob, json, sys
print(max(json.load(open(p))["throughput"] for p in glob.glob(sys.argv[1] + "/closed_c*.json")))
PY
)
log "peak throughput $PEAK pairs/s; rate sweep"
for pct in $RATES; do
  rate=$("$PYTHON" -c "print($PEAK * $pct / 100)")
  w=$WARMUP; [ "$pct" -gt 100 ] && w=$OVERLOAD_WARMUP
  log "open loop, $pct% of peak = $rate req/s"
  run --mode open --rate "$rate" --warmup "$w" --duration "$DURATION" --json "$OUT/open_p$pct.json"
done
stop_server
trap - EXIT

log "PyTorch reference ($TORCH_SECONDS s, 2 threads)"
"$PYTHON" loadtest/torch_reference.py --weights "$WEIGHTS" --pairs "$PAIRS_FILE" --threads 2 \
  --duration "$TORCH_SECONDS" --rust-matches "$OUT/rust_matches.json" --json "$OUT/torch.json"

"$PYTHON" - "$OUT" "$PEAK" "$SERVER_CMD" "$KEYPOINTS" "$PAIRS" "$CLIENT_NICE" "$FEATURES_TEXT" "$WEIGHTS" <<'PY'
import datetime, json, os, subprocess, sys
out, peak, cmd, kp, pairs, client_nice, features, weights = sys.argv[1:9]
cpu = "?"
try:
    for line in open("/proc/cpuinfo"):
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip(); break
except OSError:
    pass
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
json.dump({"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
           "commit": commit, "cpu": cpu, "cores": os.cpu_count(), "peak": float(peak),
           "server_cmd": cmd.strip(), "keypoints": int(kp), "pairs": int(pairs), "features": features,
           "weights": weights, "client_nice": int(client_nice)},
          open(os.path.join(out, "meta.json"), "w"), indent=2)
PY

log "plots and $DOC"
"$PYTHON" loadtest/plot.py "$OUT" --out "$IMG"
set +e
"$PYTHON" loadtest/report.py "$OUT" --doc "$DOC" --img "$IMG" --section "$SECTION"
status=$?
case $OUT in /*) echo "results: $OUT" ;; *) echo "results: $ROOT/$OUT" ;; esac
exit $status

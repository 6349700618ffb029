#!/usr/bin/env bash
# Bounded soak test: the release server on loopback with the shipped weights, an
# open-loop load at a sustainable fraction of the measured peak for DURATION, plus a "churn"
# client whose requests carry a deadline too short to be met (they expire in the queue or are
# answered DEADLINE_EXCEEDED: the cancellation and deadline paths run all the time). The
# server's resident memory (VmRSS) is sampled every SAMPLE seconds.
#
#     loadtest/soak.sh                     # 5 minutes of load after the build, on 2 cores
#
# Passes when the steady client saw no error at all (no warm-up is excluded), the churn client's
# requests did run into their deadlines, the server stayed up and exited 0 on SIGTERM, and RSS is
# flat: the largest RSS of the last quarter of the run is within 5% + 8 MiB of the largest RSS of
# the second quarter (the first quarter is warm-up: workspaces and allocator pools grow to their
# working size). Also prints the least-squares RSS slope after the first quarter.
#
# Knobs (environment): DURATION (300s), FRACTION (0.5 of the peak), KEYPOINTS (512), PAIRS (16),
# CHURN_RATE (2 per second), CHURN_TIMEOUT (30ms), SAMPLE (2), PORT (50061), METRICS_PORT
# (9474), WEIGHTS, OUT (default loadtest/results/soak-<UTC time>), SKIP_BUILD=1.
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION=${DURATION:-300s}
FRACTION=${FRACTION:-0.5}
KEYPOINTS=${KEYPOINTS:-512}
PAIRS=${PAIRS:-16}
CHURN_RATE=${CHURN_RATE:-2}
CHURN_TIMEOUT=${CHURN_TIMEOUT:-30ms}
SAMPLE=${SAMPLE:-2}
PORT=${PORT:-50061}
METRICS_PORT=${METRICS_PORT:-9474}
WEIGHTS=${WEIGHTS:-weights/makegnn_rootsift.safetensors}
OUT=${OUT:-loadtest/results/soak-$(date -u +%Y%m%dT%H%M%SZ)}
LT=target/release/makegnn-loadtest
MAKEGNN=target/release/makegnn
TARGET=http://127.0.0.1:$PORT
METRICS=http://127.0.0.1:$METRICS_PORT/metrics
mkdir -p "$OUT"
log() { printf '\n== %s\n' "$*" >&2; }

if [ "${SKIP_BUILD:-0}" != 1 ]; then
  log "building release"
  cargo build --release --workspace --bins
fi
$LT export --weights "$WEIGHTS" --keypoints "$KEYPOINTS" --pairs "$PAIRS" --out "$OUT/pairs.mkgp"

log "server on $TARGET"
$MAKEGNN serve --weights "$WEIGHTS" --addr "127.0.0.1:$PORT" \
  --metrics-addr "127.0.0.1:$METRICS_PORT" --log warn 2> "$OUT/server.log" &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; kill ${SAMPLER:-} ${CHURN:-} 2>/dev/null || true' EXIT
$LT wait --target "$TARGET" --timeout 120s

log "peak: closed loop, 4 in flight, 15 s"
$LT run --target "$TARGET" --metrics-url "$METRICS" --features "$OUT/pairs.mkgp" -q \
  --mode closed --concurrency 4 --warmup 3s --duration 15s --json "$OUT/peak.json" > /dev/null
PEAK=$(python3 -c "import json; print(json.load(open('$OUT/peak.json'))['throughput'])")
RATE=$(python3 -c "print(round($PEAK * $FRACTION, 2))")
log "peak $PEAK pairs/s; soak at $RATE pairs/s for $DURATION, churn $CHURN_RATE/s with $CHURN_TIMEOUT deadlines"

echo "t_s,rss_kib" > "$OUT/rss.csv"
(
  t0=$(date +%s.%N)
  while kill -0 $SERVER 2>/dev/null; do
    rss=$(awk '/^VmRSS:/ {print $2}' /proc/$SERVER/status 2>/dev/null || true)
    [ -n "$rss" ] && echo "$(python3 -c "print(round($(date +%s.%N) - $t0, 1))"),$rss" >> "$OUT/rss.csv"
    sleep "$SAMPLE"
  done
) &
SAMPLER=$!

CHURN_SECS=$(python3 -c "
s='$DURATION'; u={'ms':1e-3,'s':1,'m':60}
import re; v,unit=re.fullmatch(r'([0-9.]+)(ms|s|m)?',s).groups(); print(float(v)*u[unit or 's']+5)")
$LT run --target "$TARGET" --metrics-url off --features "$OUT/pairs.mkgp" -q --mode open \
  --rate "$CHURN_RATE" --timeout "$CHURN_TIMEOUT" --warmup 0s --duration "${CHURN_SECS}s" \
  --json "$OUT/churn.json" > /dev/null &
CHURN=$!
set +e  # from here on every outcome is judged by the report below, not by set -e
$LT run --target "$TARGET" --metrics-url "$METRICS" --features "$OUT/pairs.mkgp" --mode open \
  --rate "$RATE" --warmup 0s --duration "$DURATION" --json "$OUT/steady.json" | tee "$OUT/steady.txt"
wait $CHURN
kill $SAMPLER 2>/dev/null
curl -s "$METRICS" > "$OUT/metrics_end.txt" 2>/dev/null
ALIVE=0; kill -0 $SERVER 2>/dev/null && ALIVE=1
kill -TERM $SERVER 2>/dev/null
wait $SERVER
SERVER_EXIT=$?

python3 - "$OUT" "$ALIVE" "$SERVER_EXIT" <<'EOF'
import csv, json, os, sys
out, alive, server_exit = sys.argv[1], sys.argv[2] == "1", int(sys.argv[3])
for f in ("steady.json", "churn.json", "rss.csv"):
    if not os.path.exists(f"{out}/{f}"):
        print(f"SOAK FAIL: {f} missing (a client failed to run)")
        sys.exit(1)
rows = [(float(t), int(r)) for t, r in csv.reader(open(f"{out}/rss.csv")) if t != "t_s"]
steady = json.load(open(f"{out}/steady.json"))
churn = json.load(open(f"{out}/churn.json"))
n = len(rows)
q = max(1, n // 4)
second = max(r for _, r in rows[q:2 * q]) if n >= 8 else None
last = max(r for _, r in rows[3 * q:]) if n >= 8 else None
after = rows[q:]
if len(after) >= 2:
    mt = sum(t for t, _ in after) / len(after)
    mr = sum(r for _, r in after) / len(after)
    slope = sum((t - mt) * (r - mr) for t, r in after) / max(1e-9, sum((t - mt) ** 2 for t, _ in after))
else:
    slope = float("nan")
flat = second is not None and last <= second * 1.05 + 8 * 1024
errors = steady.get("errors", {})
res = {
    "duration_s": steady["window_s"], "rate": steady["run"]["rate"], "sent": steady["sent"],
    "ok": steady["ok"], "errors": errors, "p50_ms": steady["latency_ms"]["p50"],
    "p99_ms": steady["latency_ms"]["p99"], "churn_sent": churn["sent"],
    "churn_errors": churn.get("errors", {}), "rss_samples": n,
    "rss_first_mib": rows[0][1] / 1024 if rows else None,
    "rss_max_q2_mib": second / 1024 if second else None,
    "rss_max_q4_mib": last / 1024 if last else None,
    "rss_slope_kib_per_min": slope * 60, "server_alive": alive,
}
res["server_exit_after_sigterm"] = server_exit
churned = sum(churn.get("errors", {}).get(c, 0) for c in ("DEADLINE_EXCEEDED", "CANCELLED"))
res["pass"] = bool(alive and server_exit == 0 and not errors and steady["ok"] == steady["sent"]
                   and flat and churned > 0)
json.dump(res, open(f"{out}/soak.json", "w"), indent=1)
print(json.dumps(res, indent=1))
print("SOAK", "PASS" if res["pass"] else "FAIL")
sys.exit(0 if res["pass"] else 1)
EOF

#!/usr/bin/env bash
# Benchmark: GET /v1/jobs/{id} requests per second and latency under load, with wrk
# (Debian: apt-get install -y wrk), against the release server on a fresh data directory,
# with bearer auth on (every request looks its token up) as in production.
#
#   scripts/bench_jobs.sh [duration_s] [concurrency ...]     e.g. scripts/bench_jobs.sh 10 1 16 64
#
# Prints one wrk report per concurrency level. Set BIN to use another binary.
set -euo pipefail

BIN=${BIN:-target/release/terrasense}
DURATION=${1:-10}
shift || true
LEVELS=("$@")
[ ${#LEVELS[@]} -gt 0 ] || LEVELS=(1 16 64)
PORT=${PORT:-18431}
BASE="http://127.0.0.1:$PORT"

command -v wrk >/dev/null || { echo "wrk is not installed (apt-get install -y wrk)" >&2; exit 1; }
[ -x "$BIN" ] || { echo "$BIN is missing: cargo build --release" >&2; exit 1; }

DATA=$(mktemp -d)
"$BIN" serve --data-dir "$DATA" --bind "127.0.0.1:$PORT" --workers 1 --device cpu \
    >"$DATA/serve.log" 2>&1 &
SERVER=$!
cleanup() {
    kill "$SERVER" 2>/dev/null || true
    wait "$SERVER" 2>/dev/null || true
    rm -rf "$DATA"
}
trap cleanup EXIT

for _ in $(seq 100); do
    curl -fs "$BASE/healthz" >/dev/null && break
    sleep 0.1
done
ADMIN=$("$BIN" token create --scope admin --data-dir "$DATA" 2>/dev/null)
READ=$("$BIN" token create --scope read --data-dir "$DATA" 2>/dev/null)
ID=$(curl -fs -X POST "$BASE/v1/jobs" -H "Authorization: Bearer $ADMIN" \
    -H 'content-type: application/json' -d '{"kind": "noop", "params": {"bench": true}}' |
    sed -E 's/.*"id":"([^"]+)".*/\1/')
# Let the in-process worker finish it, so the document read is a complete one (with result).
sleep 1
curl -fs "$BASE/v1/jobs/$ID" -H "Authorization: Bearer $READ"
echo
echo "machine: $(nproc) cores, load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
for c in "${LEVELS[@]}"; do
    threads=$(( c < 2 ? 1 : 2 ))
    echo "== concurrency $c (wrk -t$threads -c$c -d${DURATION}s)"
    wrk -t"$threads" -c"$c" -d"${DURATION}s" --latency \
        -H "Authorization: Bearer $READ" "$BASE/v1/jobs/$ID"
done

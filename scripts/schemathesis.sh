#!/usr/bin/env bash
# Checks the live service against openapi.yaml with schemathesis (issue 16): no server error,
# every status code and content type documented, every JSON body valid against its schema.
# Part of `make test`: `bash scripts/schemathesis.sh target/debug/terrasense`.
#
# A fresh data directory with one simulated drive, a dataset of it and a queued job, a token of
# every scope, `--workers 0` (jobs it enqueues stay queued). Left out: `POST /v1/recordings` (schemathesis cannot write
# tar or zip bodies; tests/api_ingest.rs covers it), `PATCH /v1/uploads/{id}` (nor
# application/offset+octet-stream ones; tests/api_uploads.rs covers it) and `DELETE /v1/tokens/{id}` (it would
# revoke the run's own token and turn the rest into 401s).
set -euo pipefail
bin="${1:?usage: schemathesis.sh TERRASENSE_BINARY}"
here="$(cd "$(dirname "$0")/.." && pwd)"
st="$here/.venv/bin/schemathesis"
budget_s="${SCHEMATHESIS_SECONDS:-120}"
[ -x "$st" ] || { echo "schemathesis: not in the venv ($st); run make setup" >&2; exit 1; }

work="$(mktemp -d)"
server=""
cleanup() {
  [ -n "$server" ] && kill "$server" 2>/dev/null && wait "$server" 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

"$bin" simulate --seed 3 --minutes 0.1 --out "$work/sim" >/dev/null
token="$("$bin" token create --scope upload,read,admin --data-dir "$work/data" 2>/dev/null)"
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
url="http://127.0.0.1:$port"
"$bin" serve --workers 0 --bind "127.0.0.1:$port" --data-dir "$work/data" >"$work/serve.log" 2>&1 &
server=$!
for _ in $(seq 100); do
  curl -sf "$url/healthz" >/dev/null && break
  sleep 0.1
done
auth=(-H "Authorization: Bearer $token")
json_id() { python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])'; }
recording="$(curl -sf "${auth[@]}" -H "Content-Type: application/x-tar" \
  --data-binary "@$work/sim/bundle.tar" "$url/v1/recordings" | json_id)"
dataset="$(curl -sf "${auth[@]}" -H "Content-Type: application/json" \
  -d "{\"name\": \"schemathesis\", \"recording_ids\": [\"$recording\"], \"num_classes\": 3}" \
  "$url/v1/datasets" | json_id)"
job="$(curl -sf "${auth[@]}" -H "Content-Type: application/json" \
  -d "{\"kind\": \"noop\", \"dataset_id\": \"$dataset\", \"params\": {}}" "$url/v1/jobs" | json_id)"
# The reads of the recording, dataset and (queued) job get their real ids (else every one is a 404 and
# their 200 bodies go unchecked); the rest keep generated ids.
cat >"$work/schemathesis.toml" <<TOML
# A queued job's event stream never ends: read its first event, then hang up.
max-stream-events = 1

[[operations]]
include-name-regex = '^GET /v1/recordings/\{id\}'
parameters = { "path.id" = "$recording" }

[[operations]]
include-name = "GET /v1/datasets/{id}"
parameters = { "path.id" = "$dataset" }

[[operations]]
include-name = "GET /v1/jobs/{id}"
parameters = { "path.id" = "$job" }
TOML

echo "schemathesis: $url, $budget_s s budget"
cd "$work" # its cache folder goes here, not into the checkout
# One worker: CPython 3.11 keeps the AST constructor's recursion depth per interpreter, not per
# thread (gh-106905), so two schemathesis workers describing lambdas at once through hypothesis
# can fail with "AST constructor recursion depth mismatch" though every case passed (seen twice in
# fresh-clone CI with --workers 2).
run_schemathesis() {
  "$st" --config-file "$work/schemathesis.toml" run "$here/openapi.yaml" --url "$url" "${auth[@]}" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance \
    --phases coverage,fuzzing --max-examples 20 --workers 1 --max-time "$budget_s" --seed 1 \
    --exclude-name "POST /v1/recordings" --exclude-name "PATCH /v1/uploads/{id}" \
    --exclude-name "DELETE /v1/tokens/{id}" \
    --no-color 2>&1 | tee "$work/schemathesis.out"
  return "${PIPESTATUS[0]}"
}
status=0
run_schemathesis || status=$?
# Should that crash still happen, with no failed check, it runs once more.
if [ "$status" -ne 0 ] && ! grep -q '^Failures:' "$work/schemathesis.out" &&
  grep -q 'AST constructor recursion depth mismatch' "$work/schemathesis.out"; then
  echo "schemathesis: crashed inside hypothesis (no check failed); running it once more" >&2
  status=0
  run_schemathesis || status=$?
fi
if [ "$status" -ne 0 ]; then
  echo "schemathesis: failures above; the last lines of the server log:" >&2
  tail -n 20 "$work/serve.log" >&2
  exit "$status"
fi

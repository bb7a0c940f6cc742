# Shell functions shared by scripts/demo.sh and scripts/bench_pipeline.sh: a service on the
# embedded SQLite, simulated drives uploaded to it, a job followed to its end.
# The caller sets: bin (the terrasense binary), out (work folder), url, py (Python).

json() { "$py" -c "import json,sys; d=json.load(sys.stdin); print($1)"; }
post() { curl -fsS -X POST -H 'content-type: application/json' -d "$2" "$url$1"; }

# start_service PORT: a fresh data folder; a server left by an earlier run is stopped first.
# SERVE_ARGS adds options to `serve` (e.g. "--device cuda").
start_service() {
  if [ -f "$out/serve.pid" ] && kill -0 "$(cat "$out/serve.pid")" 2>/dev/null; then
    kill "$(cat "$out/serve.pid")"; sleep 1
  fi
  rm -rf "$out/data"
  echo "== starting terrasense serve on $url (auth off: loopback only; log in $out/serve.log)"
  nohup "$bin" serve --data-dir "$out/data" --bind "127.0.0.1:$1" --auth off --workers 1 ${SERVE_ARGS:-} >"$out/serve.log" 2>&1 &
  echo $! >"$out/serve.pid"
  for _ in $(seq 100); do curl -fsS "$url/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
  curl -fsS "$url/readyz" >/dev/null || { echo "the service did not start; see $out/serve.log"; exit 1; }
}

# simulate NAME CONDITION SEED MINUTES [simulate options...]: a drive with dense ground truth.
simulate() {
  local name="$1" condition="$2" seed="$3" minutes="$4"
  shift 4
  echo "== simulating a ${minutes}-minute $condition drive (seed $seed $*) into $out/sim-$name"
  "$bin" simulate --seed "$seed" --minutes "$minutes" --condition "$condition" --out "$out/sim-$name" \
    --dense-gt "$@" >"$out/sim-$name.json"
  "$py" - "$out/sim-$name.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
names = ["asphalt", "grass", "cobblestone", "parking lot", "gravel"]
shares = ", ".join(f"{n} {100*v:.0f}%" for n, v in zip(names, s["class_time_share"]))
print(f"   {s['frames']} frames, {s['clips']} clips; time on terrain: {shares}")
PY
}

# upload NAME: POST the drive's bundle; the answer in $out/recording-NAME.json.
upload() {
  curl -fsS -X POST -H 'content-type: application/x-tar' --data-binary @"$out/sim-$1/bundle.tar" \
    "$url/v1/recordings" >"$out/recording-$1.json"
  json '"   POST /v1/recordings: "+d["id"]+", "+str(d["clips"])+" clips, "+str(d["frames"])+" frames"' <"$out/recording-$1.json"
}

# follow_job ID FILE: polls the job into FILE until it ends, its progress on one line; fails
# unless it succeeded, then prints its stage table.
follow_job() {
  local job="$1" file="$2" status
  while :; do
    curl -fsS "$url/v1/jobs/$job" >"$file"
    status="$(json 'd["status"]' <"$file")"
    printf '\r   %-9s %3.0f%%  %-60.60s' "$status" "$(json 'd["progress"]*100' <"$file")" "$(json 'd["message"] or ""' <"$file")"
    case "$status" in succeeded|failed|cancelled) break ;; esac
    sleep 1
  done
  echo
  [ "$status" = succeeded ] || { echo "   the job ended $status: $(json 'd["error"]' <"$file")"; exit 1; }
  "$py" -c 'import json,sys
for s in json.load(sys.stdin)["result"]["stages"]:
    print("   %-44s %7.1f s%s" % (s["name"], s["seconds"], " (reused)" if s.get("reused") else ""))' <"$file"
}

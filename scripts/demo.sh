#!/usr/bin/env bash
# `make demo`: start the service on the embedded SQLite, simulate a drive, upload it over
# HTTP like a robot would, preprocess it as a job, and show what the service reports. The
# service is left running; its URLs are printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=target/release/terrasense
out="${DEMO_OUT:-demo-out}"
port="${DEMO_PORT:-8080}"
minutes="${DEMO_MINUTES:-2}"
url="http://127.0.0.1:$port"
py=.venv/bin/python
mkdir -p "$out"

json() { "$py" -c "import json,sys; d=json.load(sys.stdin); print($1)"; }

# A server left by an earlier demo is stopped first; its data folder is started afresh.
if [ -f "$out/serve.pid" ] && kill -0 "$(cat "$out/serve.pid")" 2>/dev/null; then
  kill "$(cat "$out/serve.pid")"; sleep 1
fi
rm -rf "$out/data"
echo "== starting terrasense serve on $url (auth off: loopback only; log in $out/serve.log)"
nohup "$bin" serve --data-dir "$out/data" --bind "127.0.0.1:$port" --auth off --workers 1 >"$out/serve.log" 2>&1 &
echo $! >"$out/serve.pid"
for _ in $(seq 100); do curl -fsS "$url/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
curl -fsS "$url/readyz" >/dev/null || { echo "the service did not start; see $out/serve.log"; exit 1; }

echo "== simulating a ${minutes}-minute day drive (seed 7) into $out/sim-day"
"$bin" simulate --seed 7 --minutes "$minutes" --condition day --out "$out/sim-day" --dense-gt >"$out/sim-day.json"
"$py" - "$out/sim-day.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
names = ["asphalt", "grass", "cobblestone", "parking lot", "gravel"]
shares = ", ".join(f"{n} {100*v:.0f}%" for n, v in zip(names, s["class_time_share"]))
print(f"   {s['frames']} frames, {s['clips']} clips, {s['poses']} poses; time on terrain: {shares}")
PY

echo "== uploading $out/sim-day/bundle.tar to POST /v1/recordings"
curl -fsS -X POST -H 'content-type: application/x-tar' --data-binary @"$out/sim-day/bundle.tar" \
  "$url/v1/recordings" >"$out/recording.json"
json '"   recording "+d["id"]+": "+str(d["clips"])+" clips, "+str(d["frames"])+" frames, skipped "+json.dumps(d["skipped"])+", bev "+json.dumps(d["bev"])' <"$out/recording.json"
rec="$(json 'd["id"]' <"$out/recording.json")"
echo "   uploading the same archive again (a fleet retrying) answers $(curl -s -o /dev/null -w '%{http_code}' -X POST -H 'content-type: application/x-tar' --data-binary @"$out/sim-day/bundle.tar" "$url/v1/recordings") with the stored recording"

echo "== preprocessing it as a job (clips, spectrograms, BEV frames, robot path, patches)"
job="$(curl -fsS -X POST -H 'content-type: application/json' -d "{\"kind\":\"preprocess\",\"params\":{\"recording_id\":\"$rec\"}}" "$url/v1/jobs" | json 'd["id"]')"
while :; do
  curl -fsS "$url/v1/jobs/$job" >"$out/job.json"
  status="$(json 'd["status"]' <"$out/job.json")"
  printf '\r   job %s: %-9s %3.0f%%' "$job" "$status" "$(json 'd["progress"]*100' <"$out/job.json")"
  case "$status" in succeeded|failed|cancelled) break ;; esac
  sleep 0.5
done
echo
[ "$status" = succeeded ] || { echo "   the job ended $status: $(json 'd["error"]' <"$out/job.json")"; exit 1; }
json '"   "+", ".join(f"{k} {v}" for k, v in d["result"]["recordings"][0]["summary"].items() if k.startswith(("clips", "frames")))' <"$out/job.json"

echo "== pictures"
frame=$(( $(json 'd["frames"]' <"$out/recording.json") / 2 ))
curl -fsS "$url/v1/recordings/$rec/frames/$frame/bev.png?overlay=path" -o "$out/bev-path.png"
cp "$out/sim-day/bundle/frames/$(printf '%06d' "$frame").jpg" "$out/camera.jpg"
curl -fsS "$url/v1/recordings/$rec/clips/$((frame))/spectrogram.png" -o "$out/spectrogram.png"
echo "   $out/camera.jpg       frame $frame as the camera saw it"
echo "   $out/bev-path.png     the same frame in bird's-eye view, robot path tinted by clip"
echo "   $out/spectrogram.png  the sound of clip $frame"

cat <<TXT

The service is still running (pid $(cat "$out/serve.pid"), data in $out/data). Look at:
  $url/v1/recordings/$rec
  $url/v1/recordings/$rec/frames/$frame/bev.png?overlay=path
  $url/v1/jobs/$job
  $url/metrics      $url/openapi.yaml
Stop it with: kill \$(cat $out/serve.pid)      Start it again with:
  $bin serve --data-dir $out/data --bind 127.0.0.1:$port --auth off
TXT

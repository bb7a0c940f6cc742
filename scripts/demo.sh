#!/usr/bin/env bash
# `make demo`: the whole method end to end, as a robot fleet and a dashboard would use it.
# Starts the service on the embedded SQLite, simulates a day drive (training) and a dusk drive
# (held out), uploads both over HTTP, runs the `pipeline` job on the day drive, scores the
# results against the simulator's ground truth, plans a terrain-aware and a shortest route,
# and writes pictures. The service is left running; its URLs are printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=target/release/terrasense
out="${DEMO_OUT:-demo-out}"
port="${DEMO_PORT:-8080}"
minutes="${DEMO_MINUTES:-3}"
audio_epochs="${DEMO_AUDIO_EPOCHS:-100}"
seg_epochs="${DEMO_SEG_EPOCHS:-3}"
# Parameters of the pipeline's `cluster` stage, e.g. '{"kmeans":{"merge_by_look":false}}'.
cluster_params="${DEMO_CLUSTER_PARAMS:-{\}}"
url="http://127.0.0.1:$port"
py=.venv/bin/python
started=$(date +%s)
mkdir -p "$out"

. scripts/service-lib.sh
start_service "$port"

simulate day day 7 "$minutes"
upload day
# Dusk over another world: new terrain layout and the low light of the paper's dusk data.
simulate dusk dusk 8 "$minutes"
upload dusk
day="$(json 'd["id"]' <"$out/recording-day.json")"
dusk="$(json 'd["id"]' <"$out/recording-dusk.json")"

dataset="$(post /v1/datasets "{\"name\":\"demo day\",\"recording_ids\":[\"$day\"],\"num_classes\":5}" | json 'd["id"]')"
params="{\"embedding\":{\"train\":{\"epochs\":$audio_epochs}},\"cluster\":$cluster_params,\"segmentation\":{\"train\":{\"epochs\":$seg_epochs}}}"
echo "== POST /v1/jobs pipeline on dataset $dataset (audio epochs $audio_epochs, segmentation epochs $seg_epochs)"
job="$(post /v1/jobs "{\"kind\":\"pipeline\",\"dataset_id\":\"$dataset\",\"params\":$params}" | json 'd["id"]')"
follow_job "$job" "$out/pipeline.json"
clustering="$(json 'd["result"]["clustering_id"]' <"$out/pipeline.json")"
model="$(json 'd["result"]["segmentation_model_id"]' <"$out/pipeline.json")"
map="$(json 'd["result"]["map_id"]' <"$out/pipeline.json")"

echo "== scores against the simulator's ground truth"
echo "-- day drive (trained on): clips, masks, map"
"$bin" evaluate --gt "$out/sim-day/gt" --url "$url" --recording-id "$day" --clustering-id "$clustering" \
  --segmentation-model-id "$model" --map-id "$map" --json "$out/eval-day.json" | sed 's/^/   /'
echo "-- dusk drive (held out: never clustered or trained on): masks, clusters matched on the day drive"
"$bin" evaluate --gt "$out/sim-dusk/gt" --url "$url" --recording-id "$dusk" --clustering-id "$clustering" \
  --matching-gt "$out/sim-day/gt" --matching-recording-id "$day" --segmentation-model-id "$model" \
  --json "$out/eval-dusk.json" | grep -v -E '^ *(clip|clips|accuracy|NMI|cluster ->)' | sed 's/^/   /' || true

echo "== routes on the fused map"
echo "   (the clusters are named from the simulator's ground truth, standing in for the person who"
echo "    names them on a real fleet: each cluster gets the true class most of its day clips have)"
# An operator names the clusters after looking at them; the demo names them by the
# ground-truth matching of the day drive, then asks for costs by name.
"$py" - "$out" "$url" "$clustering" "$map" <<'PY'
import json, sys, urllib.request
out, url, clustering, map_id = sys.argv[1:]
ev = json.load(open(f"{out}/eval-day.json"))
classes = ev["classes"]
matching = ev["clips"]["all"]["matching"]["cluster_to_class"]
names = [classes[c] if c is not None else None for c in matching]
def call(method, path, body):
    req = urllib.request.Request(url + path, data=json.dumps(body).encode(), method=method,
                                 headers={"content-type": "application/json"})
    return json.load(urllib.request.urlopen(req))
call("PUT", f"/v1/clusterings/{clustering}/names", {"names": names})
print("   PUT /v1/clusterings/{id}/names:", ", ".join(f"{i}={n}" for i, n in enumerate(names)))
gt_costs = {"asphalt": 1.0, "parking_lot": 1.0, "cobblestone": 2.0, "gravel": 3.0, "grass": 5.0}
# The two poses of the drive farthest apart: a route across most of the mapped ground.
poses = [l.split() for l in open(f"{out}/sim-day/bundle/poses.tum") if not l.startswith("#")]
points = [(float(p[1]), float(p[2])) for p in poses[::30]]
start, goal = max(((a, b) for a in points for b in points),
                  key=lambda ab: (ab[0][0] - ab[1][0]) ** 2 + (ab[0][1] - ab[1][1]) ** 2)
start, goal = list(start), list(goal)
costs = {n: gt_costs[n] for n in names if n in gt_costs}
# Ground the robot never saw is left at the contract's default cost (10): unseen ground is a
# risk, so the route keeps to mapped ground unless leaving it saves ten times the distance.
aware = call("POST", "/v1/routes", {"map_id": map_id, "start": start, "goal": goal, "costs": costs})
shortest = call("POST", "/v1/routes", {"map_id": map_id, "start": start, "goal": goal,
                                      "costs": {**{n: 1.0 for n in names if n}, "unknown": 1.0}})
json.dump(aware, open(f"{out}/route-aware.json", "w"))
json.dump(shortest, open(f"{out}/route-shortest.json", "w"))
json.dump(gt_costs, open(f"{out}/gt-costs.json", "w"))
json.dump({"start": start, "goal": goal, "costs": costs}, open(f"{out}/route-request.json", "w"))
print(f"   terrain-aware route {aware['length_m']:.1f} m, shortest {shortest['length_m']:.1f} m")
PY
for kind in aware shortest; do
  "$bin" evaluate --gt "$out/sim-day/gt" --route-json "$out/route-$kind.json" --route-costs "$out/gt-costs.json" \
    --json "$out/eval-route-$kind.json" >/dev/null
done
"$py" - "$out" <<'PY'
import json, sys
out = sys.argv[1]
routes = {}
for kind in ["aware", "shortest"]:
    r = json.load(open(f"{out}/eval-route-{kind}.json"))["route"]
    routes[kind] = r["route_cost"]
    cost = "not traversable" if r["route_cost"] is None else f"{r['route_cost']:.1f}"
    ratio = "" if r["ratio"] is None else f" ({r['ratio']:.3f} x the ground-truth optimum {r['optimal_cost']:.1f})"
    print(f"   {kind:<9} route: ground-truth cost {cost}{ratio}")
aware, shortest = routes["aware"], routes["shortest"]
if aware is not None and shortest is not None:
    verdict = "cheaper" if aware < shortest else "dearer"
    print(f"   on the true map the terrain-aware route is {abs(1 - aware / shortest) * 100:.1f}% {verdict} than the shortest")
PY

echo "== pictures"
frame=$(( $(json 'd["frames"]' <"$out/recording-day.json") / 2 ))
curl -fsS "$url/v1/recordings/$day/frames/$frame/bev.png?overlay=path" -o "$out/day-bev-path.png"
curl -fsS "$url/v1/segmentation-models/$model/masks?recording_id=$day&frame_index=$frame&format=color" -o "$out/day-mask.png"
curl -fsS "$url/v1/segmentation-models/$model/masks?recording_id=$dusk&frame_index=$frame&format=color" -o "$out/dusk-mask.png"
curl -fsS "$url/v1/clusterings/$clustering/scatter.png" -o "$out/embedding-scatter.png"
curl -fsS "$url/v1/maps/$map/color.png" -o "$out/map.png"
"$py" - "$out" "$url" "$map" <<'PY'
import json, sys, urllib.request
out, url, map_id = sys.argv[1:]
req = json.load(open(f"{out}/route-request.json"))
for kind, costs in [("aware", req["costs"]), ("shortest", {"unknown": 1.0})]:
    body = {"map_id": map_id, "start": req["start"], "goal": req["goal"], "costs": costs}
    r = urllib.request.Request(f"{url}/v1/routes?render=png", data=json.dumps(body).encode(),
                               method="POST", headers={"content-type": "application/json"})
    open(f"{out}/map-route-{kind}.png", "wb").write(urllib.request.urlopen(r).read())
PY
cat <<TXT
   $out/day-bev-path.png          a day frame in bird's-eye view, the robot path tinted by clip
   $out/day-mask.png              the same frame segmented (color per cluster)
   $out/dusk-mask.png             a held-out dusk frame segmented
   $out/embedding-scatter.png     the audio embeddings (PCA) colored by cluster
   $out/map.png                   the fused terrain map
   $out/map-route-aware.png       the terrain-aware route on the map
   $out/map-route-shortest.png    the shortest route on the map

The demo took $(( $(date +%s) - started )) s. The service is still running (pid $(cat "$out/serve.pid"), data in $out/data):
  $url/v1/jobs/$job
  $url/v1/clusterings/$clustering/assignments
  $url/v1/segmentation-models/$model/masks?recording_id=$dusk&frame_index=$frame
  $url/v1/maps/$map        $url/v1/maps/$map/classes.png
  $url/metrics             $url/openapi.yaml
Stop it with: kill \$(cat $out/serve.pid)      Start it again with:
  $bin serve --data-dir $out/data --bind 127.0.0.1:$port --auth off
TXT

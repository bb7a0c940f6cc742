#!/usr/bin/env bash
# The `pipeline` job's benchmark (issue 12): a simulated day drive through the job with its
# DEFAULT parameters (`"params": {}`, what a user gets), timed stage by stage, with the peak RSS
# of the service process that ran it and the quality of the same run: clips, masks and map on
# the training drive, masks on a held-out day drive of another world of the same campus, so that
# speed is never bought with quality in silence.
#
#   BENCH_MINUTES=15 BENCH_SEED=1701 BENCH_CAMPUS=0 bash scripts/bench_pipeline.sh
#
# BENCH_DEVICE (auto, cpu or cuda; default cpu) is the service's `--device`.
# BENCH_UPDATE=1 then times the incremental `update` job (issue 12): the training world driven
# again at dusk, folded into the trained dataset (fine-tuning and the map fused anew), scored on
# a held-out dusk drive of the other world before and after, and on the day drives after.
# BENCH_ADAPT=1 does the same through adaptation as a service (issue 17): the dusk drive is
# uploaded with `?dataset_id=`, the `adapt` job it starts measures the drift (and, first, that
# of the held-out day drive, for comparison) and updates the model past the threshold.
# Writes $BENCH_OUT/summary.json (stages, peak RSS, scores) and prints a markdown table.
set -euo pipefail
cd "$(dirname "$0")/.."

bin="${BENCH_BIN:-target/release/terrasense}"
minutes="${BENCH_MINUTES:-15}"
seed="${BENCH_SEED:-1701}"
campus="${BENCH_CAMPUS:-0}"
out="${BENCH_OUT:-target/bench-pipeline-s$seed-c$campus-${minutes}min}"
port="${BENCH_PORT:-8191}"
params="${BENCH_PARAMS:-{\}}"
device="${BENCH_DEVICE:-cpu}"
export SERVE_ARGS="--device $device"
url="http://127.0.0.1:$port"
py=.venv/bin/python
mkdir -p "$out"

. scripts/service-lib.sh
start_service "$port"
trap 'kill "$(cat "$out/serve.pid")" 2>/dev/null || true' EXIT
pid="$(cat "$out/serve.pid")"

simulate train day "$seed" "$minutes" --campus "$campus"
simulate heldout day "$((seed + 1))" "$minutes" --campus "$campus"
upload train
upload heldout
train="$(json 'd["id"]' <"$out/recording-train.json")"
heldout="$(json 'd["id"]' <"$out/recording-heldout.json")"
rss_before_kib="$(awk '/^VmHWM:/ {print $2}' "/proc/$pid/status")"

dataset="$(post /v1/datasets "{\"name\":\"bench\",\"recording_ids\":[\"$train\"],\"num_classes\":5}" | json 'd["id"]')"
echo "== POST /v1/jobs pipeline, params $params"
job="$(post /v1/jobs "{\"kind\":\"pipeline\",\"dataset_id\":\"$dataset\",\"params\":$params}" | json 'd["id"]')"
follow_job "$job" "$out/pipeline.json"
# Read before the scoring below asks the service for masks, which would raise it.
rss_kib="$(awk '/^VmHWM:/ {print $2}' "/proc/$pid/status")"
clustering="$(json 'd["result"]["clustering_id"]' <"$out/pipeline.json")"
model="$(json 'd["result"]["segmentation_model_id"]' <"$out/pipeline.json")"
map="$(json 'd["result"]["map_id"]' <"$out/pipeline.json")"

echo "== scores against the simulator's ground truth"
"$bin" evaluate --gt "$out/sim-train/gt" --url "$url" --recording-id "$train" --clustering-id "$clustering" \
  --segmentation-model-id "$model" --map-id "$map" --json "$out/eval-train.json" >/dev/null
"$bin" evaluate --gt "$out/sim-heldout/gt" --url "$url" --recording-id "$heldout" --clustering-id "$clustering" \
  --matching-gt "$out/sim-train/gt" --matching-recording-id "$train" --segmentation-model-id "$model" \
  --json "$out/eval-heldout.json" >/dev/null

"$py" - "$out" "$minutes" "$seed" "$campus" "$rss_before_kib" "$rss_kib" "$(getconf _NPROCESSORS_ONLN)" "${OMP_NUM_THREADS:-unset}" "$device" <<'PY'
import json, os, sys
out, minutes, seed, campus, rss_before, rss, cores, omp, device = sys.argv[1:]
job = json.load(open(f"{out}/pipeline.json"))
train = json.load(open(f"{out}/eval-train.json"))
held = json.load(open(f"{out}/eval-heldout.json"))
stages = [(s["name"], s["seconds"]) for s in job["result"]["stages"]]
total = sum(s for _, s in stages)
summary = {
    "minutes": float(minutes), "seed": int(seed), "campus": int(campus),
    "device": device, "cores": int(cores), "omp_num_threads": omp, "load_average_at_end": os.getloadavg(),
    "stages": [{"name": n, "seconds": s} for n, s in stages], "total_seconds": total,
    "peak_rss_mib": int(rss) / 1024, "peak_rss_mib_before_job": int(rss_before) / 1024,
    "clip_accuracy": train["clips"]["all"]["accuracy"], "clip_nmi": train["clips"]["all"]["nmi"],
    "train_miou": train["masks"]["miou"], "heldout_miou": held["masks"]["miou"],
    "map_accuracy": train["map"]["accuracy"], "map_coverage": train["map"]["coverage"],
}
json.dump(summary, open(f"{out}/summary.json", "w"), indent=1)
print(f"\n{minutes}-minute day drive, seed {seed}, campus {campus}; device {device}, {cores} cores, "
      f"OMP_NUM_THREADS={omp}, load average at the end {summary['load_average_at_end'][0]:.1f}\n")
print("| stage | seconds |\n| --- | --- |")
for n, s in stages:
    print(f"| {n} | {s:.1f} |")
print(f"| **total** | **{total:.1f}** ({total / 60 / float(minutes):.2f} x the drive) |")
print(f"\npeak RSS of the service process: {summary['peak_rss_mib']:.0f} MiB "
      f"({summary['peak_rss_mib_before_job']:.0f} MiB before the job)")
print(f"quality: clips {100 * summary['clip_accuracy']:.1f} % / NMI {summary['clip_nmi']:.3f}; "
      f"masks mIoU {100 * summary['train_miou']:.1f} (training drive), "
      f"{100 * summary['heldout_miou']:.1f} (held-out drive); map {100 * summary['map_accuracy']:.1f} % "
      f"of known cells, coverage {100 * summary['map_coverage']:.1f} %")
PY

[ "${BENCH_UPDATE:-0}" = 1 ] || [ "${BENCH_ADAPT:-0}" = 1 ] || exit 0
simulate new dusk "$seed" "$minutes" --campus "$campus"
simulate heldout-dusk dusk "$((seed + 1))" "$minutes" --campus "$campus"
upload heldout-dusk
heldout_dusk="$(json 'd["id"]' <"$out/recording-heldout-dusk.json")"
if [ "${BENCH_ADAPT:-0}" = 1 ]; then
  # Adaptation as the service's own behaviour: first what the drift measure says of a day
  # drive of another world (threshold 1: measured, never adapted), then the dusk drive uploaded
  # to the trained dataset, which starts the `adapt` job itself.
  echo "== the drift of the held-out day drive (measured only)"
  job="$(post /v1/jobs "{\"kind\":\"adapt\",\"dataset_id\":\"$dataset\",\"params\":{\"recording_id\":\"$heldout\",\"threshold\":1.0,\"light_threshold\":1000.0}}" | json 'd["id"]')"
  follow_job "$job" "$out/drift-heldout-day.json"
  echo "== POST /v1/recordings?dataset_id=: the dusk drive to the trained dataset"
  curl -fsS -X POST -H 'content-type: application/x-tar' --data-binary @"$out/sim-new/bundle.tar" \
    "$url/v1/recordings?dataset_id=$dataset" >"$out/recording-new.json"
  job="$(json 'd["adapt_job_id"]' <"$out/recording-new.json")"
  follow_job "$job" "$out/update.json"
  "$py" - "$out" <<'PY'
import json, sys
out = sys.argv[1]
for name, file in [("held-out day drive", "drift-heldout-day"), ("dusk drive", "update")]:
    r = json.load(open(f"{out}/{file}.json"))["result"]
    d = r["drift"]
    print(f"   {name}: mean confidence {d['confidence']:.3f} against {d['reference_confidence']:.3f}, "
          f"drop {d['drop']:.3f} (threshold {d['threshold']:.3f}); light change {d['light_change']:.2f} "
          f"(threshold {d['light_threshold']:.1f}): {'adapted' if r['adapted'] else 'not adapted'}")
PY
  if [ "$(json 'd["result"]["adapted"]' <"$out/update.json")" = True ]; then
    updated="$(json 'd["result"]["segmentation_model_id"]' <"$out/update.json")"
    updated_map="$(json 'd["result"]["map_id"]' <"$out/update.json")"
  else
    updated="$model"; updated_map="$map"
  fi
else
  upload new
  new="$(json 'd["id"]' <"$out/recording-new.json")"
  echo "== POST /v1/jobs update: the dusk drive into the trained dataset, default parameters"
  job="$(post /v1/jobs "{\"kind\":\"update\",\"dataset_id\":\"$dataset\",\"params\":{\"recording_ids\":[\"$new\"]}}" | json 'd["id"]')"
  follow_job "$job" "$out/update.json"
  updated="$(json 'd["result"]["segmentation_model_id"]' <"$out/update.json")"
  updated_map="$(json 'd["result"]["map_id"]' <"$out/update.json")"
fi
echo "== scores of the model before and after the update"
score() { # score NAME GT RECORDING MODEL [evaluate options...]
  local name="$1" gt="$2" recording="$3" scored_model="$4"
  shift 4
  "$bin" evaluate --gt "$out/$gt/gt" --url "$url" --recording-id "$recording" --clustering-id "$clustering" \
    --matching-gt "$out/sim-train/gt" --matching-recording-id "$train" --segmentation-model-id "$scored_model" \
    "$@" --json "$out/eval-$name.json" >/dev/null
}
score heldout-dusk-before sim-heldout-dusk "$heldout_dusk" "$model"
score heldout-dusk-after sim-heldout-dusk "$heldout_dusk" "$updated"
score heldout-after sim-heldout "$heldout" "$updated"
score train-after sim-train "$train" "$updated" --map-id "$updated_map"
"$py" - "$out" <<'PY'
import json, sys
out = sys.argv[1]
load = lambda name: json.load(open(f"{out}/{name}.json"))
job = load("update")["result"]
before, after = load("eval-heldout-dusk-before"), load("eval-heldout-dusk-after")
summary = {
    "seconds": job["seconds"], "stages": job["stages"],
    "heldout_dusk_miou_before": before["masks"]["miou"], "heldout_dusk_miou_after": after["masks"]["miou"],
    "heldout_day_miou_after": load("eval-heldout-after")["masks"]["miou"],
    "map_accuracy_after": load("eval-train-after")["map"]["accuracy"],
    "map_coverage_after": load("eval-train-after")["map"]["coverage"],
}
json.dump(summary, open(f"{out}/update-summary.json", "w"), indent=1)
print("\n| update stage | seconds |\n| --- | --- |")
for s in job["stages"]:
    print(f"| {s['name']} | {s['seconds']:.1f} |")
print(f"| **total** | **{job['seconds']:.1f}** |")
print(f"\nheld-out dusk mIoU {100 * summary['heldout_dusk_miou_before']:.1f} before, "
      f"{100 * summary['heldout_dusk_miou_after']:.1f} after; held-out day mIoU after "
      f"{100 * summary['heldout_day_miou_after']:.1f}; map after {100 * summary['map_accuracy_after']:.1f} % "
      f"of known cells, coverage {100 * summary['map_coverage_after']:.1f} %")
PY

# With BENCH_ADAPT=1, the same update again from the same model as updates ran before the
# twenty-second session (no replay of the dataset's frames, the model's own learning rate
# 0.001), so what the defaults buy is measured side by side.
[ "${BENCH_ADAPT:-0}" = 1 ] && [ "$updated" != "$model" ] || exit 0
new="$(json 'd["id"]' <"$out/recording-new.json")"
echo "== POST /v1/jobs update without replay at the full learning rate, for comparison"
job="$(post /v1/jobs "{\"kind\":\"update\",\"dataset_id\":\"$dataset\",\"params\":{\"recording_ids\":[\"$new\"],\"segmentation_model_id\":\"$model\",\"replay\":0,\"lr\":0.001}}" | json 'd["id"]')"
follow_job "$job" "$out/update-no-replay.json"
alone="$(json 'd["result"]["segmentation_model_id"]' <"$out/update-no-replay.json")"
score heldout-dusk-no-replay sim-heldout-dusk "$heldout_dusk" "$alone"
score heldout-no-replay sim-heldout "$heldout" "$alone"
"$py" - "$out" <<'PY'
import json, sys
out = sys.argv[1]
miou = lambda name: 100 * json.load(open(f"{out}/eval-{name}.json"))["masks"]["miou"]
before_day = json.load(open(f"{out}/summary.json"))["heldout_miou"] * 100
print("\n| held-out mIoU | before | adapted (defaults: lr a tenth, replay 1) | adapted with replay 0, lr 0.001 (before) |\n| --- | --- | --- | --- |")
print(f"| dusk drive | {miou('heldout-dusk-before'):.1f} | {miou('heldout-dusk-after'):.1f} | {miou('heldout-dusk-no-replay'):.1f} |")
print(f"| day drive | {before_day:.1f} | {miou('heldout-after'):.1f} | {miou('heldout-no-replay'):.1f} |")
PY

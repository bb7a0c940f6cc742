#!/usr/bin/env bash
# `make bench` (all but `pipeline`, which takes about 20 minutes) or
# `make bench BENCH="stft preprocess pipeline"`: the benchmarks behind docs/benchmarks.md. Each prints its figures; copy them into the doc with the date and machine.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release/terrasense
sim="${BENCH_SIM_DIR:-/tmp/terrasense-bench-sim10}"

simulate_10min() {
  [ -f "$sim/bundle.tar" ] || "$bin" simulate --seed 101 --minutes 10 --condition day --out "$sim" >/dev/null
}

for bench in ${BENCH:-simulate stft preprocess ingest jobs planning}; do
  echo "== $bench"
  case "$bench" in
    simulate) rm -rf "$sim"; /usr/bin/time -f '%e s wall, %U s user' "$bin" simulate --seed 101 --minutes 10 --condition day --out "$sim" | tail -1 ;;
    stft) bash scripts/bench_stft.sh ;;
    preprocess) simulate_10min; cargo bench --bench preprocess -- "$sim/bundle" ;;
    ingest) "$bin" bench-ingest --minutes 10 --runs 5 --big-mib 1024 ;;
    jobs) command -v wrk >/dev/null || apt-get install -y wrk >/dev/null; bash scripts/bench_jobs.sh 10 1 16 64 ;;
    pipeline) OMP_NUM_THREADS=1 bash scripts/bench_pipeline.sh ;;
    planning) .venv/bin/python -c 'import skimage' 2>/dev/null || .venv/bin/pip install --quiet scikit-image
              OMP_NUM_THREADS=1 .venv/bin/python scripts/bench_planning.py --size 2000 --runs 5 ;;
    *) echo "unknown benchmark $bench"; exit 2 ;;
  esac
done

#!/usr/bin/env bash
# Segmentation inference speed, tch against PyTorch eager on the same weights, alternated,
# 1 and 2 threads, 5 rounds (docs/benchmarks.md, "Segmentation").
set -euo pipefail
cd "$(dirname "$0")/.."
export VIRTUAL_ENV=$PWD/.venv PATH=$PWD/.venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 OMP_NUM_THREADS=1
OUT=target/seg-bench
cargo bench -q --profile dev --bench segmentation -- --threads 1 --runs 5 --out $OUT >/dev/null
BIN=$(ls -t target/debug/deps/segmentation-* | grep -v '\.d$' | head -1)
for round in 1 2 3 4 5; do
  for t in 1 2; do
    echo "round $round load $(cut -d' ' -f1 /proc/loadavg)"
    OMP_NUM_THREADS=$t "$BIN" --threads $t --runs 20
    OMP_NUM_THREADS=$t python scripts/segmentation_reference.py --dir $OUT --threads $t --runs 20
  done
done

#!/usr/bin/env bash
# SE-R training speed, tch against PyTorch eager, alternated, 1 and 2 threads, 3 rounds
# (docs/benchmarks.md, "Audio embedding training").
set -euo pipefail
cd "$(dirname "$0")/.."
export VIRTUAL_ENV=$PWD/.venv PATH=$PWD/.venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 OMP_NUM_THREADS=1
for round in 1 2 3; do
  for t in 1 2; do
    echo "round $round load $(cut -d' ' -f1 /proc/loadavg)"
    EMBED_BENCH_THREADS=$t cargo test -q --test embedding default_size -- --ignored --nocapture 2>&1 | grep "SE-R"
    OMP_NUM_THREADS=$t python scripts/embedding_reference.py --threads $t
  done
done

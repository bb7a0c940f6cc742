#!/usr/bin/env bash
# SE-R training speed, tch against PyTorch eager on the same 64 x 42 mel input (the default),
# alternated, 1 and 2 threads, ROUNDS rounds (default 5); medians in docs/embedding.md.
# Each line is triplets/s per epoch; the first epoch includes warm-up (and, in Rust, the mel
# pooling), so compare the medians of the later epochs.
set -euo pipefail
cd "$(dirname "$0")/.."
export VIRTUAL_ENV=$PWD/.venv PATH=$PWD/.venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 OMP_NUM_THREADS=1
cargo test -q --test embedding --no-run 2>/dev/null
for round in $(seq 1 "${ROUNDS:-5}"); do
  for t in 1 2; do
    echo "round $round threads $t load $(cut -d' ' -f1 /proc/loadavg)"
    EMBED_BENCH_THREADS=$t cargo test -q --test embedding default_size -- --ignored --nocapture 2>&1 | grep "SE-R"
    OMP_NUM_THREADS=$t python scripts/embedding_reference.py --threads "$t" --bands 64
  done
done

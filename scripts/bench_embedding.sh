#!/usr/bin/env bash
# SE-R training speed, tch against PyTorch eager on the same 64 x 42 mel input (the default),
# alternated, 1 and 2 threads (THREADS, default "1 2"), ROUNDS rounds (default 5), each recipe
# of RECONSTRUCT (default "anchors all": the decoder on the anchors, the default, or on every
# triplet member); medians in docs/embedding.md.
# Each line is triplets/s per epoch; the first epoch includes warm-up (and, in Rust, the mel
# pooling), so compare the medians of the later epochs.
set -euo pipefail
cd "$(dirname "$0")/.."
export VIRTUAL_ENV=$PWD/.venv PATH=$PWD/.venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 OMP_NUM_THREADS=1
cargo test -q --test embedding --no-run 2>/dev/null
for round in $(seq 1 "${ROUNDS:-5}"); do
  for t in ${THREADS:-1 2}; do
    for r in ${RECONSTRUCT:-anchors all}; do
      echo "round $round threads $t reconstruct $r load $(cut -d' ' -f1 /proc/loadavg)"
      EMBED_BENCH_THREADS=$t EMBED_BENCH_RECONSTRUCT=$r cargo test -q --test embedding default_size -- --ignored --nocapture 2>&1 | grep "SE-R"
      OMP_NUM_THREADS=$t python scripts/embedding_reference.py --threads "$t" --bands 64 --reconstruct "$r"
    done
  done
done

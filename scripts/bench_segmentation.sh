#!/usr/bin/env bash
# Segmentation speed, tch against PyTorch eager on the same weights, alternated
# (docs/benchmarks.md, "Segmentation"). MODE=inference (default): one 200 × 200 frame at a
# time, 1 and 2 threads. MODE=training: batches of 8 frames with the stem and 3 blocks frozen,
# tch (channels-last) against PyTorch eager in its default NCHW and channels-last, 1 thread.
# MODE=architectures: the three networks of docs/segmentation.md side by side, 1 thread.
# ROUNDS rounds (5).
set -euo pipefail
cd "$(dirname "$0")/.."
export VIRTUAL_ENV=$PWD/.venv PATH=$PWD/.venv/bin:$PATH LIBTORCH_USE_PYTORCH=1 OMP_NUM_THREADS=1
OUT=target/seg-bench
MODE="${MODE:-inference}"
ROUNDS="${ROUNDS:-5}"
BIN=$(cargo bench --profile dev --bench segmentation --no-run 2>&1 | sed -n 's/.*Executable .*(\(.*\))$/\1/p')
"$BIN" --threads 1 --runs 5 --out $OUT >/dev/null
for round in $(seq "$ROUNDS"); do
  case "$MODE" in
    inference)
      for t in 1 2; do
        echo "round $round load $(cut -d' ' -f1 /proc/loadavg)"
        OMP_NUM_THREADS=$t "$BIN" --threads $t --runs 20
        OMP_NUM_THREADS=$t python scripts/segmentation_reference.py --dir $OUT --threads $t --runs 20
      done ;;
    training)
      echo "round $round load $(cut -d' ' -f1 /proc/loadavg)"
      "$BIN" --threads 1 --runs 6 --train-frozen 3
      python scripts/segmentation_reference.py --dir $OUT --threads 1 --runs 12 --train
      python scripts/segmentation_reference.py --dir $OUT --threads 1 --runs 12 --train --channels-last ;;
    architectures)
      echo "round $round load $(cut -d' ' -f1 /proc/loadavg)"
      "$BIN" --threads 1 --runs 20 --architectures skip-decoder,deeplabv3-plus,fast-scnn ;;
    *) echo "MODE is inference, training or architectures, not $MODE" >&2; exit 2 ;;
  esac
done

#!/usr/bin/env bash
# Issue 12's GPU check: the `pipeline` job (default parameters) on a simulated 3-minute drive on
# CUDA and then on the CPU, the same drives and seeds, through scripts/bench_pipeline.sh; prints
# both stage tables and the quality side by side, and fails unless the two agree within the
# tolerances below. cuDNN's kernels are not bitwise deterministic and sum in other orders than
# the CPU's, so the two runs are compared on what the method delivers, not on weights:
#   clip accuracy within 3 points, held-out mIoU within 5 points, map accuracy within 3 points.
# Run it unchanged on any CUDA machine with the project set up (`make setup`; the release build
# is made here when missing):
#   bash scripts/gpu-check.sh            # GPU_CHECK_MINUTES=3 GPU_CHECK_SEED=1711
set -euo pipefail
cd "$(dirname "$0")/.."

minutes="${GPU_CHECK_MINUTES:-3}"
seed="${GPU_CHECK_SEED:-1711}"
out="${GPU_CHECK_OUT:-target/gpu-check}"
export LIBTORCH_USE_PYTORCH=1 VIRTUAL_ENV="$PWD/.venv" PATH="$PWD/.venv/bin:$PATH"
[ -x target/release/terrasense ] || make release
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

for device in cuda cpu; do
  echo "== the pipeline on $device"
  BENCH_DEVICE=$device BENCH_MINUTES=$minutes BENCH_SEED=$seed BENCH_OUT="$out/$device" \
    BENCH_PORT=$([ "$device" = cuda ] && echo 8195 || echo 8196) OMP_NUM_THREADS=1 \
    bash scripts/bench_pipeline.sh | grep -v '^   running'
done

.venv/bin/python - "$out" <<'PY'
import json, sys
out = sys.argv[1]
cuda, cpu = (json.load(open(f"{out}/{d}/summary.json")) for d in ("cuda", "cpu"))
print("\n| stage | CUDA (s) | CPU (s) | CPU / CUDA |\n| --- | --- | --- | --- |")
for a, b in zip(cuda["stages"], cpu["stages"]):
    print(f"| {a['name']} | {a['seconds']:.1f} | {b['seconds']:.1f} | {b['seconds'] / max(a['seconds'], 1e-9):.1f} |")
print(f"| total | {cuda['total_seconds']:.1f} | {cpu['total_seconds']:.1f} | "
      f"{cpu['total_seconds'] / cuda['total_seconds']:.1f} |")
tolerance = {"clip_accuracy": 0.03, "heldout_miou": 0.05, "map_accuracy": 0.03}
failed = []
print("\n| figure | CUDA | CPU | tolerance |\n| --- | --- | --- | --- |")
for key in ["clip_accuracy", "clip_nmi", "train_miou", "heldout_miou", "map_accuracy", "map_coverage"]:
    tol = tolerance.get(key)
    print(f"| {key} | {cuda[key]:.4f} | {cpu[key]:.4f} | {'' if tol is None else tol} |")
    if tol is not None and abs(cuda[key] - cpu[key]) > tol:
        failed.append(key)
print(f"\npeak RSS: CUDA run {cuda['peak_rss_mib']:.0f} MiB, CPU run {cpu['peak_rss_mib']:.0f} MiB")
if failed:
    sys.exit(f"CUDA and CPU disagree beyond the tolerance on: {', '.join(failed)}")
print("CUDA and CPU agree within the tolerances.")
PY

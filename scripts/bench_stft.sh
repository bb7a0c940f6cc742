#!/usr/bin/env bash
# STFT of 10 minutes of 44.1 kHz audio: terrasense (realfft) against scipy.signal.stft,
# one thread each, runs alternated, medians reported (shared/NOTES.md on benchmark noise).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 RAYON_NUM_THREADS=1
runs="${RUNS:-7}"
tmp="$(mktemp -d)"; trap 'rm -rf "$tmp"' EXIT
.venv/bin/python scripts/bench_stft.py --write 600 "$tmp/samples.f32"
cargo build --release --bench stft -q 2>/dev/null || cargo build --release --bench stft
bench="$(ls -t target/release/deps/stft-* | grep -v '\.d$' | head -1)"
for i in $(seq "$runs"); do
  taskset -c 0 "$bench" "$tmp/samples.f32" >>"$tmp/rust.jsonl"
  taskset -c 0 .venv/bin/python scripts/bench_stft.py "$tmp/samples.f32" >>"$tmp/py.jsonl"
done
.venv/bin/python - "$tmp/rust.jsonl" "$tmp/py.jsonl" <<'PY'
import json, statistics, sys
rs = [json.loads(l)["seconds"] for l in open(sys.argv[1])]
py = [json.loads(l)["seconds"] for l in open(sys.argv[2])]
pd = [json.loads(l)["seconds_rfft"] for l in open(sys.argv[2])]
r, p, d = statistics.median(rs), statistics.median(py), statistics.median(pd)
print(f"terrasense          median {r:.3f} s  runs {rs}")
print(f"scipy.signal.stft   median {p:.3f} s  runs {py}")
print(f"scipy.fft.rfft      median {d:.3f} s  runs {pd}")
print(f"speed-up vs scipy.signal.stft: {p / r:.2f}x, vs framed scipy.fft.rfft: {d / r:.2f}x")
PY

"""Peer of benches/stft.rs: the same power STFT (periodic Hann, n_fft 1024, hop 512, no
padding) of the same samples with scipy.signal.stft, timing only the transform and |X|^2.
With --write N it first writes N seconds of deterministic noise at 44.1 kHz as raw f32."""
import json
import sys
import time

import numpy as np
from scipy import signal

if sys.argv[1] == "--write":
    seconds, path = float(sys.argv[2]), sys.argv[3]
    rng = np.random.default_rng(7)
    rng.standard_normal(int(seconds * 44100), dtype=np.float32).__mul__(0.1).astype("<f4").tofile(path)
    sys.exit(0)

from numpy.lib.stride_tricks import sliding_window_view
import scipy.fft

x = np.fromfile(sys.argv[1], dtype="<f4")
start = time.perf_counter()
_, _, z = signal.stft(x, fs=44100, window="hann", nperseg=1024, noverlap=512, boundary=None, padded=False, scaling="psd")
power = np.abs(z) ** 2
seconds = time.perf_counter() - start
# A second, leaner peer: the same frames through scipy.fft.rfft directly (pocketfft, f32).
window = signal.get_window("hann", 1024).astype(np.float32)
start = time.perf_counter()
frames = sliding_window_view(x, 1024)[::512] * window
power_direct = np.abs(scipy.fft.rfft(frames, axis=1)) ** 2
seconds_direct = time.perf_counter() - start
print(json.dumps({"impl": "scipy", "seconds": round(seconds, 4), "seconds_rfft": round(seconds_direct, 4),
                  "frames": power.shape[1], "bins": power.shape[0]}))

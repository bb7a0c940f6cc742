//! Log-power spectrograms of audio clips by short-time Fourier transform.
//!
//! Parameters are given for the reference rate of 44.1 kHz (Hann, n_fft 1024, hop 512: 23 ms
//! windows, 11.6 ms steps). Audio at another rate is not resampled: the window and hop are
//! scaled to the same durations, and each frame's power spectrum is interpolated linearly onto
//! the reference frequency grid (k · 44100 / n_fft Hz), zero above the source's Nyquist
//! frequency. So every rate gives spectrograms of the same shape, over the same times and
//! frequencies.

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};
use serde::{Deserialize, Serialize};

/// The rate the STFT parameters are stated for.
pub const REFERENCE_RATE_HZ: u32 = 44_100;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Window {
    Hann,
    Hamming,
    Rectangular,
}

/// STFT parameters, stated for [`REFERENCE_RATE_HZ`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StftParams {
    pub window: Window,
    pub n_fft: usize,
    pub hop: usize,
    /// Number of mel bands (Slaney-style triangular filters between 0 Hz and Nyquist);
    /// `None` keeps the n_fft/2 + 1 linear bins.
    pub mel_bands: Option<usize>,
    /// Floor added before the logarithm, in power units (samples in [-1, 1]).
    pub log_floor: f32,
}

impl Default for StftParams {
    fn default() -> Self {
        Self {
            window: Window::Hann,
            n_fft: 1024,
            hop: 512,
            mel_bands: None,
            log_floor: 1e-10,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StftParamsError {
    #[error("n_fft must be a power of two between 16 and 65536, found {0}")]
    NFft(usize),
    #[error("hop must be between 1 and n_fft ({n_fft}), found {hop}")]
    Hop { hop: usize, n_fft: usize },
    #[error("mel_bands must be between 1 and n_fft / 2 + 1 ({max}), found {found}")]
    MelBands { found: usize, max: usize },
    #[error("log_floor must be a positive finite number")]
    LogFloor,
}

impl StftParams {
    pub fn validate(&self) -> Result<(), StftParamsError> {
        if !(16..=65_536).contains(&self.n_fft) || !self.n_fft.is_power_of_two() {
            return Err(StftParamsError::NFft(self.n_fft));
        }
        if self.hop == 0 || self.hop > self.n_fft {
            return Err(StftParamsError::Hop {
                hop: self.hop,
                n_fft: self.n_fft,
            });
        }
        let max = self.n_fft / 2 + 1;
        if let Some(m) = self.mel_bands {
            if m == 0 || m > max {
                return Err(StftParamsError::MelBands { found: m, max });
            }
        }
        if !(self.log_floor.is_finite() && self.log_floor > 0.0) {
            return Err(StftParamsError::LogFloor);
        }
        Ok(())
    }

    /// Output bands per frame.
    pub fn num_bands(&self) -> usize {
        self.mel_bands.unwrap_or(self.n_fft / 2 + 1)
    }
}

/// A spectrogram, frequency-major: `data[band * frames + frame]` (the layout of a 1 × F × T
/// image for the conv encoder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spectrogram {
    pub bands: usize,
    pub frames: usize,
    pub data: Vec<f32>,
}

impl Spectrogram {
    pub fn at(&self, band: usize, frame: usize) -> f32 {
        self.data[band * self.frames + frame]
    }
}

/// A planned STFT for one sample rate: reusable across clips (plans and buffers are made once).
pub struct Stft {
    params: StftParams,
    n_fft: usize,
    hop: usize,
    window: Vec<f32>,
    fft: Arc<dyn RealToComplex<f32>>,
    /// (N_ref / N_src)²: a tone of a given amplitude has the same power at every rate.
    power_scale: f32,
    /// For each reference bin, the source bin pair and weight; `None` above Nyquist.
    resample: Option<Vec<Option<(usize, f32)>>>,
    mel: Option<Vec<Vec<(usize, f32)>>>,
}

impl Stft {
    /// Plans the STFT for audio at `sample_rate`; `params` must be valid.
    pub fn new(params: &StftParams, sample_rate: u32) -> Result<Self, StftParamsError> {
        params.validate()?;
        let scale = sample_rate as f64 / REFERENCE_RATE_HZ as f64;
        let n_fft = ((params.n_fft as f64 * scale).round() as usize).max(2);
        let hop = ((params.hop as f64 * scale).round() as usize).max(1);
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(n_fft);
        let resample =
            (n_fft != params.n_fft).then(|| frequency_map(params.n_fft, n_fft, sample_rate));
        let mel = params.mel_bands.map(|m| mel_filters(m, params.n_fft));
        let power_scale = (params.n_fft as f32 / n_fft as f32).powi(2);
        Ok(Self {
            params: params.clone(),
            n_fft,
            hop,
            window: window(params.window, n_fft),
            fft,
            power_scale,
            resample,
            mel,
        })
    }

    /// Frames of a clip of `num_samples`: windows that fit entirely (no padding).
    pub fn num_frames(&self, num_samples: usize) -> usize {
        if num_samples < self.n_fft {
            0
        } else {
            1 + (num_samples - self.n_fft) / self.hop
        }
    }

    /// The power spectrogram |X|² (linear, reference bins), frequency-major.
    pub fn power(&self, samples: &[f32]) -> Spectrogram {
        let frames = self.num_frames(samples.len());
        let ref_bins = self.params.n_fft / 2 + 1;
        let mut data = vec![0.0f32; ref_bins * frames];
        let mut input = self.fft.make_input_vec();
        let mut output = self.fft.make_output_vec();
        let mut scratch = self.fft.make_scratch_vec();
        let mut power = vec![0.0f32; output.len()];
        for frame in 0..frames {
            let chunk = &samples[frame * self.hop..frame * self.hop + self.n_fft];
            for ((x, &s), &w) in input.iter_mut().zip(chunk).zip(&self.window) {
                *x = s * w;
            }
            // Lengths match the plan, so this cannot fail.
            let _ = self
                .fft
                .process_with_scratch(&mut input, &mut output, &mut scratch);
            for (p, c) in power.iter_mut().zip(&output) {
                *p = c.norm_sqr() * self.power_scale;
            }
            match &self.resample {
                None => {
                    for (bin, &p) in power.iter().enumerate() {
                        data[bin * frames + frame] = p;
                    }
                }
                Some(map) => {
                    for (bin, entry) in map.iter().enumerate() {
                        if let Some((k, w)) = *entry {
                            data[bin * frames + frame] = power[k] * (1.0 - w) + power[k + 1] * w;
                        }
                    }
                }
            }
        }
        Spectrogram {
            bands: ref_bins,
            frames,
            data,
        }
    }

    /// The log-power spectrogram, on mel bands if configured: ln(power + floor).
    pub fn log_power(&self, samples: &[f32]) -> Spectrogram {
        let linear = self.power(samples);
        let banded = match &self.mel {
            None => linear,
            Some(filters) => apply_filters(&linear, filters),
        };
        let floor = self.params.log_floor;
        Spectrogram {
            data: banded.data.iter().map(|&p| (p + floor).ln()).collect(),
            ..banded
        }
    }
}

fn window(kind: Window, n: usize) -> Vec<f32> {
    // Periodic windows (as scipy's get_window default), which sum evenly under 50% overlap.
    let phase = |i: usize| 2.0 * std::f64::consts::PI * i as f64 / n as f64;
    (0..n)
        .map(|i| match kind {
            Window::Hann => 0.5 - 0.5 * phase(i).cos(),
            Window::Hamming => 0.54 - 0.46 * phase(i).cos(),
            Window::Rectangular => 1.0,
        } as f32)
        .collect()
}

/// Reference bin k sits at f = k·R_ref/N_ref Hz, which is source bin f·N_src/R_src.
fn frequency_map(
    ref_n_fft: usize,
    src_n_fft: usize,
    sample_rate: u32,
) -> Vec<Option<(usize, f32)>> {
    let src_last = src_n_fft / 2;
    let ratio =
        (REFERENCE_RATE_HZ as f64 / ref_n_fft as f64) * (src_n_fft as f64 / sample_rate as f64);
    (0..=ref_n_fft / 2)
        .map(|k| {
            let pos = k as f64 * ratio;
            if pos > src_last as f64 {
                None
            } else {
                let lower = (pos.floor() as usize).min(src_last.saturating_sub(1));
                Some((lower, (pos - lower as f64) as f32))
            }
        })
        .collect()
}

fn hz_to_mel(hz: f64) -> f64 {
    2595.0 * (1.0 + hz / 700.0).log10()
}

fn mel_to_hz(mel: f64) -> f64 {
    700.0 * (10f64.powf(mel / 2595.0) - 1.0)
}

/// Triangular mel filters over the reference bins, area-normalised (Slaney), as sparse rows.
fn mel_filters(bands: usize, n_fft: usize) -> Vec<Vec<(usize, f32)>> {
    let nyquist = REFERENCE_RATE_HZ as f64 / 2.0;
    let top = hz_to_mel(nyquist);
    let edges: Vec<f64> = (0..bands + 2)
        .map(|i| mel_to_hz(top * i as f64 / (bands + 1) as f64))
        .collect();
    let bin_hz = REFERENCE_RATE_HZ as f64 / n_fft as f64;
    (0..bands)
        .map(|b| {
            let (lo, mid, hi) = (edges[b], edges[b + 1], edges[b + 2]);
            let norm = 2.0 / (hi - lo);
            (0..=n_fft / 2)
                .filter_map(|k| {
                    let f = k as f64 * bin_hz;
                    let w = if f <= lo || f >= hi {
                        0.0
                    } else if f <= mid {
                        (f - lo) / (mid - lo)
                    } else {
                        (hi - f) / (hi - mid)
                    };
                    (w > 0.0).then_some((k, (w * norm) as f32))
                })
                .collect()
        })
        .collect()
}

fn apply_filters(linear: &Spectrogram, filters: &[Vec<(usize, f32)>]) -> Spectrogram {
    let frames = linear.frames;
    let mut data = vec![0.0f32; filters.len() * frames];
    for (band, row) in filters.iter().enumerate() {
        for &(bin, w) in row {
            let src = &linear.data[bin * frames..(bin + 1) * frames];
            for (d, &s) in data[band * frames..(band + 1) * frames].iter_mut().zip(src) {
                *d += w * s;
            }
        }
    }
    Spectrogram {
        bands: filters.len(),
        frames,
        data,
    }
}

/// Per-band sums over spectrogram frames: the sufficient statistics of [`NormStats`]. The
/// preprocessing stage stores them per recording, so a dataset's statistics are the exact
/// merge of its recordings'.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BandMoments {
    /// Frames counted (per band: every band sees every frame).
    pub count: u64,
    pub sum: Vec<f64>,
    pub sum_sq: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("spectrograms with {found} bands cannot join statistics over {expected} bands")]
pub struct BandMismatch {
    pub expected: usize,
    pub found: usize,
}

impl BandMoments {
    pub fn add(&mut self, s: &Spectrogram) -> Result<(), BandMismatch> {
        self.ensure_bands(s.bands)?;
        for band in 0..s.bands {
            for &v in &s.data[band * s.frames..(band + 1) * s.frames] {
                self.sum[band] += v as f64;
                self.sum_sq[band] += (v as f64) * (v as f64);
            }
        }
        self.count += s.frames as u64;
        Ok(())
    }

    pub fn merge(&mut self, other: &BandMoments) -> Result<(), BandMismatch> {
        if other.count == 0 {
            return Ok(());
        }
        self.ensure_bands(other.sum.len())?;
        for (a, b) in self.sum.iter_mut().zip(&other.sum) {
            *a += b;
        }
        for (a, b) in self.sum_sq.iter_mut().zip(&other.sum_sq) {
            *a += b;
        }
        self.count += other.count;
        Ok(())
    }

    fn ensure_bands(&mut self, bands: usize) -> Result<(), BandMismatch> {
        if self.count == 0 && self.sum.is_empty() {
            self.sum = vec![0.0; bands];
            self.sum_sq = vec![0.0; bands];
        }
        if self.sum.len() != bands {
            return Err(BandMismatch {
                expected: self.sum.len(),
                found: bands,
            });
        }
        Ok(())
    }

    /// Mean and standard deviation per band; `None` before any frame was counted.
    pub fn stats(&self) -> Option<NormStats> {
        if self.count == 0 {
            return None;
        }
        let n = self.count as f64;
        let mean = self.sum.iter().map(|s| (s / n) as f32).collect();
        let std = self
            .sum
            .iter()
            .zip(&self.sum_sq)
            .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0).sqrt().max(1e-6)) as f32)
            .collect();
        Some(NormStats { mean, std })
    }
}

/// Per-band mean and standard deviation over a dataset's spectrograms, stored with the model
/// that was trained on them, so that inference normalises exactly as training did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl NormStats {
    /// Fits the statistics; `None` when there is no frame or the band counts differ.
    pub fn fit<'a>(spectrograms: impl IntoIterator<Item = &'a Spectrogram>) -> Option<Self> {
        let mut moments = BandMoments::default();
        for s in spectrograms {
            moments.add(s).ok()?;
        }
        moments.stats()
    }

    /// Normalises in place: (x − mean) / std per band.
    pub fn apply(&self, s: &mut Spectrogram) {
        for band in 0..s.bands.min(self.mean.len()) {
            let (m, inv) = (self.mean[band], 1.0 / self.std[band]);
            for v in &mut s.data[band * s.frames..(band + 1) * s.frames] {
                *v = (*v - m) * inv;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct DFT power in f64: |Σ x[n] w[n] e^{−2πikn/N}|².
    fn dft_power(frame: &[f64], window: &[f64], k: usize) -> f64 {
        let n = frame.len() as f64;
        let (mut re, mut im) = (0.0, 0.0);
        for (i, (&x, &w)) in frame.iter().zip(window).enumerate() {
            let a = -2.0 * std::f64::consts::PI * (k * i) as f64 / n;
            re += x * w * a.cos();
            im += x * w * a.sin();
        }
        re * re + im * im
    }

    fn test_signal(len: usize) -> Vec<f32> {
        (0..len)
            .map(|i| {
                ((i as f64 * 0.37).sin() * 0.5 + ((i * 7919 % 101) as f64 / 101.0 - 0.5) * 0.3)
                    as f32
            })
            .collect()
    }

    #[test]
    fn stft_matches_a_direct_dft() {
        let params = StftParams {
            n_fft: 64,
            hop: 16,
            ..StftParams::default()
        };
        let stft = Stft::new(&params, REFERENCE_RATE_HZ).unwrap();
        let x = test_signal(200);
        let s = stft.power(&x);
        assert_eq!((s.bands, s.frames), (33, 1 + (200 - 64) / 16));
        let w: Vec<f64> = window(Window::Hann, 64).iter().map(|&v| v as f64).collect();
        let (mut err, mut norm) = (0.0f64, 0.0f64);
        for frame in 0..s.frames {
            let chunk: Vec<f64> = x[frame * 16..frame * 16 + 64]
                .iter()
                .map(|&v| v as f64)
                .collect();
            for k in 0..33 {
                let want = dft_power(&chunk, &w, k);
                err += (s.at(k, frame) as f64 - want).powi(2);
                norm += want * want;
            }
        }
        let relative = (err / norm).sqrt();
        assert!(relative < 1e-5, "relative error {relative}");
    }

    #[test]
    fn other_rates_give_the_same_shape_and_frequency_grid() {
        let params = StftParams::default();
        let tone_hz = 1_000.0;
        let shapes: Vec<(usize, usize, usize)> = [8_000u32, 22_050, 44_100, 48_000]
            .iter()
            .map(|&rate| {
                let x: Vec<f32> = (0..rate as usize / 2)
                    .map(|i| {
                        (2.0 * std::f64::consts::PI * tone_hz * i as f64 / rate as f64).sin() as f32
                    })
                    .collect();
                let s = Stft::new(&params, rate).unwrap().power(&x);
                let peak = (0..s.bands)
                    .max_by(|&a, &b| s.at(a, 3).total_cmp(&s.at(b, 3)))
                    .unwrap();
                (s.bands, s.frames, peak)
            })
            .collect();
        // 1 kHz is reference bin 1000 / (44100 / 1024) = 23.2.
        for &(bands, frames, peak) in &shapes {
            assert_eq!((bands, frames), (513, 42), "{shapes:?}");
            assert!((23..=24).contains(&peak), "{shapes:?}");
        }
    }

    #[test]
    fn mel_and_normalisation() {
        let params = StftParams {
            mel_bands: Some(64),
            ..StftParams::default()
        };
        let stft = Stft::new(&params, REFERENCE_RATE_HZ).unwrap();
        let clips: Vec<Spectrogram> = (0..3)
            .map(|k| stft.log_power(&test_signal(22_050 + k)))
            .collect();
        assert_eq!(clips[0].bands, 64);
        let stats = NormStats::fit(&clips).unwrap();
        let mut s = clips[0].clone();
        stats.apply(&mut s);
        assert!(s.data.iter().all(|v| v.is_finite()));
        assert!(StftParams {
            n_fft: 1000,
            ..StftParams::default()
        }
        .validate()
        .is_err());
        assert!(StftParams {
            hop: 0,
            ..StftParams::default()
        }
        .validate()
        .is_err());
    }
}

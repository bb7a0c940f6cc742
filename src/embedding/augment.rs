//! Training-time augmentation of the clips' spectra: the robot's speed moves
//! a terrain's rolling spectrum up or down and makes it louder or softer (the physics the
//! simulator models, src/simulate/sound.rs), so the nearest visual neighbours, driven at one
//! speed, teach the speed along with the terrain. Each clip of a batch is seen at a random
//! frequency scale and gain, drawn anew every time, so that neither marks a terrain.
//!
//! A spectrum scaled in frequency by s, X'(f) = X(f / s), pools under a mel filter with edges
//! e as X pools under the filter with edges e / s (both area-normalised): the scaling is a
//! warped filter bank, precomputed for a ladder of scales, not a resampling per clip. For the
//! linear input the bank interpolates each bin k from the stored power at k / s.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::input::{mel_filters_scaled, MelFilters, LOG_FLOOR};
use super::model::{InputFeatures, NetConfig};
use crate::audio::Spectrogram;

/// How far the augmentation may move a clip's spectrum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpectrumAugment {
    /// Frequency scale drawn log-uniformly from [1 / s, s] (on a ladder of
    /// [`SCALE_STEPS`] values); 1 leaves the frequencies.
    pub frequency_scale: f64,
    /// Gain drawn uniformly from [−g, g] dB of power; 0 leaves the level.
    pub gain_db: f64,
}

impl Default for SpectrumAugment {
    /// The spectral ratio between 0.2 and 0.8 m/s (so a clip driven slowly is also seen at
    /// cruising speed's scale, and the other way round) and half the level range of a robot
    /// driven at 0.2–1 m/s (docs/embedding.md, "Spectra at random speeds"). 1.25, half the
    /// ratio, left a slow stretch of one terrain a cluster of its own on some worlds.
    fn default() -> Self {
        Self {
            frequency_scale: 1.5,
            gain_db: 6.0,
        }
    }
}

/// Scales on the ladder between 1 / s and s (odd, so 1 is on it).
pub const SCALE_STEPS: usize = 17;

impl SpectrumAugment {
    pub fn none() -> Self {
        Self {
            frequency_scale: 1.0,
            gain_db: 0.0,
        }
    }

    pub fn is_active(&self) -> bool {
        self.frequency_scale > 1.0 || self.gain_db > 0.0
    }

    /// `None` when valid, else the field and what is wrong with it.
    pub fn problem(&self) -> Option<(&'static str, String)> {
        if !(self.frequency_scale.is_finite() && (1.0..=2.0).contains(&self.frequency_scale)) {
            return Some((
                "train.augment.frequency_scale",
                format!("must be in [1, 2], got {}", self.frequency_scale),
            ));
        }
        if !(self.gain_db.is_finite() && (0.0..=20.0).contains(&self.gain_db)) {
            return Some((
                "train.augment.gain_db",
                format!("must be in [0, 20] dB, got {}", self.gain_db),
            ));
        }
        None
    }
}

/// Draws augmented mel views of stored log-power spectrograms.
pub(crate) struct SpectrumAugmenter {
    /// One filter bank per scale of the ladder.
    banks: Vec<MelFilters>,
    gain_db: f64,
}

impl SpectrumAugmenter {
    /// For the input `net` asks for, over stored spectrograms of `net.bands` linear bins.
    pub fn new(augment: &SpectrumAugment, net: &NetConfig) -> Self {
        let top = augment.frequency_scale.ln();
        let banks = (0..SCALE_STEPS)
            .map(|i| {
                let t = i as f64 / (SCALE_STEPS - 1) as f64;
                let scale = (top * (2.0 * t - 1.0)).exp();
                match net.input {
                    InputFeatures::Mel { bands } => mel_filters_scaled(bands, net.bands, scale),
                    InputFeatures::Linear => linear_bins_scaled(net.bands, scale),
                }
            })
            .collect();
        Self {
            banks,
            gain_db: augment.gain_db,
        }
    }

    /// `power` is a stored spectrogram with its logarithm undone (bins × frames).
    pub fn view(&self, power: &[f32], frames: usize, rng: &mut ChaCha8Rng) -> Spectrogram {
        let bank = &self.banks[rng.random_range(0..self.banks.len())];
        let gain_db = if self.gain_db > 0.0 {
            rng.random_range(-self.gain_db..=self.gain_db)
        } else {
            0.0
        };
        let log_gain = (gain_db / 10.0 * std::f64::consts::LN_10) as f32;
        let mut view = pool(bank, power, frames);
        for v in &mut view.data {
            *v += log_gain;
        }
        view
    }
}

/// Bin k of the output reads the stored power at bin k / `scale`, linearly interpolated
/// (clamped to the top bin).
pub(crate) fn linear_bins_scaled(bins: usize, scale: f64) -> MelFilters {
    let top = bins.saturating_sub(1);
    (0..bins)
        .map(|k| {
            let x = (k as f64 / scale).min(top as f64);
            let j = x.floor() as usize;
            let t = (x - j as f64) as f32;
            if j >= top || t == 0.0 {
                vec![(j.min(top), 1.0)]
            } else {
                vec![(j, 1.0 - t), (j + 1, t)]
            }
        })
        .collect()
}

/// Log of the power under each filter of `bank`.
pub(crate) fn pool(bank: &MelFilters, power: &[f32], frames: usize) -> Spectrogram {
    let mut data = vec![0.0f32; bank.len() * frames];
    for (band, row) in bank.iter().enumerate() {
        let out = &mut data[band * frames..(band + 1) * frames];
        for &(bin, w) in row {
            for (o, &p) in out.iter_mut().zip(&power[bin * frames..(bin + 1) * frames]) {
                *o += w * p;
            }
        }
        for o in out.iter_mut() {
            *o = (*o + LOG_FLOOR).ln();
        }
    }
    Spectrogram {
        bands: bank.len(),
        frames,
        data,
    }
}

/// A stored spectrogram's power (its logarithm undone).
pub(crate) fn power_of(stored: &Spectrogram) -> Vec<f32> {
    stored.data.iter().map(|&x| x.exp()).collect()
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::audio::spectrogram::REFERENCE_RATE_HZ;

    /// One tone at `hz` in every frame, on 513 bins.
    fn tone(hz: f64, frames: usize) -> Vec<f32> {
        let bin_hz = REFERENCE_RATE_HZ as f64 / 2.0 / 512.0;
        let k = (hz / bin_hz).round() as usize;
        let mut power = vec![1e-8f32; 513 * frames];
        power[k * frames..(k + 1) * frames].fill(1.0);
        power
    }

    fn peak_band(view: &Spectrogram) -> usize {
        (0..view.bands)
            .max_by(|&a, &b| view.at(a, 0).total_cmp(&view.at(b, 0)))
            .unwrap()
    }

    #[test]
    fn a_scale_above_one_moves_a_tone_up_the_mel_bands() {
        let power = tone(2000.0, 2);
        let plain = pool(&mel_filters_scaled(64, 513, 1.0), &power, 2);
        let up = pool(&mel_filters_scaled(64, 513, 1.3), &power, 2);
        let down = pool(&mel_filters_scaled(64, 513, 1.0 / 1.3), &power, 2);
        assert!(
            peak_band(&up) > peak_band(&plain),
            "{} {}",
            peak_band(&up),
            peak_band(&plain)
        );
        assert!(peak_band(&down) < peak_band(&plain));
        // The tone at 2000 Hz scaled by 1.3 pools where a tone at 2600 Hz does unscaled.
        let moved = pool(&mel_filters_scaled(64, 513, 1.0), &tone(2600.0, 2), 2);
        assert!(peak_band(&up).abs_diff(peak_band(&moved)) <= 1);
    }

    #[test]
    fn the_gain_shifts_every_value_by_the_same_log_and_stays_in_range() {
        let augment = SpectrumAugment {
            frequency_scale: 1.0,
            gain_db: 6.0,
        };
        let net = NetConfig {
            bands: 513,
            input: InputFeatures::Mel { bands: 16 },
            ..NetConfig::default()
        };
        let augmenter = SpectrumAugmenter::new(&augment, &net);
        let power = tone(1000.0, 3);
        let plain = pool(&mel_filters_scaled(16, 513, 1.0), &power, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut shifts = Vec::new();
        for _ in 0..50 {
            let view = augmenter.view(&power, 3, &mut rng);
            let shift = view.data[0] - plain.data[0];
            for (a, b) in view.data.iter().zip(&plain.data) {
                approx::assert_relative_eq!(a - b, shift, epsilon = 1e-4);
            }
            shifts.push(shift);
        }
        let bound = (6.0 / 10.0 * std::f64::consts::LN_10) as f32 + 1e-4;
        assert!(shifts.iter().all(|s| s.abs() <= bound));
        assert!(shifts.iter().any(|s| *s > 0.3) && shifts.iter().any(|s| *s < -0.3));
    }

    #[test]
    fn linear_bins_move_by_interpolation_and_scale_one_is_the_identity() {
        let identity = linear_bins_scaled(8, 1.0);
        assert!(identity
            .iter()
            .enumerate()
            .all(|(k, row)| row == &vec![(k, 1.0)]));
        // Scaled by 2, bin 3 reads bin 1.5 of the stored spectrum, and bin 7 bin 3.5.
        let up = linear_bins_scaled(8, 2.0);
        assert_eq!(up[3], vec![(1, 0.5), (2, 0.5)]);
        assert_eq!(up[7], vec![(3, 0.5), (4, 0.5)]);
        // Scaled down, high bins read past the top and clamp to it.
        let down = linear_bins_scaled(8, 0.5);
        assert_eq!(down[2], vec![(4, 1.0)]);
        assert_eq!(down[7], vec![(7, 1.0)]);
    }

    #[test]
    fn no_augmentation_is_inactive_and_bounds_are_checked() {
        assert!(!SpectrumAugment::none().is_active());
        let bad = SpectrumAugment {
            frequency_scale: 0.9,
            gain_db: 0.0,
        };
        assert_eq!(bad.problem().unwrap().0, "train.augment.frequency_scale");
        let bad = SpectrumAugment {
            frequency_scale: 1.2,
            gain_db: -1.0,
        };
        assert_eq!(bad.problem().unwrap().0, "train.augment.gain_db");
    }
}

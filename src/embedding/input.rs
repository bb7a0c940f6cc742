//! The embedding stage's view of a clip: the stored log-power spectrogram (513 linear bins of
//! the 44.1 kHz reference grid) as it is, or pooled into log-mel bands. Pooling happens here,
//! not in preprocessing, so stored artifacts, jobs and callers keep one spectrogram format and
//! a model's input is part of its own configuration.
//!
//! Mel pooling undoes the stored logarithm, sums the power under triangular, area-normalised
//! mel filters (HTK mel scale, 0 Hz to Nyquist) and takes the logarithm again.

use crate::audio::spectrogram::REFERENCE_RATE_HZ;
use crate::audio::Spectrogram;

use super::augment::{pool, power_of};
use super::model::{InputFeatures, NetConfig};

/// Added to the pooled power before the logarithm (the preprocessing's default floor).
pub(crate) const LOG_FLOOR: f32 = 1e-10;

/// A mel filter bank: per band, its (bin, weight) pairs.
pub type MelFilters = Vec<Vec<(usize, f32)>>;

fn hz_to_mel(hz: f64) -> f64 {
    2595.0 * (1.0 + hz / 700.0).log10()
}

fn mel_to_hz(mel: f64) -> f64 {
    700.0 * (10f64.powf(mel / 2595.0) - 1.0)
}

/// Mel filters over `bins` linear bins (bin k at k · R / (2 (bins − 1)) Hz), as sparse rows of
/// (bin, weight). A filter too narrow to cover any bin (low bands of a coarse grid) takes the
/// bin nearest its centre, so no band is empty.
pub fn mel_filters(mel_bands: usize, bins: usize) -> MelFilters {
    mel_filters_scaled(mel_bands, bins, 1.0)
}

/// The filters of [`mel_filters`] with every edge divided by `scale`: pooling a spectrum under
/// them is pooling the spectrum scaled in frequency by `scale` under the plain ones. Filters
/// pushed past Nyquist take the nearest (top) bin.
pub fn mel_filters_scaled(mel_bands: usize, bins: usize, scale: f64) -> MelFilters {
    let nyquist = REFERENCE_RATE_HZ as f64 / 2.0;
    let bin_hz = nyquist / (bins.max(2) - 1) as f64;
    let top = hz_to_mel(nyquist);
    let edges: Vec<f64> = (0..mel_bands + 2)
        .map(|i| mel_to_hz(top * i as f64 / (mel_bands + 1) as f64) / scale)
        .collect();
    (0..mel_bands)
        .map(|b| {
            let (lo, mid, hi) = (edges[b], edges[b + 1], edges[b + 2]);
            let norm = 2.0 / (hi - lo);
            let row: Vec<(usize, f32)> = (0..bins)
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
                .collect();
            if row.is_empty() {
                let nearest = ((mid / bin_hz).round() as usize).min(bins - 1);
                vec![(nearest, (norm * bin_hz) as f32)]
            } else {
                row
            }
        })
        .collect()
}

/// Turns stored spectrograms into what the encoder sees under `net.input`.
#[derive(Debug, Clone)]
pub struct InputView {
    filters: Option<MelFilters>,
}

impl InputView {
    pub fn new(net: &NetConfig) -> Self {
        let filters = match net.input {
            InputFeatures::Linear => None,
            InputFeatures::Mel { bands } => Some(mel_filters(bands, net.bands)),
        };
        Self { filters }
    }

    /// The encoder's view of one stored log-power spectrogram.
    pub fn view(&self, stored: &Spectrogram) -> Spectrogram {
        let Some(filters) = &self.filters else {
            return stored.clone();
        };
        pool(filters, &power_of(stored), stored.frames)
    }

    pub fn view_all(&self, stored: &[Spectrogram]) -> Vec<Spectrogram> {
        stored.iter().map(|s| self.view(s)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_band_has_weight_and_filters_climb_in_frequency() {
        for (mel, bins) in [(64, 513), (8, 24), (40, 513)] {
            let filters = mel_filters(mel, bins);
            assert_eq!(filters.len(), mel);
            let centres: Vec<f64> = filters
                .iter()
                .map(|row| {
                    assert!(!row.is_empty());
                    let total: f64 = row.iter().map(|&(_, w)| w as f64).sum();
                    row.iter().map(|&(k, w)| k as f64 * w as f64).sum::<f64>() / total
                })
                .collect();
            assert!(centres.windows(2).all(|p| p[0] <= p[1]), "{centres:?}");
        }
    }

    #[test]
    fn a_flat_spectrum_pools_to_the_log_of_each_filters_area() {
        let net = NetConfig {
            bands: 513,
            frames: 3,
            input: InputFeatures::Mel { bands: 64 },
            ..NetConfig::default()
        };
        let view = InputView::new(&net);
        // Power 2.0 in every bin, stored as its logarithm.
        let stored = Spectrogram {
            bands: 513,
            frames: 3,
            data: vec![2.0f32.ln(); 513 * 3],
        };
        let pooled = view.view(&stored);
        assert_eq!((pooled.bands, pooled.frames), (64, 3));
        let filters = mel_filters(64, 513);
        for (band, row) in filters.iter().enumerate() {
            let area: f32 = row.iter().map(|&(_, w)| w).sum();
            let expected = (2.0 * area + LOG_FLOOR).ln();
            for frame in 0..3 {
                approx::assert_relative_eq!(pooled.at(band, frame), expected, epsilon = 1e-5);
            }
        }
    }

    #[test]
    fn linear_input_is_the_stored_spectrogram() {
        let net = NetConfig {
            bands: 4,
            frames: 2,
            input: InputFeatures::Linear,
            ..NetConfig::default()
        };
        let stored = Spectrogram {
            bands: 4,
            frames: 2,
            data: (0..8).map(|v| v as f32).collect(),
        };
        assert_eq!(InputView::new(&net).view(&stored), stored);
    }
}

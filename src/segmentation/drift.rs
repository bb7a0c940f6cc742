//! How surely a model sees a recording, and whether a new recording has drifted from the
//! drives it was trained on (issue 17, adaptation as a service). Two signs: a drive over
//! ground or under light the model has not seen is predicted less surely (its mean max-softmax
//! confidence over the seen pixels falls), and a drive under another light needs strong color
//! constancy gains to look like the training drives (dusk: 3–5 × in linear light; a day drive
//! of another world: close to 1). Color constancy makes a dusk drive look like day, so the
//! confidence alone barely moves there (docs/results/adaptation.md). The `adapt` job compares
//! a new recording with the training recordings and fine-tunes past either threshold.

use image::RgbImage;
use serde::Serialize;

use super::{SegmentationError, SegmentationModel};
use crate::vision::{BevImage, GroundColor};

/// Frames predicted per forward pass.
const BATCH: usize = 8;

/// How a model sees one recording.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sight {
    /// Mean max-softmax confidence over the seen pixels, color constancy applied.
    pub confidence: f64,
    /// The largest factor, either way, of the gray-world gains that bring the recording's
    /// ground color to the model's training light (1 for a model without color constancy).
    pub light_change: f64,
}

/// A new recording's sight against the training recordings', and the decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Drift {
    /// Mean confidence over the training recordings' sampled frames.
    pub reference_confidence: f64,
    /// Mean confidence over the new recording's sampled frames.
    pub confidence: f64,
    /// `reference_confidence − confidence` at which the model is adapted.
    pub threshold: f64,
    /// The new recording's [`Sight::light_change`].
    pub light_change: f64,
    /// The light change at which the model is adapted.
    pub light_threshold: f64,
}

impl Drift {
    /// How much less sure the model is of the new recording (negative when surer).
    pub fn drop(&self) -> f64 {
        self.reference_confidence - self.confidence
    }

    pub fn needs_adaptation(&self) -> bool {
        self.drop() >= self.threshold || self.light_change >= self.light_threshold
    }
}

impl SegmentationModel {
    /// How this model sees `frames` (spread over one recording, as recorded); `None` when no
    /// frame sees the ground.
    pub fn sight(&self, frames: &[BevImage]) -> Result<Option<Sight>, SegmentationError> {
        let mut color = GroundColor::default();
        for bev in frames {
            color.add(&bev.rgb, &bev.visible);
        }
        let light_change = self
            .color_gains(&color)
            .gains()
            .iter()
            .map(|&g| f64::from(g.max(1.0 / g)))
            .fold(1.0, f64::max);
        Ok(self.mean_confidence(frames)?.map(|confidence| Sight {
            confidence,
            light_change,
        }))
    }

    /// The mean, over every seen pixel of `frames`, of the predicted class's softmax
    /// probability, with the recording's color gains applied as masks are served
    /// ([`SegmentationModel::recording_gains`], computed from these frames). `None` when no
    /// frame sees the ground.
    pub fn mean_confidence(&self, frames: &[BevImage]) -> Result<Option<f64>, SegmentationError> {
        let gains = self.recording_gains(frames)?;
        let (mut sum, mut seen) = (0.0f64, 0usize);
        for chunk in frames.chunks(BATCH) {
            let images: Vec<RgbImage> = chunk.iter().map(|b| gains.applied(&b.rgb)).collect();
            let inputs: Vec<(&RgbImage, &[bool])> = images
                .iter()
                .zip(chunk)
                .map(|(image, b)| (image, &b.visible[..]))
                .collect();
            for (p, b) in self.predict_batch(&inputs)?.iter().zip(chunk) {
                for (q, _) in p
                    .confidence
                    .iter()
                    .zip(b.visible.iter())
                    .filter(|(_, v)| **v)
                {
                    sum += f64::from(*q);
                    seen += 1;
                }
            }
        }
        Ok((seen > 0).then(|| sum / seen as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaptation_is_needed_once_the_confidence_drops_by_the_threshold() {
        let drift = |confidence| Drift {
            reference_confidence: 0.9,
            confidence,
            threshold: 0.05,
            light_change: 1.2,
            light_threshold: 2.0,
        };
        assert!(!drift(0.9).needs_adaptation());
        assert!(!drift(0.95).needs_adaptation());
        assert!(!drift(0.86).needs_adaptation());
        assert!(drift(0.85).needs_adaptation());
        assert!(drift(0.5).needs_adaptation());
        assert!((drift(0.7).drop() - 0.2).abs() < 1e-12);
    }

    #[test]
    fn a_change_of_light_needs_adaptation_even_when_the_model_stays_sure() {
        let drift = |light_change| Drift {
            reference_confidence: 0.9,
            confidence: 0.9,
            threshold: 0.05,
            light_change,
            light_threshold: 2.0,
        };
        assert!(!drift(1.0).needs_adaptation());
        assert!(!drift(1.9).needs_adaptation());
        assert!(drift(2.0).needs_adaptation());
        assert!(drift(4.5).needs_adaptation());
    }
}

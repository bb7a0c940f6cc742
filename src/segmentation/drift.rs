//! How surely a model sees a recording, and whether a new recording has drifted from the
//! drives it was trained on (issue 17, adaptation as a service). A drive under another light
//! (dusk) or over ground the model has not seen is predicted less surely: its mean max-softmax
//! confidence over the seen pixels falls. The `adapt` job compares a new recording's
//! confidence with the training recordings' and fine-tunes past a threshold.

use image::RgbImage;
use serde::Serialize;

use super::{SegmentationError, SegmentationModel};
use crate::vision::BevImage;

/// Frames predicted per forward pass.
const BATCH: usize = 8;

/// A new recording's confidence against the training recordings', and the decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Drift {
    /// Mean confidence over the training recordings' sampled frames.
    pub reference_confidence: f64,
    /// Mean confidence over the new recording's sampled frames.
    pub confidence: f64,
    /// `reference_confidence − confidence` at which the model is adapted.
    pub threshold: f64,
}

impl Drift {
    /// How much less sure the model is of the new recording (negative when surer).
    pub fn drop(&self) -> f64 {
        self.reference_confidence - self.confidence
    }

    pub fn needs_adaptation(&self) -> bool {
        self.drop() >= self.threshold
    }
}

impl SegmentationModel {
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
        };
        assert!(!drift(0.9).needs_adaptation());
        assert!(!drift(0.95).needs_adaptation());
        assert!(!drift(0.86).needs_adaptation());
        assert!(drift(0.85).needs_adaptation());
        assert!(drift(0.5).needs_adaptation());
        assert!((drift(0.7).drop() - 0.2).abs() < 1e-12);
    }
}

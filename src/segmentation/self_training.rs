//! Self-training: after the epochs on the given labels, every training frame is labelled again
//! (its weak labels where it has them, the model's own predictions elsewhere) and training
//! goes on for more epochs on those. Weak labels cover only the path; self-training carries
//! what the net learnt there to the rest of each frame.
//!
//! Where the labels off the path come from is a [`PseudoLabeller`]: each frame's own confident
//! predictions ([`ConfidentPredictions`]), or, where the frames' poses are known, the map that
//! all of a recording's predictions fuse into, so that one world cell gets one label in every
//! frame that sees it (`crate::mapping::MapConsensus`: a cell seen up close by some frames
//! corrects the far, blurred views of others).

use serde::{Deserialize, Serialize};

use super::labels::pseudo_labels;
use super::predict::Prediction;
use super::train::SegSample;
use super::SegmentationError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelfTraining {
    /// Epochs on the pseudo-labels (0: no self-training); the learning-rate decay spans both
    /// phases.
    pub epochs: usize,
    /// Least max-softmax probability for a frame's own prediction to become a label
    /// ([`PseudoLabels::Confident`]).
    pub min_confidence: f32,
    /// Where the labels off the path come from.
    pub labels: PseudoLabels,
}

/// The source of self-training's labels off the path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PseudoLabels {
    /// Each frame's own predictions where their max softmax reaches `min_confidence`.
    Confident,
    /// The class of the world cell under each pixel in the map fused from all of the
    /// recording's predictions (confidence-weighted votes, as `build_map`); frames need poses.
    /// The default: on the ladder's world 1305 it lifted the learned rung from 72.4 to 81.6
    /// held-out mIoU (docs/results/ladder.md).
    #[default]
    Map,
}

impl Default for SelfTraining {
    fn default() -> Self {
        Self {
            epochs: 3,
            min_confidence: 0.9,
            labels: PseudoLabels::default(),
        }
    }
}

impl SelfTraining {
    pub fn off() -> Self {
        Self {
            epochs: 0,
            ..Self::default()
        }
    }
}

/// Turns the model's predictions on the training frames into self-training labels.
/// [`PseudoLabeller::observe`] is called once per sample, in order, then
/// [`PseudoLabeller::labels`] once per sample, in order.
pub trait PseudoLabeller {
    fn observe(
        &mut self,
        index: usize,
        sample: &SegSample,
        prediction: &Prediction,
    ) -> Result<(), SegmentationError>;

    /// Sample `index`'s labels: its weak labels where it has them, the labeller's elsewhere
    /// ([`super::IGNORE`] where it has none).
    fn labels(&mut self, index: usize, sample: &SegSample) -> Result<Vec<u8>, SegmentationError>;
}

/// [`PseudoLabels::Confident`]: each frame's predictions where the model is sure.
#[derive(Debug, Default)]
pub struct ConfidentPredictions {
    min_confidence: f32,
    labels: Vec<Vec<u8>>,
}

impl ConfidentPredictions {
    pub fn new(min_confidence: f32) -> Self {
        Self {
            min_confidence,
            labels: Vec::new(),
        }
    }
}

impl PseudoLabeller for ConfidentPredictions {
    fn observe(
        &mut self,
        index: usize,
        sample: &SegSample,
        prediction: &Prediction,
    ) -> Result<(), SegmentationError> {
        if index != self.labels.len() {
            return Err(SegmentationError::PseudoLabels(format!(
                "sample {index} observed out of order"
            )));
        }
        self.labels.push(pseudo_labels(
            &sample.labels,
            &prediction.classes,
            &prediction.confidence,
            self.min_confidence,
        ));
        Ok(())
    }

    fn labels(&mut self, index: usize, _: &SegSample) -> Result<Vec<u8>, SegmentationError> {
        self.labels
            .get_mut(index)
            .map(std::mem::take)
            .ok_or_else(|| SegmentationError::PseudoLabels(format!("sample {index} not observed")))
    }
}

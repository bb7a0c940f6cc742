//! What every trained net of the method shares, whatever it learns: a curve of one record per
//! epoch, and a progress hook through which the caller (a job, an experiment, a test) follows
//! the training and cancels it.

use serde::{Deserialize, Serialize};

/// One record per finished epoch, in order; saved as a model version's `curve.json`
/// (`{"epochs": [...]}`). `E` is what the net reports per epoch: the audio embedding its loss
/// parts ([`crate::embedding::EpochLoss`]), segmentation its loss, labelled pixels and time
/// ([`crate::segmentation::EpochStats`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingCurve<E> {
    pub epochs: Vec<E>,
}

impl<E> Default for TrainingCurve<E> {
    fn default() -> Self {
        Self { epochs: Vec::new() }
    }
}

/// Told after every epoch; asked whether to stop before every epoch (segmentation: every
/// batch, its epochs being long).
pub trait TrainProgress<E> {
    fn epoch_done(&self, done: usize, epochs: usize, epoch: &E);
    fn cancelled(&self) -> bool;
}

/// Reports nothing and never cancels.
pub struct NoProgress;

impl<E> TrainProgress<E> for NoProgress {
    fn epoch_done(&self, _: usize, _: usize, _: &E) {}
    fn cancelled(&self) -> bool {
        false
    }
}

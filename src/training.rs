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

/// What the units of an [`EpochStep`] are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepWork {
    /// Optimiser steps of the epoch under way.
    Batches,
    /// Frames labelled by the model before self-training's first epoch starts.
    FramesPseudoLabelled,
}

impl StepWork {
    pub fn words(self) -> &'static str {
        match self {
            StepWork::Batches => "batches",
            StepWork::FramesPseudoLabelled => "frames pseudo-labelled",
        }
    }
}

/// Where a training stands at epoch `epoch` (1-based) of `epochs`: `done` of `total` units of
/// `work`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpochStep {
    pub epoch: usize,
    pub epochs: usize,
    pub done: usize,
    pub total: usize,
    pub work: StepWork,
}

impl EpochStep {
    /// Share of the whole training done: the finished epochs and, for batches, the finished
    /// share of the current one (labelling comes before its epoch starts).
    pub fn fraction(&self) -> f64 {
        let within = match self.work {
            StepWork::Batches => self.done as f64 / self.total.max(1) as f64,
            StepWork::FramesPseudoLabelled => 0.0,
        };
        (self.epoch.saturating_sub(1) as f64 + within) / self.epochs.max(1) as f64
    }
}

/// Told after every epoch and, where epochs are long (segmentation), after every step inside
/// one, so that a job's progress keeps moving; asked whether to stop before every epoch
/// (segmentation: every batch).
pub trait TrainProgress<E> {
    fn epoch_done(&self, done: usize, epochs: usize, epoch: &E);
    /// Within an epoch; ignored unless the caller shows it.
    fn step(&self, _step: &EpochStep) {}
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

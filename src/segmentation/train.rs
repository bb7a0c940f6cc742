//! Training the segmentation network on weak (or dense) label images, fine-tuning an existing
//! model on new ones, and model version folders.
//!
//! Adam (lr 1e-3 by default) with polynomial decay lr_i = lr₀ · (1 − i / I)^0.9 over the I
//! batches of the run; the class-weighted cross-entropy of [`super::loss`] with ENet weights
//! from the training labels' histogram; augmentation per sample per epoch. The decoder's
//! initial weights come from `tch::manual_seed`, the encoder's from the ImageNet weights (or
//! the `init` model when fine-tuning), the batch order and augmentations from a seeded ChaCha
//! RNG, so a CPU run is reproducible. Samples stay u8 until their batch is built. With
//! `ema_decay` the model served is the moving average of its weights ([`super::averaging`]).

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

pub use crate::training::{EpochStep, NoProgress, StepWork, TrainProgress, TrainingCurve};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

use super::augment::{AugmentConfig, Augmenter};
use super::averaging::WeightAverage;
use super::labels::{class_histogram, class_weights, WEIGHT_C};
use super::loss::weighted_cross_entropy;
use super::model::{SegNet, SegNetConfig, ENCODER};
use super::self_training::{ConfidentPredictions, PseudoLabeller, PseudoLabels, SelfTraining};
use super::SegmentationError;
use crate::device::Precision;
use crate::geometry::Pose;
use crate::vision::color::{ClassColors, ColorGains, GroundColor, LinearRgb};
use crate::vision::efficientnet::weights_path;
use crate::vision::BevImage;

pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const CONFIG_FILE: &str = "config.json";
pub const CURVE_FILE: &str = "curve.json";
pub const METRICS_FILE: &str = "metrics.json";

/// One training image: the BEV RGB, its label image (class per pixel, [`super::IGNORE`]
/// elsewhere) and which pixels the camera sees (shared by a recording's frames).
#[derive(Debug, Clone)]
pub struct SegSample {
    pub image: RgbImage,
    pub labels: Vec<u8>,
    pub visible: Arc<[bool]>,
    /// Which recording of the training set the frame comes from (any numbering): color
    /// constancy scales each recording's frames by that recording's gains.
    pub recording: usize,
    /// `base_link` in the recording's world frame when the frame was taken (map
    /// self-training needs it; `None`: unknown).
    pub pose: Option<Pose>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Frames drawn (without replacement, anew each epoch) per epoch; `None`: every frame.
    /// Consecutive frames of a drive overlap, so a long drive's epochs need not visit each
    /// one: the cap keeps an epoch's cost that of a 3-minute drive (about 360 frames are
    /// kept), which trains as before, while a 15-minute drive's epochs draw from all its
    /// frames.
    pub frames_per_epoch: Option<usize>,
    pub batch_size: usize,
    /// Adam's initial learning rate.
    pub lr: f64,
    /// Power of the polynomial decay.
    pub poly_power: f64,
    pub seed: u64,
    pub augment: AugmentConfig,
    /// ENet's c in w = 1 / ln(c + p).
    pub class_weight_c: f64,
    /// Encoder blocks (after the stem, which is frozen with them) kept at their initial
    /// weights; 0 trains the whole encoder. The default 3 (the stride-2 and stride-4 blocks)
    /// saves the costliest part of the backward pass on a CPU; their BatchNorm statistics
    /// still follow the training data.
    pub frozen_blocks: usize,
    /// Start the encoder from the ImageNet weights (else from random weights; tests only).
    pub pretrained: bool,
    /// The ImageNet safetensors (`None`: `$TERRASENSE_WEIGHTS` or the default path).
    pub imagenet_weights: Option<PathBuf>,
    /// Epochs on the model's own predictions after the `epochs` on the labels, and where
    /// those labels come from.
    pub self_training: SelfTraining,
    /// Color constancy per recording ([`crate::vision::color`]): each recording's frames are scaled
    /// so that its ground's mean color matches the training set's, in training and wherever
    /// the model predicts. Off: frames are used as recorded.
    pub color_constancy: bool,
    /// Serve the exponential moving average of the weights over the steps, with this decay
    /// per step ([`super::averaging`]; [`DEFAULT_EMA_DECAY`]), instead of the last iterate.
    /// The average is read out of the run and never steers it (self-training labels with the
    /// live weights). `None`: the last iterate.
    pub ema_decay: Option<f64>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 10,
            frames_per_epoch: Some(DEFAULT_FRAMES_PER_EPOCH),
            batch_size: 8,
            lr: 1e-3,
            poly_power: 0.9,
            seed: 0,
            augment: AugmentConfig::default(),
            class_weight_c: WEIGHT_C,
            frozen_blocks: 3,
            pretrained: true,
            imagenet_weights: None,
            self_training: SelfTraining::default(),
            color_constancy: true,
            ema_decay: Some(DEFAULT_EMA_DECAY),
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), SegmentationError> {
        let bad = |field, message: String| Err(SegmentationError::Config { field, message });
        if self.epochs == 0 {
            return bad("train.epochs", "must be at least 1".into());
        }
        if self.batch_size == 0 {
            return bad("train.batch_size", "must be at least 1".into());
        }
        if self.frames_per_epoch == Some(0) {
            return bad(
                "train.frames_per_epoch",
                "must be at least 1 (or null for every frame)".into(),
            );
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("train.lr", format!("must be positive, got {}", self.lr));
        }
        if !(self.poly_power >= 0.0 && self.poly_power.is_finite()) {
            return bad(
                "train.poly_power",
                format!("must be ≥ 0, got {}", self.poly_power),
            );
        }
        if !(self.class_weight_c > 1.0 && self.class_weight_c.is_finite()) {
            return bad(
                "train.class_weight_c",
                format!("must be > 1, got {}", self.class_weight_c),
            );
        }
        if !(0.0..1.0).contains(&self.self_training.min_confidence) {
            return bad(
                "train.self_training.min_confidence",
                format!(
                    "must be in [0, 1), got {}",
                    self.self_training.min_confidence
                ),
            );
        }
        if let Some(decay) = self.ema_decay {
            if !(0.0..1.0).contains(&decay) {
                return bad("train.ema_decay", format!("must be in [0, 1), got {decay}"));
            }
        }
        if self.frozen_blocks > 16 {
            return bad(
                "train.frozen_blocks",
                format!(
                    "EfficientNet-Lite0 has 16 blocks, got {}",
                    self.frozen_blocks
                ),
            );
        }
        self.augment.validate()
    }
}

/// Where a model came from: which labels trained it and which model it was fine-tuned from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// E.g. a clustering id, `ground-truth`, `se-r`.
    pub labels: String,
    pub parent: Option<String>,
}

/// What `config.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentationConfig {
    pub net: SegNetConfig,
    pub train: TrainConfig,
    /// The class weights the loss used (from the training labels).
    pub class_weights: Vec<f32>,
    pub lineage: Lineage,
    /// The mean linear color of the training recordings' ground, which every recording's
    /// frames are scaled to (set by training with `train.color_constancy`; a fine-tuned model
    /// keeps its parent's). `None`: frames are used as recorded (also models saved before
    /// color constancy existed).
    #[serde(default)]
    pub color_reference: Option<LinearRgb>,
    /// The mean linear color of each class's labelled training pixels (after the training
    /// gains), for color constancy class by class ([`SegmentationModel::class_color_gains`]);
    /// `None` where `color_reference` is, and for models saved before it existed.
    #[serde(default)]
    pub class_colors: Option<Vec<Option<LinearRgb>>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    pub epoch: usize,
    /// Mean loss over the epoch's batches.
    pub loss: f64,
    pub labelled_pixels: u64,
    pub seconds: f64,
}

/// A trained segmentation model version.
pub struct SegmentationModel {
    pub(super) vs: nn::VarStore,
    pub(super) net: SegNet,
    /// f32 for training and saving; an inference copy ([`Self::into_inference`]) may be bf16.
    pub(super) precision: Precision,
    pub config: SegmentationConfig,
    pub curve: TrainingCurve<EpochStats>,
    /// Evaluation results the caller attaches (saved as `metrics.json`).
    pub metrics: Option<serde_json::Value>,
}

impl std::fmt::Debug for SegmentationModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegmentationModel")
            .field("device", &self.vs.device())
            .field("precision", &self.precision)
            .field("config", &self.config)
            .finish()
    }
}

/// libtorch's generator is global: seeding and drawing the initial weights under one lock keeps
/// trainings on other threads from interleaving their draws.
static INIT_LOCK: Mutex<()> = Mutex::new(());

fn seeded_net(config: &SegNetConfig, seed: u64, device: Device) -> (nn::VarStore, SegNet) {
    let _guard = INIT_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(seed as i64);
    let vs = nn::VarStore::new(device);
    let net = SegNet::new(&vs.root(), config);
    (vs, net)
}

/// Copies the ImageNet state dict into the `encoder.*` variables.
fn load_imagenet(vs: &nn::VarStore, path: &Path) -> Result<(), SegmentationError> {
    if !path.is_file() {
        return Err(SegmentationError::WeightsMissing {
            path: path.to_path_buf(),
        });
    }
    let weights_err = |source| SegmentationError::Weights {
        path: path.to_path_buf(),
        source,
    };
    let tensors: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(weights_err)?
        .into_iter()
        .collect();
    let prefix = format!("{ENCODER}.");
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let Some(key) = name.strip_prefix(&prefix) else {
                continue;
            };
            let src = tensors
                .get(key)
                .ok_or_else(|| SegmentationError::WeightsKey {
                    path: path.to_path_buf(),
                    name: key.to_string(),
                })?;
            var.f_copy_(&src.to_device(var.device()))
                .map_err(weights_err)?;
        }
        Ok(())
    })
}

/// The variable-name prefix of the ImageNet classifier that the encoder's state dict carries
/// and segmentation never uses.
fn imagenet_classifier() -> String {
    format!("{ENCODER}._fc.")
}

/// Stops gradients into the ImageNet classifier (unused) and the frozen stem and blocks.
fn freeze_encoder_layers(vs: &nn::VarStore, frozen_blocks: usize) {
    let mut frozen = vec![imagenet_classifier()];
    if frozen_blocks > 0 {
        frozen.push(format!("{ENCODER}._conv_stem."));
        frozen.push(format!("{ENCODER}._bn0."));
        frozen.extend((0..frozen_blocks).map(|b| format!("{ENCODER}._blocks.{b}.")));
    }
    for (name, var) in vs.variables() {
        if frozen.iter().any(|p| name.starts_with(p.as_str())) {
            let _ = var.set_requires_grad(false);
        }
    }
}

fn check_samples(samples: &[SegSample]) -> Result<(u32, u32), SegmentationError> {
    let first = samples.first().ok_or(SegmentationError::NoSamples)?;
    let (w, h) = first.image.dimensions();
    if w == 0 || h == 0 {
        return Err(SegmentationError::EmptyImage {
            width: w,
            height: h,
        });
    }
    for (index, s) in samples.iter().enumerate() {
        let n = (w * h) as usize;
        if s.image.dimensions() != (w, h) || s.labels.len() != n || s.visible.len() != n {
            return Err(SegmentationError::SampleSize {
                index,
                width: s.image.width(),
                height: s.image.height(),
                labels: s.labels.len(),
                expected_width: w,
                expected_height: h,
            });
        }
    }
    Ok((w, h))
}

/// The training frames and the color-constancy gains of each (one per sample).
struct Frames<'a> {
    samples: &'a [SegSample],
    gains: Vec<ColorGains>,
}

impl Frames<'_> {
    /// Sample `i`'s image as the network sees it (scaled by its recording's gains; borrowed
    /// when they are 1, as for every single-recording training).
    fn image(&self, i: usize) -> Cow<'_, RgbImage> {
        let image = &self.samples[i].image;
        if self.gains[i].is_identity() {
            Cow::Borrowed(image)
        } else {
            Cow::Owned(self.gains[i].applied(image))
        }
    }
}

/// One batch as tensors on `device`: inputs N×3×H×W and labels N×H×W.
fn batch_tensors(
    frames: &Frames,
    label_images: &[&[u8]],
    order: &[usize],
    augmenter: &Augmenter,
    rng: &mut ChaCha8Rng,
    device: Device,
) -> Result<(Tensor, Tensor, u64), SegmentationError> {
    let mut chw = Vec::new();
    let mut labels = Vec::new();
    let (mut w, mut h) = (0, 0);
    for &i in order {
        let image = frames.image(i);
        let a = augmenter.apply(&image, label_images[i], &frames.samples[i].visible, rng);
        (w, h) = (a.width as i64, a.height as i64);
        chw.extend_from_slice(&a.chw);
        labels.extend_from_slice(&a.labels);
    }
    let labelled = labels.iter().filter(|&&l| l != super::IGNORE).count() as u64;
    let n = order.len() as i64;
    let xs = Tensor::f_from_slice(&chw)?
        .f_view([n, 3, h, w])?
        .f_to_device(device)?;
    let ys = Tensor::f_from_slice(&labels)?
        .f_view([n, h, w])?
        .f_to_kind(Kind::Int64)?
        .f_to_device(device)?;
    Ok((xs, ys, labelled))
}

/// The weight average's decay per step by default: a horizon of about 200 steps, the last
/// third of a default run (13 epochs of 50 batches). On two world pairs and three
/// segmentation seeds each it scored at least the last iterate in 11 of 12 held-out
/// comparisons (docs/results/seg-seeds.md).
pub const DEFAULT_EMA_DECAY: f64 = 0.995;

/// Frames per epoch unless configured ([`TrainConfig::frames_per_epoch`]).
pub const DEFAULT_FRAMES_PER_EPOCH: usize = 400;

/// The optimisation state of one training run, shared by its phases.
struct Trainer {
    optimiser: nn::Optimizer,
    augmenter: Augmenter,
    rng: ChaCha8Rng,
    lr: f64,
    poly_power: f64,
    batch_size: usize,
    frames_per_epoch: usize,
    step: usize,
    total_steps: f64,
    total_epochs: usize,
    curve: TrainingCurve<EpochStats>,
    average: Option<WeightAverage>,
}

impl Trainer {
    /// Puts the weight average (if kept) into the net, or the live weights back.
    fn swap_average(&mut self) -> Result<(), SegmentationError> {
        match &mut self.average {
            Some(average) => Ok(average.swap()?),
            None => Ok(()),
        }
    }

    /// Epochs `epochs` of the run on `samples` with `labels` (one label image per sample),
    /// each pixel's loss weighted by its class's weight in `class_w`.
    fn run(
        &mut self,
        net: &SegNet,
        frames: &Frames,
        labels: &[&[u8]],
        class_w: &Tensor,
        epochs: std::ops::Range<usize>,
        progress: &dyn TrainProgress<EpochStats>,
    ) -> Result<(), SegmentationError> {
        let device = class_w.device();
        let batches_per_epoch = self.frames_per_epoch.div_ceil(self.batch_size);
        for epoch in epochs {
            let started = Instant::now();
            let mut order: Vec<usize> = (0..frames.samples.len()).collect();
            order.shuffle(&mut self.rng);
            order.truncate(self.frames_per_epoch);
            let (mut loss_sum, mut labelled_sum) = (0f64, 0u64);
            let batches = order.len().div_ceil(self.batch_size);
            for (b, batch) in order.chunks(self.batch_size).enumerate() {
                if progress.cancelled() {
                    return Err(SegmentationError::Cancelled { epoch });
                }
                let lr =
                    self.lr * (1.0 - self.step as f64 / self.total_steps).powf(self.poly_power);
                self.optimiser.set_lr(lr);
                let (xs, ys, labelled) = batch_tensors(
                    frames,
                    labels,
                    batch,
                    &self.augmenter,
                    &mut self.rng,
                    device,
                )?;
                let logits = net.forward_t(&xs, true);
                let loss = weighted_cross_entropy(&logits, &ys, class_w);
                self.optimiser.zero_grad();
                loss.f_backward()?;
                self.optimiser.step();
                if let Some(average) = &mut self.average {
                    average.update()?;
                }
                loss_sum += loss.f_double_value(&[])?;
                labelled_sum += labelled;
                self.step += 1;
                progress.step(&EpochStep {
                    epoch: epoch + 1,
                    epochs: self.total_epochs,
                    done: b + 1,
                    total: batches,
                    work: StepWork::Batches,
                });
            }
            let stats = EpochStats {
                epoch,
                loss: loss_sum / batches_per_epoch as f64,
                labelled_pixels: labelled_sum,
                seconds: started.elapsed().as_secs_f64(),
            };
            if !stats.loss.is_finite() {
                return Err(SegmentationError::NotFinite { epoch });
            }
            progress.epoch_done(epoch + 1, self.total_epochs, &stats);
            self.curve.epochs.push(stats);
        }
        Ok(())
    }
}

/// Pixels predicted less surely than this do not count towards a class's color.
pub const CLASS_GAINS_MIN_CONFIDENCE: f32 = 0.5;

/// How far class-by-class gains may move from the gray-world gains, per channel either way.
/// A precaution, not a measured need: they lean on the model's predictions, and a poor model
/// (one that calls most of a drive one class) would read its own errors as light. On the 12
/// models of docs/results/seg-seeds.md the correction stayed within 0.78–1.11 × gray world,
/// so the bound never bound there.
pub const MAX_CLASS_CORRECTION: f32 = 1.5;

/// Rounds of class-by-class gains from the gray-world gains ([`SegmentationModel::recording_gains`]):
/// the first corrects most of a wrong light, the second what the first round's predictions
/// got wrong under it.
pub const CLASS_GAIN_ROUNDS: usize = 2;

/// Frames predicted per batch when pseudo-labelling.
const PSEUDO_LABEL_BATCH: usize = 8;

/// Every sample's self-training labels from `model`'s predictions through `labeller`, told
/// to `progress` as the start of epoch `step.epoch` (`step.done`/`total` are filled in).
fn pseudo_label_all(
    model: &SegmentationModel,
    frames: &Frames,
    labeller: &mut dyn PseudoLabeller,
    progress: &dyn TrainProgress<EpochStats>,
    step: EpochStep,
) -> Result<Vec<Vec<u8>>, SegmentationError> {
    let indices: Vec<usize> = (0..frames.samples.len()).collect();
    for batch in indices.chunks(PSEUDO_LABEL_BATCH) {
        if progress.cancelled() {
            return Err(SegmentationError::Cancelled {
                epoch: step.epoch - 1,
            });
        }
        let images: Vec<Cow<'_, RgbImage>> = batch.iter().map(|&i| frames.image(i)).collect();
        let chunk: Vec<&SegSample> = batch.iter().map(|&i| &frames.samples[i]).collect();
        let inputs: Vec<(&RgbImage, &[bool])> = images
            .iter()
            .zip(&chunk)
            .map(|(image, s)| (&**image, &s.visible[..]))
            .collect();
        for ((&i, s), p) in batch.iter().zip(&chunk).zip(model.predict_batch(&inputs)?) {
            labeller.observe(i, s, &p)?;
        }
        progress.step(&EpochStep {
            done: batch[batch.len() - 1] + 1,
            total: indices.len(),
            ..step
        });
    }
    indices
        .iter()
        .map(|&i| labeller.labels(i, &frames.samples[i]))
        .collect()
}

fn class_weight_tensor(
    labels: impl IntoIterator<Item = impl AsRef<[u8]>>,
    k: usize,
    c: f64,
    device: Device,
) -> Result<(Vec<f32>, Tensor), SegmentationError> {
    let labels: Vec<_> = labels.into_iter().collect();
    let histogram = class_histogram(labels.iter().map(AsRef::as_ref), k);
    if histogram.iter().all(|&n| n == 0) {
        return Err(SegmentationError::NoLabels);
    }
    let weights = class_weights(&histogram, c);
    let tensor = Tensor::f_from_slice(&weights)?.f_to_device(device)?;
    Ok((weights, tensor))
}

/// The ground color of each recording among `samples`, by recording number.
fn recording_colors(samples: &[SegSample]) -> HashMap<usize, GroundColor> {
    let mut colors: HashMap<usize, GroundColor> = HashMap::new();
    for s in samples {
        colors
            .entry(s.recording)
            .or_default()
            .add(&s.image, &s.visible);
    }
    colors
}

/// The mean ground color of all training frames together (`None` if they see no ground).
fn training_reference(samples: &[SegSample]) -> Option<LinearRgb> {
    let mut all = GroundColor::default();
    for color in recording_colors(samples).values() {
        all.merge(color);
    }
    all.mean()
}

/// The mean color of each class's labelled pixels over the training frames as the net sees
/// them.
fn class_colors(frames: &Frames, labels: &[&[u8]], k: usize) -> Vec<Option<LinearRgb>> {
    let mut colors = ClassColors::new(k);
    for (i, labels) in labels.iter().enumerate() {
        colors.add(&frames.image(i), labels);
    }
    colors.means()
}

/// The mean color of each class's labelled pixels over `samples` as recorded.
fn recorded_class_colors<'a>(
    samples: impl IntoIterator<Item = &'a SegSample>,
    k: usize,
) -> ClassColors {
    let mut colors = ClassColors::new(k);
    for s in samples {
        colors.add(&s.image, &s.labels);
    }
    colors
}

/// Each sample's gains: its recording's classes' colors (over its labelled pixels) toward
/// `class_reference` where both know a class, else its recording's ground color toward
/// `reference` (gray world); identity without a reference. One recording trained alone is
/// its own reference: gains of exactly 1.
fn sample_gains(
    samples: &[SegSample],
    reference: Option<LinearRgb>,
    class_reference: Option<&[Option<LinearRgb>]>,
    k: usize,
) -> Vec<ColorGains> {
    let Some(reference) = reference else {
        return vec![ColorGains::IDENTITY; samples.len()];
    };
    let per_recording: HashMap<usize, ColorGains> = recording_colors(samples)
        .into_iter()
        .map(|(r, color)| {
            let gray_world = color.mean().map_or(ColorGains::IDENTITY, |mean| {
                ColorGains::toward(reference, mean)
            });
            let by_class = class_reference.and_then(|classes| {
                let seen = recorded_class_colors(samples.iter().filter(|s| s.recording == r), k);
                ColorGains::toward_classes(classes, &seen)
            });
            let by_class = by_class.map(|g| g.within(gray_world, MAX_CLASS_CORRECTION));
            (r, by_class.unwrap_or(gray_world))
        })
        .collect();
    samples
        .iter()
        .map(|s| per_recording[&s.recording])
        .collect()
}

/// Trains a model on `samples`: from the ImageNet encoder and a fresh decoder, or, with
/// `init`, from that model's weights (fine-tuning; its class count must match); then, when
/// configured, self-trains it on its own confident predictions ([`SelfTraining`]). Map
/// self-training needs the frames' geometry: [`train_self_labelled`] with a map labeller.
pub fn train(
    samples: &[SegSample],
    config: &SegmentationConfig,
    init: Option<&SegmentationModel>,
    device: Device,
    progress: &dyn TrainProgress<EpochStats>,
) -> Result<SegmentationModel, SegmentationError> {
    let self_training = &config.train.self_training;
    if self_training.epochs > 0 && self_training.labels != PseudoLabels::Confident {
        return Err(SegmentationError::Config {
            field: "train.self_training.labels",
            message: format!(
                "{:?} labels need the frames' poses and BEV grid (train_self_labelled)",
                self_training.labels
            ),
        });
    }
    let mut labeller = ConfidentPredictions::new(self_training.min_confidence);
    train_self_labelled(samples, config, init, device, progress, &mut labeller)
}

/// [`train`] with the self-training labels (if any epochs are configured) from `labeller`.
pub fn train_self_labelled(
    samples: &[SegSample],
    config: &SegmentationConfig,
    init: Option<&SegmentationModel>,
    device: Device,
    progress: &dyn TrainProgress<EpochStats>,
    labeller: &mut dyn PseudoLabeller,
) -> Result<SegmentationModel, SegmentationError> {
    let run = train_run(samples, config, init, device, progress, labeller, false)?;
    Ok(run.0)
}

/// [`train_self_labelled`], and with `ema_decay` also the run's last iterate: the average
/// and the last iterate of one run differ by the averaging alone (the experiments compare
/// them; the average never steers the run).
pub fn train_self_labelled_and_last_iterate(
    samples: &[SegSample],
    config: &SegmentationConfig,
    init: Option<&SegmentationModel>,
    device: Device,
    progress: &dyn TrainProgress<EpochStats>,
    labeller: &mut dyn PseudoLabeller,
) -> Result<(SegmentationModel, Option<SegmentationModel>), SegmentationError> {
    train_run(samples, config, init, device, progress, labeller, true)
}

fn train_run(
    samples: &[SegSample],
    config: &SegmentationConfig,
    init: Option<&SegmentationModel>,
    device: Device,
    progress: &dyn TrainProgress<EpochStats>,
    labeller: &mut dyn PseudoLabeller,
    keep_last_iterate: bool,
) -> Result<(SegmentationModel, Option<SegmentationModel>), SegmentationError> {
    config.net.validate()?;
    config.train.validate()?;
    check_samples(samples)?;
    let k = config.net.num_classes as usize;
    let tc = &config.train;
    let (weights, class_w) = class_weight_tensor(
        samples.iter().map(|s| s.labels.as_slice()),
        k,
        tc.class_weight_c,
        device,
    )?;

    let (mut vs, net) = seeded_net(&config.net, tc.seed, device);
    match init {
        Some(model) => {
            if model.config.net.num_classes != config.net.num_classes {
                return Err(SegmentationError::InitClasses {
                    found: model.config.net.num_classes,
                    expected: config.net.num_classes,
                });
            }
            tch::no_grad(|| vs.copy(&model.vs))?;
        }
        // Fast-SCNN has no ImageNet encoder to load.
        None if tc.pretrained && config.net.architecture.has_encoder() => {
            let path = tc.imagenet_weights.clone().unwrap_or_else(weights_path);
            load_imagenet(&vs, &path)?;
        }
        None => {}
    }
    freeze_encoder_layers(&vs, tc.frozen_blocks);
    let color_reference = match init {
        Some(model) => model.config.color_reference,
        None if tc.color_constancy => training_reference(samples),
        None => None,
    };
    // The classes' colors recordings are scaled toward: the parent's when fine-tuning, else
    // those of all training frames as recorded.
    let class_reference = match init {
        Some(model) => model.config.class_colors.clone(),
        None if color_reference.is_some() => Some(recorded_class_colors(samples, k).means()),
        None => None,
    };
    let frames = Frames {
        samples,
        gains: sample_gains(samples, color_reference, class_reference.as_deref(), k),
    };
    let total_epochs = tc.epochs + tc.self_training.epochs;
    let frames_per_epoch = tc
        .frames_per_epoch
        .map_or(samples.len(), |cap| cap.min(samples.len()));
    let mut trainer = Trainer {
        optimiser: nn::Adam::default().build(&vs, tc.lr)?,
        augmenter: Augmenter::new(AugmentConfig {
            // Only color constancy brings a dim recording back to the training light.
            restore_exposure: match color_reference {
                Some(_) => tc.augment.restore_exposure,
                None => 0.0,
            },
            ..tc.augment.clone()
        }),
        rng: ChaCha8Rng::seed_from_u64(tc.seed),
        lr: tc.lr,
        poly_power: tc.poly_power,
        batch_size: tc.batch_size,
        frames_per_epoch,
        step: 0,
        total_steps: (total_epochs * frames_per_epoch.div_ceil(tc.batch_size)) as f64,
        total_epochs,
        curve: TrainingCurve::default(),
        average: tc.ema_decay.map(|decay| WeightAverage::new(&vs, decay)),
    };
    let given: Vec<&[u8]> = samples.iter().map(|s| s.labels.as_slice()).collect();
    trainer.run(&net, &frames, &given, &class_w, 0..tc.epochs, progress)?;
    let mut config = config.clone();
    config.class_weights = weights;
    config.color_reference = color_reference;
    config.class_colors = match init {
        Some(model) => model.config.class_colors.clone(),
        None if color_reference.is_some() => Some(class_colors(&frames, &given, k)),
        None => None,
    };
    let mut model = SegmentationModel {
        vs,
        net,
        precision: Precision::F32,
        config,
        curve: TrainingCurve::default(),
        metrics: None,
    };
    if tc.self_training.epochs > 0 {
        let labelling = EpochStep {
            epoch: tc.epochs + 1,
            epochs: total_epochs,
            done: 0,
            total: frames.samples.len(),
            work: StepWork::FramesPseudoLabelled,
        };
        let copy = model.inference_copy()?;
        let predictor = copy.as_ref().unwrap_or(&model);
        let pseudo = pseudo_label_all(predictor, &frames, labeller, progress, labelling)?;
        let (_, pseudo_w) = class_weight_tensor(&pseudo, k, tc.class_weight_c, device)?;
        let pseudo: Vec<&[u8]> = pseudo.iter().map(Vec::as_slice).collect();
        trainer.run(
            &model.net,
            &frames,
            &pseudo,
            &pseudo_w,
            tc.epochs..total_epochs,
            progress,
        )?;
    }
    let mut last_iterate = match keep_last_iterate && trainer.average.is_some() {
        true => Some(model.duplicate()?),
        false => None,
    };
    trainer.swap_average()?;
    model.curve = trainer.curve;
    if let Some(last) = &mut last_iterate {
        last.curve = model.curve.clone();
    }
    Ok((model, last_iterate))
}

fn write_json<T: Serialize>(path: PathBuf, value: &T) -> Result<(), SegmentationError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| SegmentationError::Json {
        path: path.clone(),
        source,
    })?;
    std::fs::write(&path, text).map_err(|source| SegmentationError::Io { path, source })
}

fn read_json<T: for<'de> Deserialize<'de>>(path: PathBuf) -> Result<T, SegmentationError> {
    let text = std::fs::read_to_string(&path).map_err(|source| SegmentationError::Io {
        path: path.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| SegmentationError::Json { path, source })
}

impl SegmentationModel {
    /// The parameters segmentation uses (BatchNorm statistics included), frozen or not; the
    /// ImageNet classifier the encoder's state dict carries is left out.
    pub fn parameters(&self) -> usize {
        let classifier = imagenet_classifier();
        self.vs
            .variables()
            .iter()
            .filter(|(name, _)| !name.starts_with(&classifier))
            .map(|(_, t)| t.numel())
            .sum()
    }

    /// A model before training: the ImageNet encoder (`imagenet`: the weights file, `None` for
    /// random weights) and a decoder drawn from `seed`; for benchmarks and as a baseline.
    pub fn untrained(
        net: &SegNetConfig,
        imagenet: Option<&Path>,
        seed: u64,
        device: Device,
    ) -> Result<Self, SegmentationError> {
        net.validate()?;
        let (mut vs, model) = seeded_net(net, seed, device);
        if let Some(path) = imagenet {
            load_imagenet(&vs, path)?;
        }
        vs.freeze();
        let train = TrainConfig {
            pretrained: imagenet.is_some(),
            imagenet_weights: imagenet.map(Path::to_path_buf),
            seed,
            ..TrainConfig::default()
        };
        Ok(Self {
            vs,
            net: model,
            precision: Precision::F32,
            config: SegmentationConfig {
                net: net.clone(),
                train,
                class_weights: vec![1.0; net.num_classes as usize],
                lineage: Lineage::default(),
                color_reference: None,
                class_colors: None,
            },
            curve: TrainingCurve::default(),
            metrics: None,
        })
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    pub fn num_classes(&self) -> usize {
        self.config.net.num_classes as usize
    }

    /// The gains to apply to every frame of a recording whose ground is `recording` before
    /// this model predicts on it (identity for models without color constancy, or when the
    /// recording sees no ground).
    pub fn color_gains(&self, recording: &GroundColor) -> ColorGains {
        match (self.config.color_reference, recording.mean()) {
            (Some(reference), Some(mean)) => ColorGains::toward(reference, mean),
            _ => ColorGains::IDENTITY,
        }
    }

    /// The gains for a recording whose ground `sample` shows (BEV frames spread over it, as
    /// recorded): the gray-world gains of their mean color ([`Self::color_gains`]), refined
    /// class by class ([`Self::class_color_gains`], [`CLASS_GAIN_ROUNDS`] times, each kept
    /// within [`MAX_CLASS_CORRECTION`] of gray world) when the model has class colors.
    /// Identity for a model without color constancy.
    pub fn recording_gains(&self, sample: &[BevImage]) -> Result<ColorGains, SegmentationError> {
        if !self.uses_color_constancy() {
            return Ok(ColorGains::IDENTITY);
        }
        let mut color = GroundColor::default();
        for bev in sample {
            color.add(&bev.rgb, &bev.visible);
        }
        let frames: Vec<(&RgbImage, &[bool])> =
            sample.iter().map(|b| (&b.rgb, &b.visible[..])).collect();
        let gray_world = self.color_gains(&color);
        let mut gains = gray_world;
        if self.config.class_colors.is_some() {
            for _ in 0..CLASS_GAIN_ROUNDS {
                gains = self
                    .class_color_gains(&frames, gains)?
                    .within(gray_world, MAX_CLASS_CORRECTION);
            }
        }
        Ok(gains)
    }

    /// `gains` refined class by class: the frames (a recording's, as recorded) are predicted
    /// with `gains` applied, and the gains that move each predicted class's color (over
    /// pixels predicted with at least [`CLASS_GAINS_MIN_CONFIDENCE`]) to its training color
    /// are returned ([`ColorGains::toward_classes`]). The drive's mean color moves with the mix
    /// of terrains it sees as well as with the light; a class's color moves with the light
    /// only. `gains` unchanged for a model without class colors or when no pixel is sure.
    pub fn class_color_gains(
        &self,
        frames: &[(&RgbImage, &[bool])],
        gains: ColorGains,
    ) -> Result<ColorGains, SegmentationError> {
        let Some(reference) = &self.config.class_colors else {
            return Ok(gains);
        };
        let mut seen = ClassColors::new(self.num_classes());
        for chunk in frames.chunks(PSEUDO_LABEL_BATCH) {
            let scaled: Vec<RgbImage> = chunk.iter().map(|(im, _)| gains.applied(im)).collect();
            let inputs: Vec<(&RgbImage, &[bool])> = scaled
                .iter()
                .zip(chunk)
                .map(|(im, (_, v))| (im, *v))
                .collect();
            for ((image, _), p) in chunk.iter().zip(self.predict_batch(&inputs)?) {
                let sure: Vec<u8> = p
                    .classes
                    .iter()
                    .zip(&p.confidence)
                    .map(|(&c, &q)| {
                        if q >= CLASS_GAINS_MIN_CONFIDENCE {
                            c
                        } else {
                            super::IGNORE
                        }
                    })
                    .collect();
                seen.add(image, &sure);
            }
        }
        Ok(ColorGains::toward_classes(reference, &seen).unwrap_or(gains))
    }

    /// The model for inference only, in the device's inference precision
    /// ([`Precision::for_inference`]; bf16 predicts a frame about 3 × as fast on CPUs with
    /// native bf16, docs/benchmarks.md). It can no longer be trained or saved.
    pub fn into_inference(self) -> Self {
        let precision = Precision::for_inference(self.device());
        self.in_precision(precision)
    }

    /// The model for inference in `precision` (a no-op for an f32 model asked for f32, and for
    /// a model already converted, which keeps its precision).
    pub fn in_precision(mut self, precision: Precision) -> Self {
        if self.precision == Precision::F32 {
            precision.apply(&mut self.vs);
            self.precision = precision;
        }
        self
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// A copy for inference ([`Self::into_inference`]) when it would run in another precision
    /// than this model; `None` when this model already predicts as fast.
    pub fn inference_copy(&self) -> Result<Option<SegmentationModel>, SegmentationError> {
        if Precision::for_inference(self.device()) == self.precision {
            return Ok(None);
        }
        Ok(Some(self.duplicate()?.into_inference()))
    }

    /// `xs` (f32) in the weights' precision.
    pub(super) fn input(&self, xs: Tensor) -> Result<Tensor, SegmentationError> {
        Ok(xs.f_to_kind(self.precision.kind())?)
    }

    /// A copy with its own weights.
    fn duplicate(&self) -> Result<SegmentationModel, SegmentationError> {
        if self.precision != Precision::F32 {
            return Err(SegmentationError::InferenceOnly);
        }
        let (mut vs, net) = seeded_net(&self.config.net, self.config.train.seed, self.vs.device());
        tch::no_grad(|| vs.copy(&self.vs))?;
        Ok(SegmentationModel {
            vs,
            net,
            precision: Precision::F32,
            config: self.config.clone(),
            curve: self.curve.clone(),
            metrics: self.metrics.clone(),
        })
    }

    /// Whether predictions need the recording's ground color ([`Self::color_gains`]).
    pub fn uses_color_constancy(&self) -> bool {
        self.config.color_reference.is_some()
    }

    /// Writes the version folder: `weights.safetensors`, `config.json`, `curve.json` and, when
    /// set, `metrics.json`. The folder is created if missing.
    pub fn save(&self, dir: &Path) -> Result<(), SegmentationError> {
        if self.precision != Precision::F32 {
            return Err(SegmentationError::InferenceOnly);
        }
        std::fs::create_dir_all(dir).map_err(|source| SegmentationError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let weights = dir.join(WEIGHTS_FILE);
        self.vs
            .save(&weights)
            .map_err(|source| SegmentationError::Weights {
                path: weights,
                source,
            })?;
        write_json(dir.join(CONFIG_FILE), &self.config)?;
        write_json(dir.join(CURVE_FILE), &self.curve)?;
        if let Some(metrics) = &self.metrics {
            write_json(dir.join(METRICS_FILE), metrics)?;
        }
        Ok(())
    }

    /// Reads a version folder written by [`SegmentationModel::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, SegmentationError> {
        let config: SegmentationConfig = read_json(dir.join(CONFIG_FILE))?;
        config.net.validate()?;
        let curve: TrainingCurve<EpochStats> = read_json(dir.join(CURVE_FILE))?;
        let metrics_path = dir.join(METRICS_FILE);
        let metrics = if metrics_path.is_file() {
            Some(read_json(metrics_path)?)
        } else {
            None
        };
        let mut vs = nn::VarStore::new(device);
        let net = SegNet::new(&vs.root(), &config.net);
        let weights = dir.join(WEIGHTS_FILE);
        vs.load(&weights)
            .map_err(|source| SegmentationError::Weights {
                path: weights,
                source,
            })?;
        vs.freeze();
        Ok(Self {
            vs,
            net,
            precision: Precision::F32,
            config,
            curve,
            metrics,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segmentation::augment::AugmentConfig;
    use crate::segmentation::IGNORE;

    /// `n` frames of `side` × `side` pixels, every pixel seen and labelled (class by column).
    fn frames(n: usize, side: u32) -> Vec<SegSample> {
        let pixels = (side * side) as usize;
        (0..n)
            .map(|i| SegSample {
                image: RgbImage::from_fn(side, side, |x, y| {
                    image::Rgb([(x * 7 + i as u32) as u8, (y * 5) as u8, 90])
                }),
                labels: (0..pixels).map(|p| (p % side as usize % 2) as u8).collect(),
                visible: vec![true; pixels].into(),
                recording: 0,
                pose: None,
            })
            .collect()
    }

    fn config(frames_per_epoch: Option<usize>) -> SegmentationConfig {
        SegmentationConfig {
            net: SegNetConfig {
                num_classes: 2,
                decoder_channels: 8,
                skip_channels: 8,
                ..SegNetConfig::default()
            },
            train: TrainConfig {
                epochs: 2,
                frames_per_epoch,
                batch_size: 2,
                pretrained: false,
                augment: AugmentConfig::none(),
                self_training: SelfTraining::off(),
                ..TrainConfig::default()
            },
            class_weights: Vec::new(),
            lineage: Lineage::default(),
            color_reference: None,
            class_colors: None,
        }
    }

    fn labelled_per_epoch(samples: &[SegSample], frames_per_epoch: Option<usize>) -> Vec<u64> {
        let model = train(
            samples,
            &config(frames_per_epoch),
            None,
            Device::Cpu,
            &NoProgress,
        )
        .unwrap();
        model
            .curve
            .epochs
            .iter()
            .map(|e| e.labelled_pixels)
            .collect()
    }

    #[test]
    fn an_epoch_draws_at_most_frames_per_epoch_frames() {
        let samples = frames(5, 32);
        let per_frame = 32 * 32;
        assert_eq!(
            labelled_per_epoch(&samples, Some(3)),
            vec![3 * per_frame; 2]
        );
        // A cap above the frame count, and no cap, visit every frame.
        assert_eq!(
            labelled_per_epoch(&samples, Some(9)),
            vec![5 * per_frame; 2]
        );
        assert_eq!(labelled_per_epoch(&samples, None), vec![5 * per_frame; 2]);
    }

    /// Keeps every step it is told.
    #[derive(Default)]
    struct Steps(std::cell::RefCell<Vec<EpochStep>>);

    impl TrainProgress<EpochStats> for Steps {
        fn epoch_done(&self, _: usize, _: usize, _: &EpochStats) {}
        fn step(&self, step: &EpochStep) {
            self.0.borrow_mut().push(*step);
        }
        fn cancelled(&self) -> bool {
            false
        }
    }

    #[test]
    fn progress_moves_with_every_batch_and_the_self_training_labelling() {
        let samples = frames(5, 32);
        let mut config = config(Some(3));
        config.train.self_training = SelfTraining {
            epochs: 1,
            min_confidence: 0.0,
            labels: PseudoLabels::Confident,
        };
        let steps = Steps::default();
        train(&samples, &config, None, Device::Cpu, &steps).unwrap();
        let step = |epoch, done, total, work| EpochStep {
            epoch,
            epochs: 3,
            done,
            total,
            work,
        };
        use StepWork::{Batches, FramesPseudoLabelled};
        // 3 frames an epoch in batches of 2; the 5 frames labelled in one batch of at most 8.
        let expected = vec![
            step(1, 1, 2, Batches),
            step(1, 2, 2, Batches),
            step(2, 1, 2, Batches),
            step(2, 2, 2, Batches),
            step(3, 5, 5, FramesPseudoLabelled),
            step(3, 1, 2, Batches),
            step(3, 2, 2, Batches),
        ];
        let seen = steps.0.into_inner();
        assert_eq!(seen, expected);
        let fractions: Vec<f64> = seen.iter().map(EpochStep::fraction).collect();
        assert!(fractions.windows(2).all(|w| w[0] <= w[1]), "{fractions:?}");
        assert_eq!(fractions.last(), Some(&1.0));
    }

    /// The decoder's output weights after training with `ema_decay`.
    fn trained_weights(samples: &[SegSample], ema_decay: Option<f64>) -> Tensor {
        let mut config = config(None);
        config.train.ema_decay = ema_decay;
        let model = train(samples, &config, None, Device::Cpu, &NoProgress).unwrap();
        let mut variables: Vec<_> = model.vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        Tensor::cat(
            &variables
                .iter()
                .filter(|(name, _)| name.starts_with("decoder"))
                .map(|(_, t)| t.flatten(0, -1))
                .collect::<Vec<_>>(),
            0,
        )
    }

    #[test]
    fn weight_averaging_serves_the_average_and_a_zero_decay_the_last_iterate() {
        let samples = frames(4, 32);
        let last = trained_weights(&samples, None);
        assert!(trained_weights(&samples, Some(0.0)).equal(&last));
        let averaged = trained_weights(&samples, Some(0.9));
        assert!(!averaged.allclose(&last, 1e-6, 1e-6, false));
        assert!(averaged.isfinite().all().int64_value(&[]) == 1);
        let err = TrainConfig {
            ema_decay: Some(1.0),
            ..TrainConfig::default()
        }
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("train.ema_decay"), "{err}");
    }

    #[test]
    fn training_gains_are_one_alone_and_undo_the_light_class_by_class() {
        let day = frames(4, 16);
        let reference = training_reference(&day).unwrap();
        let classes = recorded_class_colors(&day, 2).means();
        let alone = sample_gains(&day, Some(reference), Some(&classes), 2);
        assert!(alone.iter().all(ColorGains::is_identity), "{alone:?}");
        // Fine-tuning on a dimmer recording that labels only class 1: that class's color
        // against its training color gives the light.
        let dimming = [0.5f32, 0.4, 0.3];
        let dim = ColorGains::toward(LinearRgb(dimming), LinearRgb([1.0; 3]));
        let dusk: Vec<SegSample> = day
            .iter()
            .map(|s| SegSample {
                image: dim.applied(&s.image),
                labels: s
                    .labels
                    .iter()
                    .map(|&l| if l == 1 { 1 } else { IGNORE })
                    .collect(),
                recording: 1,
                ..s.clone()
            })
            .collect();
        let gains = sample_gains(&dusk, Some(reference), Some(&classes), 2)[0];
        for (g, d) in gains.gains().iter().zip(dimming) {
            assert!((g * d - 1.0).abs() < 0.05, "gain {g} for dimming {d}");
        }
    }

    #[test]
    fn a_cap_of_zero_frames_is_refused_by_name() {
        let err = config(Some(0)).train.validate().unwrap_err();
        assert!(err.to_string().contains("train.frames_per_epoch"), "{err}");
    }
}

//! The segmentation experiment (the paper's Table II and its dusk adaptation, on simulated
//! drives): the same network and schedule trained on day drives with labels from each source —
//! audio clusters from SE-R and from the DEC baseline (when the clustering experiment has
//! written them), the ground-truth class of each clip ("perfect audio labels") and, as the
//! supervised reference, the dense ground-truth masks — and scored on held-out day drives by
//! per-class IoU and mIoU against the dense masks after Hungarian matching of clusters to
//! classes on the held-out pixels, with the recall of the weak labels themselves. Then the
//! audio-labelled day model is scored on held-out dusk drives before and after fine-tuning on
//! other dusk drives labelled by the same audio model.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;
use serde::Serialize;
use tch::Device;

use super::drives::{
    bundle_input, prepare_drive, read_assignments, write_assignments, ClipAssignment, DriveSpec,
    ExperimentError, PreparedDrive,
};
use super::perspective::{DriveView, View};
use crate::evaluate::metrics::{
    hungarian_max, Matching, SegmentationAccumulator, SegmentationScores, WeakLabelScores,
};
use crate::mapping::self_training_labeller;
use crate::preprocess::views::{recording_ground_sample, GROUND_COLOR_FRAMES};
use crate::preprocess::{Artifacts, PreprocessParams};
use crate::segmentation::{
    color_png, dense_labels, palette, train_self_labelled, weak_label_image, ClipClusters,
    EpochStats, Lineage, Prediction, SegNetConfig, SegSample, SegmentationConfig,
    SegmentationError, SegmentationModel, TrainConfig, TrainProgress, IGNORE,
};
use crate::simulate::gt::GroundTruth;
use crate::simulate::Condition;
use crate::vision::{BevImage, ColorGains, GroundColor};

/// Label methods the clustering experiment writes, in the order of the table.
pub const AUDIO_METHODS: [&str; 2] = ["se-r", "dec"];
/// The clips' true classes, written here from `gt/clips.csv`.
pub const GROUND_TRUTH_METHOD: &str = "ground-truth";

#[derive(Debug, Clone)]
pub struct SegExperimentConfig {
    pub work_dir: PathBuf,
    /// Where `segmentation.md` and `img/` go.
    pub results_dir: PathBuf,
    pub minutes: f64,
    pub train_seeds: Vec<u64>,
    pub heldout_seeds: Vec<u64>,
    pub dusk_finetune_seeds: Vec<u64>,
    pub dusk_heldout_seeds: Vec<u64>,
    pub net: SegNetConfig,
    pub train: TrainConfig,
    pub finetune_epochs: usize,
    /// Score every n-th kept frame of the held-out drives.
    pub eval_stride: usize,
    pub device: Device,
    /// The command line, for the results file.
    pub command: String,
    /// Notes on the configuration, for the results file.
    pub notes: Vec<String>,
    /// Another work folder whose drives' SE-R / DEC assignments are copied in (same drive
    /// names, so the same simulated data) when this one lacks them.
    pub assignments_from: Option<PathBuf>,
}

/// One trained model's scores on held-out drives.
#[derive(Debug, Clone, Serialize)]
pub struct RowScores {
    pub labels: String,
    pub segmentation: SegmentationScores,
    /// Recall of the weak labels of the held-out drives (`None` for dense supervision).
    pub weak_label_recall: Option<f64>,
    pub train_seconds: f64,
    pub epochs: Vec<EpochStats>,
}

#[derive(Debug, Clone, Serialize)]
pub struct DuskScores {
    pub labels: String,
    pub day: f64,
    pub before: SegmentationScores,
    pub after: SegmentationScores,
    pub finetune_epochs: usize,
    pub finetune_seconds: f64,
    /// Example mask files written under `img/`.
    pub images: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SegExperimentReport {
    pub classes: Vec<String>,
    pub rows: Vec<RowScores>,
    /// Audio label methods whose assignments were absent.
    pub missing: Vec<String>,
    /// Audio label methods whose weak-label recall is on the training drives.
    pub recall_on_training: Vec<String>,
    pub dusk: Vec<DuskScores>,
    pub images: Vec<String>,
}

/// Where labels come from.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum LabelSource {
    /// Clip clusters of a method, on the path pixels.
    Clips(String),
    /// Dense ground-truth masks.
    Dense,
}

impl LabelSource {
    fn name(&self) -> String {
        match self {
            LabelSource::Clips(m) => m.clone(),
            LabelSource::Dense => "supervised (dense ground truth)".into(),
        }
    }
}

fn seg_err(e: SegmentationError) -> ExperimentError {
    ExperimentError::Other(format!("segmentation: {e}"))
}

fn gt_err(e: crate::simulate::gt::GtError) -> ExperimentError {
    ExperimentError::Other(format!("ground truth: {e}"))
}

fn image_err(path: &Path, e: impl std::fmt::Display) -> ExperimentError {
    ExperimentError::Data {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Prints progress lines.
pub(crate) struct Log<'a>(pub(crate) &'a dyn Fn(&str));

impl TrainProgress<EpochStats> for Log<'_> {
    fn epoch_done(&self, done: usize, epochs: usize, s: &EpochStats) {
        (self.0)(&format!(
            "  epoch {done}/{epochs}: loss {:.4}, {:.0} s",
            s.loss, s.seconds
        ));
    }
    fn cancelled(&self) -> bool {
        false
    }
}

fn prepare(
    config: &SegExperimentConfig,
    seeds: &[u64],
    condition: Condition,
) -> Result<Vec<PreparedDrive>, ExperimentError> {
    let params = PreprocessParams::default();
    seeds
        .iter()
        .map(|&seed| {
            let spec = DriveSpec {
                condition,
                ..DriveSpec::day(seed, config.minutes)
            };
            let drive = prepare_drive(&config.work_dir, &spec, &params, Device::Cpu)?;
            write_ground_truth_assignments(&drive)?;
            if let Some(other) = &config.assignments_from {
                copy_assignments(other, &drive)?;
            }
            Ok(drive)
        })
        .collect()
}

/// Copies `assignments/<method>.json` of the audio methods from the same drive in `other`.
fn copy_assignments(other: &Path, drive: &PreparedDrive) -> Result<(), ExperimentError> {
    for method in AUDIO_METHODS {
        let to = drive.assignments_path(method);
        let from = other
            .join("drives")
            .join(drive.spec.name())
            .join("assignments")
            .join(format!("{method}.json"));
        if to.is_file() || !from.is_file() {
            continue;
        }
        if let Some(parent) = to.parent() {
            std::fs::create_dir_all(parent).map_err(|e| image_err(parent, e))?;
        }
        std::fs::copy(&from, &to).map_err(|e| image_err(&from, e))?;
    }
    Ok(())
}

/// `assignments/ground-truth.json` from `gt/clips.csv`.
pub(crate) fn write_ground_truth_assignments(drive: &PreparedDrive) -> Result<(), ExperimentError> {
    if drive.assignments_path(GROUND_TRUTH_METHOD).is_file() {
        return Ok(());
    }
    let gt = GroundTruth::load(&drive.gt_dir()).map_err(gt_err)?;
    let assignments: Vec<ClipAssignment> = gt
        .clips
        .iter()
        .map(|c| ClipAssignment {
            clip_index: c.clip_index,
            cluster: Some(c.class as usize),
        })
        .collect();
    write_assignments(drive, GROUND_TRUTH_METHOD, &assignments)?;
    Ok(())
}

fn clusters(drive: &PreparedDrive, method: &str) -> Result<ClipClusters, ExperimentError> {
    let assignments = read_assignments(drive, method)?;
    Ok(ClipClusters::from_pairs(
        assignments.iter().map(|a| (a.clip_index, a.cluster)),
    ))
}

pub(crate) fn visibility(artifacts: &Artifacts) -> Result<Arc<[bool]>, ExperimentError> {
    let path = artifacts.root.join("visibility.png");
    let image = image::open(&path).map_err(|e| image_err(&path, e))?;
    Ok(image.into_luma8().pixels().map(|p| p.0[0] > 0).collect())
}

pub(crate) fn bev_image(artifacts: &Artifacts, frame: usize) -> Result<RgbImage, ExperimentError> {
    let path = artifacts.bev_path(frame);
    Ok(image::open(&path)
        .map_err(|e| image_err(&path, e))?
        .into_rgb8())
}

fn kept_frames(artifacts: &Artifacts, stride: usize) -> Vec<usize> {
    artifacts
        .frames
        .iter()
        .filter(|f| f.kept)
        .map(|f| f.index)
        .step_by(stride.max(1))
        .collect()
}

/// A frame's label image from `source`.
fn frame_labels(
    artifacts: &Artifacts,
    gt: &GroundTruth,
    clips: Option<&ClipClusters>,
    frame: usize,
    num_classes: usize,
) -> Result<Vec<u8>, ExperimentError> {
    match clips {
        Some(clips) => Ok(weak_label_image(&artifacts.labels(frame)?, clips)),
        None => {
            let mask = gt.mask(frame).map_err(gt_err)?.unwrap_or_default();
            Ok(dense_labels(&mask, num_classes))
        }
    }
}

pub(crate) fn samples(
    drives: &[PreparedDrive],
    source: &LabelSource,
    num_classes: usize,
) -> Result<Vec<SegSample>, ExperimentError> {
    samples_in_view(drives, source, num_classes, View::Bev)
}

/// [`samples`] drawn in `view`: the labels of the same path cells, in the view's pixels.
pub(crate) fn samples_in_view(
    drives: &[PreparedDrive],
    source: &LabelSource,
    num_classes: usize,
    view: View,
) -> Result<Vec<SegSample>, ExperimentError> {
    let mut out = Vec::new();
    for (recording, drive) in drives.iter().enumerate() {
        let artifacts = drive.artifacts()?;
        let gt = GroundTruth::load(&drive.gt_dir()).map_err(gt_err)?;
        let view = DriveView::new(view, drive, &artifacts)?;
        let visible = view.visible();
        let trajectory = drive.trajectory()?;
        let clips = match source {
            LabelSource::Clips(method) => Some(clusters(drive, method)?),
            LabelSource::Dense => None,
        };
        for frame in kept_frames(&artifacts, 1) {
            let labels = frame_labels(&artifacts, &gt, clips.as_ref(), frame, num_classes)?;
            out.push(SegSample {
                image: view.image(&artifacts, frame)?,
                labels: view.labels(labels),
                visible: visible.clone(),
                recording,
                pose: artifacts
                    .frames
                    .get(frame)
                    .filter(|f| f.index == frame)
                    .and_then(|f| trajectory.pose_at(f.timestamp)),
            });
        }
    }
    Ok(out)
}

/// Predictions and truths of the held-out frames.
pub(crate) struct Evaluation {
    predictions: Vec<Prediction>,
    truths: Vec<Vec<u8>>,
    weak: Vec<Vec<u8>>,
    /// (drive, frame) of each row.
    frames: Vec<(usize, usize)>,
}

/// The gains `model` wants on `drive`'s frames, measured as the service measures a stored
/// recording's (color constancy; identity for a model without it).
pub(crate) fn drive_gains(
    model: &SegmentationModel,
    drive: &PreparedDrive,
) -> Result<ColorGains, ExperimentError> {
    if !model.uses_color_constancy() {
        return Ok(ColorGains::IDENTITY);
    }
    model
        .recording_gains(&ground_sample(drive)?)
        .map_err(seg_err)
}

/// The gray-world gains alone (the drive's mean ground color; what the service served before
/// class colors), for comparison.
pub(crate) fn gray_world_gains(
    model: &SegmentationModel,
    drive: &PreparedDrive,
) -> Result<ColorGains, ExperimentError> {
    let mut color = GroundColor::default();
    for bev in ground_sample(drive)? {
        color.add(&bev.rgb, &bev.visible);
    }
    Ok(model.color_gains(&color))
}

fn ground_sample(drive: &PreparedDrive) -> Result<Vec<BevImage>, ExperimentError> {
    let dir = drive.bundle_dir();
    recording_ground_sample(&bundle_input(&dir)?, GROUND_COLOR_FRAMES)
        .map_err(|e| ExperimentError::Other(format!("{}: {e}", dir.display())))
}

/// How frames reach a model when it is scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum FrameColors {
    /// Scaled by the model's color constancy per drive, as the service serves masks.
    AsServed,
    /// As recorded (what the model sees without color constancy).
    AsRecorded,
    /// Scaled by these gains (every drive alike).
    Given(ColorGains),
}

pub(crate) fn predict_drives(
    model: &SegmentationModel,
    drives: &[PreparedDrive],
    weak_method: Option<&str>,
    stride: usize,
    colors: FrameColors,
) -> Result<Evaluation, ExperimentError> {
    predict_drives_in_view(model, drives, weak_method, stride, colors, View::Bev)
}

/// [`predict_drives`] for a model of `view`: its predictions read back in the BEV grid, so
/// that they are scored on the same truth.
pub(crate) fn predict_drives_in_view(
    model: &SegmentationModel,
    drives: &[PreparedDrive],
    weak_method: Option<&str>,
    stride: usize,
    colors: FrameColors,
    view: View,
) -> Result<Evaluation, ExperimentError> {
    // Scored as the service predicts: in the device's inference precision.
    let copy = model.inference_copy().map_err(seg_err)?;
    let model = copy.as_ref().unwrap_or(model);
    let k = model.num_classes();
    let mut eval = Evaluation {
        predictions: Vec::new(),
        truths: Vec::new(),
        weak: Vec::new(),
        frames: Vec::new(),
    };
    for (d, drive) in drives.iter().enumerate() {
        let artifacts = drive.artifacts()?;
        let gt = GroundTruth::load(&drive.gt_dir()).map_err(gt_err)?;
        let view = DriveView::new(view, drive, &artifacts)?;
        let visible = view.visible();
        let bev_size = (
            artifacts.manifest.bev.width() as u32,
            artifacts.manifest.bev.height() as u32,
        );
        let clips = match weak_method {
            Some(m) => Some(clusters(drive, m)?),
            None => None,
        };
        let gains = match colors {
            FrameColors::AsServed => drive_gains(model, drive)?,
            FrameColors::AsRecorded => ColorGains::IDENTITY,
            FrameColors::Given(gains) => gains,
        };
        for group in kept_frames(&artifacts, stride).chunks(8) {
            let images = group
                .iter()
                .map(|&f| view.image(&artifacts, f).map(|image| gains.applied(&image)))
                .collect::<Result<Vec<_>, _>>()?;
            let inputs: Vec<(&RgbImage, &[bool])> =
                images.iter().map(|i| (i, &visible[..])).collect();
            let predictions = model.predict_batch(&inputs).map_err(seg_err)?;
            eval.predictions
                .extend(predictions.into_iter().map(|p| view.to_bev(p, bev_size)));
            for &f in group {
                eval.truths
                    .push(gt.mask(f).map_err(gt_err)?.unwrap_or_default());
                if let Some(clips) = &clips {
                    eval.weak
                        .push(frame_labels(&artifacts, &gt, Some(clips), f, k)?);
                }
                eval.frames.push((d, f));
            }
        }
    }
    Ok(eval)
}

/// Clusters matched to classes by the Hungarian algorithm on the pixel counts of the held-out
/// masks; the identity for the supervised model.
pub(crate) fn pixel_matching(
    eval: &Evaluation,
    k: usize,
    classes: usize,
    identity: bool,
) -> Matching {
    if identity {
        return Matching {
            cluster_to_class: (0..k).map(|c| (c < classes).then_some(c)).collect(),
            num_classes: classes,
        };
    }
    let mut counts = vec![vec![0u64; classes]; k];
    for (p, t) in eval.predictions.iter().zip(&eval.truths) {
        for (&p, &t) in p.classes.iter().zip(t) {
            if p != IGNORE && t != IGNORE && (p as usize) < k && (t as usize) < classes {
                counts[p as usize][t as usize] += 1;
            }
        }
    }
    Matching {
        cluster_to_class: hungarian_max(&counts),
        num_classes: classes,
    }
}

pub(crate) fn score(
    eval: &Evaluation,
    matching: &Matching,
) -> Result<(SegmentationScores, Option<f64>), ExperimentError> {
    let metric = |e: crate::evaluate::metrics::MetricError| ExperimentError::Other(e.to_string());
    let mut acc = SegmentationAccumulator::new(matching.clone());
    for (p, t) in eval.predictions.iter().zip(&eval.truths) {
        acc.add(&p.classes, t).map_err(metric)?;
    }
    let weak = if eval.weak.is_empty() {
        None
    } else {
        let mut w = WeakLabelScores::default();
        for (l, t) in eval.weak.iter().zip(&eval.truths) {
            w.add(l, t, matching).map_err(metric)?;
        }
        Some(w.recall)
    };
    Ok((acc.finish(), weak))
}

/// Writes the color PNGs of a few held-out frames: input, ground truth and each model's mask
/// (clusters recolored by their matched class so the colors compare).
fn write_examples(
    config: &SegExperimentConfig,
    drives: &[PreparedDrive],
    name: &str,
    eval: &Evaluation,
    matching: &Matching,
    picks: &[usize],
    images: &mut Vec<String>,
) -> Result<(), ExperimentError> {
    let dir = config.results_dir.join("img");
    std::fs::create_dir_all(&dir).map_err(|e| image_err(&dir, e))?;
    for &i in picks {
        let Some(&(d, frame)) = eval.frames.get(i) else {
            continue;
        };
        let artifacts = drives[d].artifacts()?;
        let mut p = eval.predictions[i].clone();
        for c in p.classes.iter_mut().filter(|c| **c != IGNORE) {
            *c = matching.class_of(*c).map_or(IGNORE - 1, |t| t as u8);
        }
        let file = format!("seg_{name}_{frame:06}.png");
        let path = dir.join(&file);
        std::fs::write(&path, color_png(&p, None).map_err(seg_err)?)
            .map_err(|e| image_err(&path, e))?;
        images.push(file);
        if name == "supervised" {
            let input = format!("seg_input_{frame:06}.png");
            let path = dir.join(&input);
            bev_image(&artifacts, frame)?
                .save(&path)
                .map_err(|e| image_err(&path, e))?;
            let truth = Prediction {
                classes: eval.truths[i].clone(),
                confidence: vec![1.0; eval.truths[i].len()],
                ..p.clone()
            };
            let file = format!("seg_truth_{frame:06}.png");
            let path = dir.join(&file);
            std::fs::write(&path, color_png(&truth, None).map_err(seg_err)?)
                .map_err(|e| image_err(&path, e))?;
            images.extend([input, file]);
        }
    }
    Ok(())
}

fn short_name(source: &LabelSource) -> String {
    match source {
        LabelSource::Clips(m) => m.clone(),
        LabelSource::Dense => "supervised".into(),
    }
}

fn train_model(
    config: &SegExperimentConfig,
    drives: &[PreparedDrive],
    samples: &[SegSample],
    source: &LabelSource,
    epochs: usize,
    init: Option<&SegmentationModel>,
    log: &dyn Fn(&str),
) -> Result<(SegmentationModel, f64), ExperimentError> {
    let seg_config = SegmentationConfig {
        net: config.net.clone(),
        train: TrainConfig {
            epochs,
            ..config.train.clone()
        },
        class_weights: Vec::new(),
        color_reference: None,
        class_colors: None,
        lineage: Lineage {
            labels: source.name(),
            parent: init.map(|m| m.config.lineage.labels.clone()),
        },
    };
    let bev = drives
        .first()
        .ok_or_else(|| ExperimentError::Other("no training drive".into()))?
        .artifacts()?
        .manifest
        .bev;
    let mut labeller = self_training_labeller(
        &seg_config.train.self_training,
        &bev,
        seg_config.net.num_classes,
    )
    .map_err(|e| ExperimentError::Other(format!("self-training: {e}")))?;
    let started = Instant::now();
    let model = train_self_labelled(
        samples,
        &seg_config,
        init,
        config.device,
        &Log(log),
        labeller.as_mut(),
    )
    .map_err(seg_err)?;
    Ok((model, started.elapsed().as_secs_f64()))
}

/// A model saved by an earlier run with the same configuration, so reruns only train what
/// is new (e.g. once the clustering experiment's labels appear).
fn cached_model(
    config: &SegExperimentConfig,
    dir: &Path,
    epochs: usize,
) -> Option<(SegmentationModel, f64)> {
    let model = SegmentationModel::load(dir, config.device).ok()?;
    let same = model.config.net == config.net
        && model.config.train
            == TrainConfig {
                epochs,
                ..config.train.clone()
            };
    let seconds = model
        .metrics
        .as_ref()
        .and_then(|m| m.get("train_seconds"))
        .and_then(|v| v.as_f64())?;
    same.then_some((model, seconds))
}

/// Runs the experiment and writes `segmentation.md` and its images.
pub fn run(
    config: &SegExperimentConfig,
    log: &dyn Fn(&str),
) -> Result<SegExperimentReport, ExperimentError> {
    let k = config.net.num_classes as usize;
    log("preparing drives");
    let train_drives = prepare(config, &config.train_seeds, Condition::Day)?;
    let heldout = prepare(config, &config.heldout_seeds, Condition::Day)?;
    let dusk_train = prepare(config, &config.dusk_finetune_seeds, Condition::Dusk)?;
    let dusk_heldout = prepare(config, &config.dusk_heldout_seeds, Condition::Dusk)?;
    let classes = GroundTruth::load(&train_drives[0].gt_dir())
        .map_err(gt_err)?
        .meta
        .classes;

    let has =
        |drives: &[PreparedDrive], m: &str| drives.iter().all(|d| d.assignments_path(m).is_file());
    let mut sources = Vec::new();
    let mut missing = Vec::new();
    let mut recall_on_training = Vec::new();
    for m in AUDIO_METHODS {
        if has(&train_drives, m) {
            sources.push(LabelSource::Clips(m.into()));
            if !has(&heldout, m) {
                recall_on_training.push(m.to_string());
            }
        } else {
            missing.push(m.to_string());
        }
    }
    sources.push(LabelSource::Clips(GROUND_TRUTH_METHOD.into()));
    sources.push(LabelSource::Dense);

    let mut rows = Vec::new();
    let mut images = Vec::new();
    let mut models = Vec::new();
    let models_dir = config.work_dir.join("segmentation-models");
    for source in &sources {
        let dir = models_dir.join(short_name(source));
        let (mut model, seconds) = match cached_model(config, &dir, config.train.epochs) {
            Some(cached) => {
                log(&format!(
                    "reusing the model trained on {} labels",
                    source.name()
                ));
                cached
            }
            None => {
                log(&format!("training on {} labels", source.name()));
                let s = samples(&train_drives, source, k)?;
                train_model(
                    config,
                    &train_drives,
                    &s,
                    source,
                    config.train.epochs,
                    None,
                    log,
                )?
            }
        };
        let (weak, weak_on_training) = match source {
            LabelSource::Clips(m) if recall_on_training.contains(m) => (None, Some(m.as_str())),
            LabelSource::Clips(m) => (Some(m.as_str()), None),
            LabelSource::Dense => (None, None),
        };
        let eval = predict_drives(
            &model,
            &heldout,
            weak,
            config.eval_stride,
            FrameColors::AsServed,
        )?;
        let matching = pixel_matching(&eval, k, classes.len(), *source == LabelSource::Dense);
        let (scores, mut recall) = score(&eval, &matching)?;
        if let Some(m) = weak_on_training {
            // The held-out drives have no labels from this method: the weak labels' recall
            // is taken on the training drives (masks there are not scored).
            let on_train = predict_drives(
                &model,
                &train_drives,
                Some(m),
                config.eval_stride,
                FrameColors::AsServed,
            )?;
            recall = score(&on_train, &matching)?.1;
        }
        log(&format!("  held-out day mIoU {:.3}", scores.miou));
        let n = eval.frames.len();
        write_examples(
            config,
            &heldout,
            &short_name(source),
            &eval,
            &matching,
            &[n / 3, 2 * n / 3],
            &mut images,
        )?;
        let row = RowScores {
            labels: source.name(),
            segmentation: scores,
            weak_label_recall: recall,
            train_seconds: seconds,
            epochs: model.curve.epochs.clone(),
        };
        model.metrics = serde_json::to_value(&row).ok();
        model.save(&dir).map_err(seg_err)?;
        rows.push(row);
        models.push((source.clone(), model));
    }

    let dusk = dusk_experiment(config, &models, &rows, &dusk_train, &dusk_heldout, log)?;
    let report = SegExperimentReport {
        classes,
        rows,
        missing,
        recall_on_training,
        dusk,
        images,
    };
    write_markdown(config, &report)?;
    Ok(report)
}

/// The dusk experiment for each clip label source with labels on the dusk fine-tuning drives:
/// SE-R (the audio model) and ground-truth clip classes; DEC is left out to save time.
fn dusk_experiment(
    config: &SegExperimentConfig,
    models: &[(LabelSource, SegmentationModel)],
    rows: &[RowScores],
    dusk_train: &[PreparedDrive],
    dusk_heldout: &[PreparedDrive],
    log: &dyn Fn(&str),
) -> Result<Vec<DuskScores>, ExperimentError> {
    if dusk_train.is_empty() || dusk_heldout.is_empty() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for ((source, day_model), day_row) in models.iter().zip(rows) {
        let LabelSource::Clips(method) = source else {
            continue;
        };
        if method == "dec"
            || !dusk_train
                .iter()
                .all(|d| d.assignments_path(method).is_file())
        {
            continue;
        }
        out.push(dusk_one(
            config,
            source,
            method,
            day_model,
            day_row,
            dusk_train,
            dusk_heldout,
            log,
        )?);
    }
    Ok(out)
}

/// One label source's day model on the held-out dusk drives, before and after fine-tuning.
#[allow(clippy::too_many_arguments)]
fn dusk_one(
    config: &SegExperimentConfig,
    source: &LabelSource,
    method: &str,
    day_model: &SegmentationModel,
    day_row: &RowScores,
    dusk_train: &[PreparedDrive],
    dusk_heldout: &[PreparedDrive],
    log: &dyn Fn(&str),
) -> Result<DuskScores, ExperimentError> {
    let k = config.net.num_classes as usize;
    let classes = day_row.segmentation.per_class_iou.len();
    let eval_before = predict_drives(
        day_model,
        dusk_heldout,
        None,
        config.eval_stride,
        FrameColors::AsServed,
    )?;
    let before_matching = pixel_matching(&eval_before, k, classes, false);
    let (before, _) = score(&eval_before, &before_matching)?;
    log(&format!("dusk before fine-tuning: mIoU {:.3}", before.miou));
    log(&format!(
        "fine-tuning on dusk drives with {method} labels, {} epochs",
        config.finetune_epochs
    ));
    let s = samples(dusk_train, source, k)?;
    let (tuned, seconds) = train_model(
        config,
        dusk_train,
        &s,
        source,
        config.finetune_epochs,
        Some(day_model),
        log,
    )?;
    drop(s);
    let eval_after = predict_drives(
        &tuned,
        dusk_heldout,
        None,
        config.eval_stride,
        FrameColors::AsServed,
    )?;
    let after_matching = pixel_matching(&eval_after, k, classes, false);
    let (after, _) = score(&eval_after, &after_matching)?;
    log(&format!("dusk after fine-tuning: mIoU {:.3}", after.miou));
    let mut images = Vec::new();
    let n = eval_after.frames.len();
    write_examples(
        config,
        dusk_heldout,
        &format!("dusk_before_{method}"),
        &eval_before,
        &before_matching,
        &[n / 2],
        &mut images,
    )?;
    write_examples(
        config,
        dusk_heldout,
        &format!("dusk_after_{method}"),
        &eval_after,
        &after_matching,
        &[n / 2],
        &mut images,
    )?;
    tuned
        .save(
            &config
                .work_dir
                .join("segmentation-models")
                .join(format!("dusk-{method}")),
        )
        .map_err(seg_err)?;
    Ok(DuskScores {
        labels: method.to_string(),
        day: day_row.segmentation.miou,
        before,
        after,
        finetune_epochs: config.finetune_epochs,
        finetune_seconds: seconds,
        images,
    })
}

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

fn write_markdown(
    config: &SegExperimentConfig,
    report: &SegExperimentReport,
) -> Result<(), ExperimentError> {
    let mut md = String::new();
    md.push_str(
        "# Segmentation from audio-cluster labels (Table II analogue) and dusk adaptation\n\n",
    );
    md.push_str(&format!(
        "Written by `{}` (`src/experiment/segmentation.rs`).\n\n",
        config.command
    ));
    md.push_str(&format!(
        "Drives: {} min each; training day seeds {:?}, held-out day seeds {:?}, dusk fine-tuning \
         seeds {:?}, held-out dusk seeds {:?}. Network: EfficientNet-Lite0 (ImageNet) + light \
         decoder, {} classes; {} epochs, batch {}, Adam lr {} with poly decay {}, frozen encoder \
         blocks {}, training crops: {}. Held-out frames scored: one kept frame in {}. The \
         training column is the time of the run that trained the model (a rerun reuses saved \
         models of the same configuration). Device: {:?}.\n\n",
        config.minutes,
        config.train_seeds,
        config.heldout_seeds,
        config.dusk_finetune_seeds,
        config.dusk_heldout_seeds,
        config.net.num_classes,
        config.train.epochs,
        config.train.batch_size,
        config.train.lr,
        config.train.poly_power,
        config.train.frozen_blocks,
        config
            .train
            .augment
            .crop_side
            .map_or("none (whole frames)".to_string(), |c| format!(
                "random {c} × {c}"
            )),
        config.eval_stride,
        config.device,
    ));
    for note in &config.notes {
        md.push_str(&format!("- {note}\n"));
    }
    if !config.notes.is_empty() {
        md.push('\n');
    }
    md.push_str("## Held-out day drives\n\n");
    md.push_str(
        "IoU (%) per class on the dense ground-truth masks of the held-out drives, clusters \
         matched to classes by the Hungarian algorithm on the held-out pixels (identity for the \
         supervised model); weak-label recall: the share of the held-out drives' path pixels \
         whose label (under the same matching) is the true class.\n\n",
    );
    let supervised = report
        .rows
        .iter()
        .find(|r| r.weak_label_recall.is_none())
        .map(|r| r.segmentation.miou);
    md.push_str("| labels |");
    for c in &report.classes {
        md.push_str(&format!(" {c} |"));
    }
    md.push_str(" mIoU | of supervised | pixel acc. | weak-label recall | training |\n|---|");
    for _ in 0..report.classes.len() + 5 {
        md.push_str("---|");
    }
    md.push('\n');
    for r in &report.rows {
        md.push_str(&format!("| {} |", r.labels));
        for iou in &r.segmentation.per_class_iou {
            md.push_str(&format!(" {} |", iou.map_or("–".into(), pct)));
        }
        let share = supervised.filter(|s| *s > 0.0).map_or("–".into(), |s| {
            format!("{:.0}%", 100.0 * r.segmentation.miou / s)
        });
        md.push_str(&format!(
            " {} | {} | {} | {} | {:.0} s |\n",
            pct(r.segmentation.miou),
            share,
            pct(r.segmentation.pixel_accuracy),
            r.weak_label_recall.map_or("–".into(), pct),
            r.train_seconds
        ));
    }
    md.push('\n');
    if !report.missing.is_empty() {
        md.push_str(&format!(
            "Not run: {} — no `assignments/<method>.json` from `terrasense experiment \
             clustering` for these drives in the work folder. `ground-truth` is each clip's \
             true majority class: the upper bound of audio labelling.\n\n",
            report.missing.join(", ")
        ));
    }
    if !report.recall_on_training.is_empty() {
        md.push_str(&format!(
            "Weak-label recall of {} is on the training drives: the clustering experiment \
             wrote no labels for the held-out drives.\n\n",
            report.recall_on_training.join(", ")
        ));
    }
    md.push_str("## Dusk\n\n");
    if report.dusk.is_empty() {
        md.push_str("Not run (no dusk drives or no clip labels for them).\n\n");
    } else {
        md.push_str(
            "Each day model scored on the held-out dusk drives before and after fine-tuning on \
             the dusk fine-tuning drives labelled by the same clip labels (mIoU, %; clusters \
             matched on the held-out dusk pixels).\n\n| labels | held-out day | dusk before \
             | dusk after | fine-tuning |\n|---|---|---|---|---|\n",
        );
        for d in &report.dusk {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} epochs, {:.0} s |\n",
                d.labels,
                pct(d.day),
                pct(d.before.miou),
                pct(d.after.miou),
                d.finetune_epochs,
                d.finetune_seconds
            ));
        }
        md.push('\n');
    }
    md.push_str("## Example masks\n\nColors by matched class: ");
    for (i, c) in report.classes.iter().enumerate() {
        let [r, g, b] = palette(i as u8);
        md.push_str(&format!("{c} = rgb({r}, {g}, {b}); "));
    }
    md.push_str("black: not seen.\n\n");
    let dusk_images = report.dusk.iter().flat_map(|d| &d.images);
    for file in report.images.iter().chain(dusk_images) {
        md.push_str(&format!("![{file}](img/{file})\n"));
    }
    md.push_str("\n## Training curves\n\n");
    for r in &report.rows {
        let losses: Vec<String> = r.epochs.iter().map(|e| format!("{:.3}", e.loss)).collect();
        md.push_str(&format!(
            "- {}: loss per epoch {}\n",
            r.labels,
            losses.join(", ")
        ));
    }
    let path = config.results_dir.join("segmentation.md");
    std::fs::create_dir_all(&config.results_dir).map_err(|e| image_err(&config.results_dir, e))?;
    std::fs::write(&path, md).map_err(|e| image_err(&path, e))
}

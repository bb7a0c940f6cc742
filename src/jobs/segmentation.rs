//! The job kinds of the visual stages: `train_segmentation` (weak labels from a clustering's
//! clip assignments, the segmentation network trained on them, saved as a model version with
//! its lineage) and `finetune` (new recordings labelled by an existing audio model and
//! clustering, an existing version trained further on them: the lifelong-learning step).

use std::collections::HashMap;
use std::sync::Arc;

use serde::Deserialize;
use serde_json::json;

use super::context::JobContext;
use super::learning::{newest_of_dataset, relative_to, write_version, ClusterAssigner};
use super::mapping::{load_recording_input, recording_trajectory};
use super::registry::JobError;
use super::stages::{preprocess_recording, resolve_recordings, retry, stage_error, StageEnv};
use crate::clustering::{most_confident, Assignment, LABEL_SHARE};
use crate::geometry::Trajectory;
use crate::mapping::self_training_labeller;
use crate::preprocess::{Artifacts, PreprocessParams};
use crate::segmentation::{
    self, weak_label_image, Architecture, ClipClusters, EpochStats, Lineage, SegNetConfig,
    SegSample, SegmentationConfig, SegmentationError, SegmentationModel, SelfTraining, TrainConfig,
};
use crate::store::datasets;
use crate::store::models::{self, ModelKind, NewModel};
use crate::training::EpochStep;

pub const TRAIN_SEGMENTATION: &str = "train_segmentation";
pub const FINETUNE: &str = "finetune";

fn abort(e: impl std::fmt::Display) -> JobError {
    JobError::Abort(e.to_string())
}

fn segmentation_error(e: SegmentationError) -> JobError {
    match e {
        SegmentationError::Cancelled { .. } => JobError::Cancelled,
        SegmentationError::Io { .. } => JobError::Retry(e.to_string()),
        _ => JobError::Abort(e.to_string()),
    }
}

/// Which BEV cells the camera sees, from the artifact folder's `visibility.png`.
fn visibility(artifacts: &Artifacts) -> Result<Arc<[bool]>, JobError> {
    let path = artifacts.root.join("visibility.png");
    let image = image::open(&path)
        .map_err(|e| abort(format!("{}: {e}", path.display())))?
        .into_luma8();
    Ok(image.pixels().map(|p| p.0[0] > 127).collect())
}

/// The weakly labelled BEV images of one preprocessed recording (numbered `recording` in
/// the training set): frames with at least one labelled path pixel, with their poses where
/// `trajectory` is given; at most `max_frames` of them, evenly spaced over the drive, when
/// given.
fn weak_samples(
    artifacts: &Artifacts,
    clusters: &ClipClusters,
    recording: usize,
    trajectory: Option<&Trajectory>,
    max_frames: Option<usize>,
    out: &mut Vec<SegSample>,
) -> Result<(), JobError> {
    let visible = visibility(artifacts)?;
    let mut labelled = Vec::new();
    for frame in artifacts
        .frames
        .iter()
        .filter(|f| f.kept && f.labelled_cells > 0)
    {
        let labels = weak_label_image(
            &artifacts.labels(frame.index).map_err(stage_error)?,
            clusters,
        );
        if labels.iter().any(|&l| l != segmentation::IGNORE) {
            labelled.push((frame, labels));
        }
    }
    let n = labelled.len();
    let take = max_frames.map_or(n, |m| m.min(n));
    // Indices k·n/take are increasing, so one pass picks them in order.
    let mut wanted = (0..take).map(|k| k * n / take).peekable();
    for (i, (frame, labels)) in labelled.into_iter().enumerate() {
        if wanted.peek() != Some(&i) {
            continue;
        }
        wanted.next();
        let path = artifacts.bev_path(frame.index);
        let image = image::open(&path)
            .map_err(|e| abort(format!("{}: {e}", path.display())))?
            .into_rgb8();
        out.push(SegSample {
            image,
            labels,
            visible: Arc::clone(&visible),
            recording,
            pose: trajectory.and_then(|t| t.pose_at(frame.timestamp)),
        });
    }
    Ok(())
}

/// Per-epoch progress, mapped into the job's progress after the data stage.
struct EpochProgress<'a> {
    ctx: &'a JobContext,
    stage: &'static str,
    offset: f64,
}

impl segmentation::TrainProgress<segmentation::EpochStats> for EpochProgress<'_> {
    fn epoch_done(&self, done: usize, epochs: usize, stats: &EpochStats) {
        self.ctx.progress(
            self.offset + (1.0 - self.offset) * done as f64 / epochs.max(1) as f64,
            self.stage,
            &format!(
                "epoch {done} of {epochs}: loss {:.4} ({:.1} s)",
                stats.loss, stats.seconds
            ),
        );
    }

    fn step(&self, step: &EpochStep) {
        self.ctx.progress(
            self.offset + (1.0 - self.offset) * step.fraction(),
            self.stage,
            &format!(
                "epoch {} of {}: {} of {} {}",
                step.epoch,
                step.epochs,
                step.done,
                step.total,
                step.work.words()
            ),
        );
    }

    fn cancelled(&self) -> bool {
        self.ctx.is_cancelled()
    }
}

/// The preprocessing an audio model was trained on (clip length, STFT), so the clips a
/// clustering assigned are the clips of the artifacts read here.
fn clustering_preprocess(
    env: &StageEnv,
    ctx: &JobContext,
    clustering_id: &str,
) -> Result<PreprocessParams, JobError> {
    let row = ctx
        .block_on(models::get_clustering(&env.db, clustering_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no clustering {clustering_id}")))?;
    let model_id = row
        .audio_model_id
        .ok_or_else(|| abort(format!("clustering {clustering_id} has no audio model")))?;
    let model = ctx
        .block_on(models::get_model(&env.db, ModelKind::Audio, &model_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no audio model {model_id}")))?;
    let config: super::learning::AudioModelConfig = serde_json::from_str(&model.config_json)
        .map_err(|e| abort(format!("audio model {model_id}: config: {e}")))?;
    Ok(config.preprocess)
}

/// Saves a trained version and records its row.
fn save_version(
    env: &StageEnv,
    ctx: &JobContext,
    model: &SegmentationModel,
    clustering_id: &str,
    parent_id: Option<String>,
    metrics: serde_json::Value,
) -> Result<String, JobError> {
    let id = uuid::Uuid::new_v4().to_string();
    let dir = write_version(
        &env.blobs.tmp_dir(),
        &env.data_dir.models_dir(),
        &id,
        |tmp| {
            model.save(tmp).map_err(segmentation_error)?;
            std::fs::write(tmp.join("done"), b"")
                .map_err(|e| retry(format!("{}: {e}", tmp.display())))
        },
    )?;
    let row = ctx
        .block_on(models::insert_model(
            &env.db,
            &NewModel {
                id,
                kind: ModelKind::Segmentation,
                dataset_id: ctx.dataset_id.clone(),
                job_id: Some(ctx.job_id.clone()),
                parent_id,
                clustering_id: Some(clustering_id.to_string()),
                path: relative_to(env, &dir),
                config_json: serde_json::to_string(&model.config).map_err(abort)?,
                metrics_json: metrics.to_string(),
            },
        ))
        .map_err(retry)?;
    Ok(row.id)
}

/// Payload of `train_segmentation`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainSegmentationRequest {
    /// The newest clustering of the job's dataset when absent.
    clustering_id: Option<String>,
    #[serde(default)]
    train: TrainConfig,
    /// Decoder widths; the number of classes is the clustering's.
    #[serde(default)]
    net: NetWidths,
    /// Share of each cluster's clips, most confident first, whose clusters label the path
    /// (the rest stay unlabelled); 1 labels with every clip.
    #[serde(default = "default_label_share")]
    label_share: f64,
}

fn default_label_share() -> f64 {
    LABEL_SHARE
}

/// `label_share` as a checked share in (0, 1].
fn check_label_share(share: f64) -> Result<f64, JobError> {
    if share > 0.0 && share <= 1.0 {
        Ok(share)
    } else {
        Err(abort(format!("label_share must be in (0, 1], not {share}")))
    }
}

#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct NetWidths {
    decoder_channels: i64,
    skip_channels: i64,
    architecture: Architecture,
}

impl Default for NetWidths {
    fn default() -> Self {
        let d = SegNetConfig::default();
        Self {
            decoder_channels: d.decoder_channels,
            skip_channels: d.skip_channels,
            architecture: d.architecture,
        }
    }
}

/// The clustering's assignments as a clip → cluster lookup per recording, each cluster's
/// `label_share` most confident clips only (rows without a confidence, from clusterings made
/// before it was stored, all count as confident).
fn stored_clusters(
    env: &StageEnv,
    ctx: &JobContext,
    clustering_id: &str,
    num_classes: usize,
    label_share: f64,
) -> Result<HashMap<String, ClipClusters>, JobError> {
    let rows = ctx
        .block_on(models::assignments(&env.db, clustering_id, None))
        .map_err(retry)?;
    let scored: Vec<Assignment> = rows
        .iter()
        .map(|r| Assignment {
            cluster: usize::try_from(r.cluster).unwrap_or(usize::MAX),
            confidence: r.confidence.map_or(1.0, |c| c as f32),
        })
        .collect();
    let keep = most_confident(&scored, num_classes, label_share);
    let mut pairs: HashMap<String, Vec<(usize, Option<usize>)>> = HashMap::new();
    for ((row, a), keep) in rows.iter().zip(&scored).zip(keep) {
        let clip = usize::try_from(row.clip_index).unwrap_or(usize::MAX);
        pairs
            .entry(row.recording_id.clone())
            .or_default()
            .push((clip, keep.then_some(a.cluster)));
    }
    Ok(pairs
        .into_iter()
        .map(|(recording, p)| (recording, ClipClusters::from_pairs(p)))
        .collect())
}

pub fn train_segmentation_job(
    env: &StageEnv,
    ctx: &JobContext,
) -> Result<serde_json::Value, JobError> {
    let started = std::time::Instant::now();
    let request: TrainSegmentationRequest = ctx.params()?;
    let clustering_id = match request.clustering_id {
        Some(id) => id,
        None => newest_of_dataset(
            ctx,
            "clustering",
            super::learning::CLUSTER,
            |d| async move { models::newest_clustering_id(&env.db, &d).await },
        )?,
    };
    let clustering = ctx
        .block_on(models::get_clustering(&env.db, &clustering_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no clustering {clustering_id}")))?;
    let preprocess = clustering_preprocess(env, ctx, &clustering_id)?;
    let (recording_ids, preprocess) = resolve_recordings(env, ctx, None, preprocess)?;
    let label_share = check_label_share(request.label_share)?;
    let clusters = stored_clusters(
        env,
        ctx,
        &clustering_id,
        clustering.num_classes as usize,
        label_share,
    )?;
    let no_labels = ClipClusters::from_pairs([]);
    let mut samples = Vec::new();
    let mut bev = None;
    for (i, recording_id) in recording_ids.iter().enumerate() {
        let n = recording_ids.len() as f64;
        let pre = preprocess_recording(
            env,
            ctx,
            recording_id,
            &preprocess,
            (0.1 * i as f64 / n, 0.1 / n),
        )?;
        let artifacts =
            Artifacts::open(&env.data_dir.root().join(&pre.path)).map_err(stage_error)?;
        let recording_clusters = clusters.get(recording_id).unwrap_or(&no_labels);
        let input = load_recording_input(env, ctx, recording_id)?;
        let trajectory = recording_trajectory(&input, recording_id)?;
        weak_samples(
            &artifacts,
            recording_clusters,
            i,
            Some(&trajectory),
            None,
            &mut samples,
        )?;
        bev = Some(input.bev);
        ctx.checkpoint()?;
    }
    if samples.is_empty() {
        return Err(abort("no frame of the dataset has a labelled path pixel"));
    }
    ctx.progress(
        0.1,
        TRAIN_SEGMENTATION,
        &format!("{} weakly labelled frames", samples.len()),
    );
    let config = SegmentationConfig {
        net: SegNetConfig {
            num_classes: clustering.num_classes,
            decoder_channels: request.net.decoder_channels,
            skip_channels: request.net.skip_channels,
            architecture: request.net.architecture,
        },
        train: request.train,
        class_weights: Vec::new(),
        lineage: Lineage {
            labels: clustering_id.clone(),
            parent: None,
        },
        color_reference: None,
        class_colors: None,
    };
    let bev = bev.ok_or_else(|| abort("the dataset has no recording"))?;
    let mut labeller =
        self_training_labeller(&config.train.self_training, &bev, config.net.num_classes)
            .map_err(|e| abort(format!("self-training: {e}")))?;
    let model = segmentation::train_self_labelled(
        &samples,
        &config,
        None,
        env.device,
        &EpochProgress {
            ctx,
            stage: TRAIN_SEGMENTATION,
            offset: 0.1,
        },
        labeller.as_mut(),
    )
    .map_err(segmentation_error)?;
    let metrics = json!({
        "frames": samples.len(),
        "epochs": model.curve.epochs.len(),
        "final_loss": model.curve.epochs.last().map(|e| e.loss),
        "train_seconds": started.elapsed().as_secs_f64(),
    });
    let id = save_version(env, ctx, &model, &clustering_id, None, metrics.clone())?;
    ctx.progress(1.0, TRAIN_SEGMENTATION, "done");
    Ok(json!({ "segmentation_model_id": id, "clustering_id": clustering_id, "metrics": metrics }))
}

/// Payload of `finetune`: the job's dataset holds the new recordings.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FinetuneRequest {
    /// The version to start from.
    segmentation_model_id: String,
    /// Labels the new clips; the clustering that labelled the version when absent.
    clustering_id: Option<String>,
    /// The new recordings; the job's dataset's when absent.
    recording_ids: Option<Vec<String>>,
    #[serde(default = "default_finetune_epochs")]
    epochs: usize,
    /// Training settings other than the epochs; the version's own when absent.
    train: Option<TrainConfig>,
    /// Adam's initial learning rate; [`FINETUNE_LR_SCALE`] times the version's own when
    /// absent (also when `train` is given).
    lr: Option<f64>,
    /// Share of each cluster's new clips, most confident first, that label the path.
    #[serde(default = "default_label_share")]
    label_share: f64,
    /// Frames of the version's own dataset trained on beside the new ones, per new frame
    /// ([`DEFAULT_REPLAY`]; 0: the new recordings alone).
    #[serde(default = "default_replay")]
    replay: f64,
}

fn default_finetune_epochs() -> usize {
    10
}

/// A fine-tuning's learning rate against the version's own when not given. A trained
/// model restarted at its first learning rate leaves its optimum: on the dusk drives of three
/// worlds (5 minutes) that lost 5–10 points of held-out day mIoU, where a tenth of it, with
/// replay, kept the day within 3 points (docs/results/adaptation.md).
pub const FINETUNE_LR_SCALE: f64 = 0.1;

/// Replayed frames per new frame when not given: as many old frames as new ones. At a tenth
/// of the learning rate, fine-tuning on the new drive alone still lost 9.2 points of held-out
/// day on one world of three; with replay no world lost more than 2.8, and the mean of dusk
/// and day over the three was 88.3 against 87.5 (docs/results/adaptation.md).
pub const DEFAULT_REPLAY: f64 = 1.0;

fn default_replay() -> f64 {
    DEFAULT_REPLAY
}

/// `replay` as a checked ratio: finite and not negative.
fn check_replay(replay: f64) -> Result<f64, JobError> {
    if replay.is_finite() && replay >= 0.0 {
        Ok(replay)
    } else {
        Err(abort(format!(
            "replay must be a finite number >= 0, not {replay}"
        )))
    }
}

/// The recordings whose frames a fine-tuning replays: the parent version's dataset's, less
/// the new ones.
fn replay_recordings(
    env: &StageEnv,
    ctx: &JobContext,
    dataset_id: Option<&str>,
    new: &[String],
) -> Result<Vec<String>, JobError> {
    let Some(dataset_id) = dataset_id else {
        return Ok(Vec::new());
    };
    let dataset = ctx
        .block_on(datasets::get(&env.db, dataset_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no dataset {dataset_id}")))?;
    Ok(dataset
        .recording_ids
        .into_iter()
        .filter(|id| !new.contains(id))
        .collect())
}

/// The clips of one preprocessed recording as the assigner labels them, each cluster's
/// `label_share` most confident ones.
fn assigned_clusters(
    assigner: &ClusterAssigner,
    artifacts: &Artifacts,
    label_share: f64,
) -> Result<(ClipClusters, usize), JobError> {
    let assigned: HashMap<usize, u8> = assigner.assign(artifacts, label_share)?;
    let count = assigned.len();
    let clusters =
        ClipClusters::from_pairs(assigned.into_iter().map(|(c, k)| (c, Some(k as usize))));
    Ok((clusters, count))
}

pub fn finetune_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let started = std::time::Instant::now();
    let request: FinetuneRequest = ctx.params()?;
    let parent_row = ctx
        .block_on(models::get_model(
            &env.db,
            ModelKind::Segmentation,
            &request.segmentation_model_id,
        ))
        .map_err(retry)?
        .ok_or_else(|| {
            abort(format!(
                "no segmentation model {}",
                request.segmentation_model_id
            ))
        })?;
    let clustering_id = request
        .clustering_id
        .or(parent_row.clustering_id.clone())
        .ok_or_else(|| abort("the model records no clustering: give clustering_id"))?;
    let parent = SegmentationModel::load(&env.data_dir.root().join(&parent_row.path), env.device)
        .map_err(segmentation_error)?;
    let label_share = check_label_share(request.label_share)?;
    let replay = check_replay(request.replay)?;
    let assigner = ClusterAssigner::load(env, ctx, &clustering_id)?;
    if assigner.num_classes() != parent.num_classes() {
        return Err(abort(format!(
            "clustering {clustering_id} has {} clusters, the model {} classes",
            assigner.num_classes(),
            parent.num_classes()
        )));
    }
    let preprocess = assigner.model.config.preprocess.clone();
    let (recording_ids, preprocess) =
        resolve_recordings(env, ctx, request.recording_ids, preprocess)?;
    let mut samples = Vec::new();
    let mut labelled_clips = 0usize;
    for (i, recording_id) in recording_ids.iter().enumerate() {
        let n = recording_ids.len() as f64;
        let pre = preprocess_recording(
            env,
            ctx,
            recording_id,
            &preprocess,
            (0.15 * i as f64 / n, 0.15 / n),
        )?;
        let artifacts =
            Artifacts::open(&env.data_dir.root().join(&pre.path)).map_err(stage_error)?;
        // The audio side is not retrained: the new clips go to the nearest existing centroid.
        let (clusters, count) = assigned_clusters(&assigner, &artifacts, label_share)?;
        labelled_clips += count;
        // No self-training follows, so no poses are needed.
        weak_samples(&artifacts, &clusters, i, None, None, &mut samples)?;
        ctx.checkpoint()?;
    }
    if samples.is_empty() {
        return Err(abort(
            "no frame of the new recordings has a labelled path pixel",
        ));
    }
    let new_frames = samples.len();
    // Old frames, labelled the same way, so the model keeps what it saw before (the
    // dataset's recordings are preprocessed already: their artifacts are reused).
    let replayed = replay_recordings(env, ctx, parent_row.dataset_id.as_deref(), &recording_ids)?;
    let budget = (replay * new_frames as f64).round() as usize;
    if budget > 0 {
        // The clustering's own labels where it has them (what the parent version learnt
        // from); recordings added to the dataset after it are labelled by the assigner.
        let mut stored =
            stored_clusters(env, ctx, &clustering_id, parent.num_classes(), label_share)?;
        for (i, recording_id) in replayed.iter().enumerate() {
            let n = replayed.len();
            let pre = preprocess_recording(
                env,
                ctx,
                recording_id,
                &preprocess,
                (0.15 + 0.05 * i as f64 / n as f64, 0.05 / n as f64),
            )?;
            let artifacts =
                Artifacts::open(&env.data_dir.root().join(&pre.path)).map_err(stage_error)?;
            let clusters = match stored.remove(recording_id) {
                Some(clusters) => clusters,
                None => assigned_clusters(&assigner, &artifacts, label_share)?.0,
            };
            // Spread the budget over the recordings (the first ones take the remainder).
            let share = budget / n + usize::from(i < budget % n);
            let index = recording_ids.len() + i;
            weak_samples(
                &artifacts,
                &clusters,
                index,
                None,
                Some(share),
                &mut samples,
            )?;
            ctx.checkpoint()?;
        }
    }
    let replay_frames = samples.len() - new_frames;
    let mut config = parent.config.clone();
    let lr = request.lr.unwrap_or(FINETUNE_LR_SCALE * config.train.lr);
    if let Some(train) = request.train {
        config.train = train;
    }
    config.train.epochs = request.epochs;
    config.train.lr = lr;
    // `epochs` is the whole fine-tuning: the new recordings' clips are labelled by the
    // audio model, and no self-training epochs follow.
    config.train.self_training = SelfTraining::off();
    config.lineage = Lineage {
        labels: clustering_id.clone(),
        parent: Some(parent_row.id.clone()),
    };
    ctx.progress(
        0.2,
        FINETUNE,
        &format!("{new_frames} weakly labelled new frames, {replay_frames} replayed"),
    );
    let model = segmentation::train(
        &samples,
        &config,
        Some(&parent),
        env.device,
        &EpochProgress {
            ctx,
            stage: FINETUNE,
            offset: 0.2,
        },
    )
    .map_err(segmentation_error)?;
    let metrics = json!({
        "frames": samples.len(),
        "new_frames": new_frames,
        "replay_frames": replay_frames,
        "replay_recordings": replayed.len(),
        "clips_labelled": labelled_clips,
        "epochs": model.curve.epochs.len(),
        "final_loss": model.curve.epochs.last().map(|e| e.loss),
        "train_seconds": started.elapsed().as_secs_f64(),
    });
    let id = save_version(
        env,
        ctx,
        &model,
        &clustering_id,
        Some(parent_row.id),
        metrics.clone(),
    )?;
    ctx.progress(1.0, FINETUNE, "done");
    Ok(json!({ "segmentation_model_id": id, "clustering_id": clustering_id, "metrics": metrics }))
}

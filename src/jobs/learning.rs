//! The job kinds of the acoustic learning stages: `train_audio` (visual triplets and the SE /
//! SE-R embedding, saved as an audio model version) and `cluster` (k-means of the embeddings
//! into the dataset's K terrain classes, with every clip's assignment). Glue only: the method
//! is in `embedding` and `clustering`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::context::JobContext;
use super::registry::JobError;
use super::stages::{
    ensure_patch_features, place, preprocess_recording, resolve_recordings, retry, stage_error,
    StageEnv, StageOutput,
};
use crate::audio::roughness::{clips_roughness, cluster_roughness, ClusterRoughness};
use crate::audio::{decode_wav, Spectrogram};
use crate::clustering::k_choice::{choose_k, KCriterion, K_RANGE};
use crate::clustering::look::MERGE_BY_LOOK;
use crate::clustering::scatter::{pca_2d, scatter_image};
use crate::clustering::{
    cluster_terrains, cluster_terrains_by_look, most_confident, ClusteringMethod, KMeansParams,
    MixtureParams, SpectralParams, TerrainClustering, TerrainModel, AUDIO_KMEANS_RUNS,
};
use crate::embedding::triplets::{ClipTime, TripletMechanism, TripletParams};
use crate::embedding::{self, EmbeddingConfig, EmbeddingError, EpochLoss, TrainedEmbedding};
use crate::preprocess::{Artifacts, PreprocessParams};
use crate::store::datasets::DatasetClasses;
use crate::store::models::{self, AssignmentRow, ModelKind, NewClustering, NewModel};

pub const TRAIN_AUDIO: &str = "train_audio";
pub const CLUSTER: &str = "cluster";

/// Payload of `train_audio`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainAudioRequest {
    #[serde(default)]
    preprocess: PreprocessParams,
    #[serde(default)]
    triplets: TripletRequest,
    #[serde(default)]
    embedding: EmbeddingConfig,
    /// EfficientNet inference batch when patch features are missing.
    #[serde(default = "default_patch_batch")]
    patch_batch_size: usize,
}

fn default_patch_batch() -> usize {
    32
}

/// How triplets are formed; the visual k-means uses the dataset's K.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct TripletRequest {
    mechanism: TripletMechanism,
    /// Triplets per epoch; one per clip with a terrain patch when absent.
    count: Option<usize>,
    /// Fresh triplets every epoch (the default) or one set for the whole training.
    redraw_each_epoch: bool,
    seed: u64,
    /// Seconds a nearest-neighbour positive lies at least from its anchor (0: any clip).
    positive_min_gap_s: f64,
    /// L2-normalise the patch features before forming triplets.
    normalize_visual: bool,
    /// Speed difference, m/s, a nearest-neighbour positive has at least from its anchor.
    positive_min_speed_diff_m_s: f64,
}

impl Default for TripletRequest {
    fn default() -> Self {
        let d = TripletParams::default();
        Self {
            mechanism: d.mechanism,
            count: None,
            redraw_each_epoch: d.redraw_each_epoch,
            seed: d.seed,
            positive_min_gap_s: d.positive_min_gap_s,
            normalize_visual: d.normalize_visual,
            positive_min_speed_diff_m_s: d.positive_min_speed_diff_m_s,
        }
    }
}

/// What a model version's `config_json` records: enough to embed new recordings alike.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AudioModelConfig {
    pub preprocess: PreprocessParams,
    pub triplets: TripletParams,
    pub embedding: EmbeddingConfig,
}

/// Every kept clip of the recordings, in dataset order, with its spectrogram and (when it has
/// a terrain patch) its visual embedding.
struct DatasetClips {
    clips: Vec<ClipRef>,
    spectrograms: Vec<Spectrogram>,
    visual: Vec<Option<Vec<f32>>>,
}

impl DatasetClips {
    /// When each clip was heard, recordings told apart by their order in the dataset.
    fn times(&self) -> Vec<ClipTime> {
        let mut recordings: Vec<&str> = Vec::new();
        self.clips
            .iter()
            .map(|c| {
                let recording = recordings
                    .iter()
                    .position(|r| *r == c.recording_id)
                    .unwrap_or_else(|| {
                        recordings.push(&c.recording_id);
                        recordings.len() - 1
                    });
                ClipTime {
                    recording,
                    t_mid_s: 0.5 * (c.t_start + c.t_end),
                    speed_m_s: c.speed_m_s,
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone)]
struct ClipRef {
    recording_id: String,
    clip_index: usize,
    t_start: f64,
    t_end: f64,
    speed_m_s: Option<f64>,
}

fn abort(e: impl std::fmt::Display) -> JobError {
    JobError::Abort(e.to_string())
}

fn embedding_error(e: EmbeddingError) -> JobError {
    match e {
        EmbeddingError::Cancelled { .. } => JobError::Cancelled,
        EmbeddingError::Io { .. } => JobError::Retry(e.to_string()),
        _ => JobError::Abort(e.to_string()),
    }
}

/// Reads one recording's kept clips and spectrograms (and features) into `out`.
fn add_recording(
    env: &StageEnv,
    pre: &StageOutput,
    features: Option<&StageOutput>,
    out: &mut DatasetClips,
) -> Result<(), JobError> {
    let artifacts = Artifacts::open(&env.data_dir.root().join(&pre.path)).map_err(stage_error)?;
    let spectrograms = artifacts.spectrograms().map_err(stage_error)?;
    let visual = match features {
        Some(f) => read_features(&env.data_dir.root().join(&f.path))?,
        None => HashMap::new(),
    };
    for clip in artifacts.clips.iter().filter(|c| c.kept) {
        let Some(slot) = clip.spectrogram else {
            continue;
        };
        let spectrogram = spectrograms.get(slot).cloned().ok_or_else(|| {
            abort(format!(
                "{}: clip {} names spectrogram slot {slot} of {}",
                pre.path.display(),
                clip.index,
                spectrograms.len()
            ))
        })?;
        out.clips.push(ClipRef {
            recording_id: pre.recording_id.clone(),
            clip_index: clip.index,
            t_start: clip.t_start,
            t_end: clip.t_end,
            speed_m_s: clip.speed_m_s,
        });
        out.spectrograms.push(spectrogram);
        out.visual.push(visual.get(&clip.index).cloned());
    }
    Ok(())
}

/// The `embed_patches` output: clip index → 1280-d feature row.
fn read_features(dir: &Path) -> Result<HashMap<usize, Vec<f32>>, JobError> {
    #[derive(Deserialize)]
    struct ClipsFile {
        dim: usize,
        clips: Vec<usize>,
    }
    let clips_path = dir.join("clips.json");
    let file: ClipsFile = serde_json::from_slice(
        &std::fs::read(&clips_path).map_err(|e| retry(format!("{}: {e}", clips_path.display())))?,
    )
    .map_err(|e| abort(format!("{}: {e}", clips_path.display())))?;
    let path = dir.join("features.f32");
    let bytes = std::fs::read(&path).map_err(|e| retry(format!("{}: {e}", path.display())))?;
    if file.dim == 0 || bytes.len() != file.clips.len() * file.dim * 4 {
        return Err(abort(format!(
            "{}: {} bytes for {} clips of {} values",
            path.display(),
            bytes.len(),
            file.clips.len(),
            file.dim
        )));
    }
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(file
        .clips
        .into_iter()
        .zip(values.chunks(file.dim).map(<[f32]>::to_vec))
        .collect())
}

/// The dataset's K (given, or a criterion to choose it by), for a job on a dataset.
fn dataset_classes(env: &StageEnv, ctx: &JobContext) -> Result<Option<DatasetClasses>, JobError> {
    let Some(id) = &ctx.dataset_id else {
        return Ok(None);
    };
    let dataset = ctx
        .block_on(crate::store::datasets::get(&env.db, id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no dataset {id}")))?;
    Ok(Some(dataset.row.classes().map_err(abort)?))
}

/// Per-epoch progress of training, mapped into the job's progress after the data stage.
struct EpochProgress<'a> {
    ctx: &'a JobContext,
    offset: f64,
}

impl embedding::TrainProgress<embedding::EpochLoss> for EpochProgress<'_> {
    fn epoch_done(&self, done: usize, total: usize, loss: &EpochLoss) {
        self.ctx.progress(
            self.offset + (1.0 - self.offset) * done as f64 / total.max(1) as f64,
            TRAIN_AUDIO,
            &format!(
                "epoch {done} of {total}: loss {:.4} (triplet {:.4}, reconstruction {:.4})",
                loss.total, loss.triplet, loss.reconstruction
            ),
        );
    }

    fn cancelled(&self) -> bool {
        self.ctx.is_cancelled()
    }
}

/// A new version folder `<root>/<id>` written through `write` into a folder of `tmp_parent`
/// first (this process's temp folder of the blob store, swept once the process is gone).
pub(super) fn write_version(
    tmp_parent: &Path,
    root: &Path,
    id: &str,
    write: impl FnOnce(&Path) -> Result<(), JobError>,
) -> Result<PathBuf, JobError> {
    let tmp = tmp_parent.join(format!("version-{id}"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| retry(format!("{}: {e}", tmp.display())))?;
    write(&tmp).inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&tmp);
    })?;
    let dir = root.join(id);
    place(&tmp, &dir, "done")?;
    Ok(dir)
}

pub(super) fn relative_to(env: &StageEnv, dir: &Path) -> String {
    dir.strip_prefix(env.data_dir.root())
        .unwrap_or(dir)
        .display()
        .to_string()
}

pub fn train_audio_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let started = std::time::Instant::now();
    let request: TrainAudioRequest = ctx.params()?;
    request
        .embedding
        .validate()
        .map_err(|e| abort(format!("invalid params: embedding: {e}")))?;
    if !(1..=512).contains(&request.patch_batch_size) {
        return Err(abort(
            "invalid params: patch_batch_size must be between 1 and 512",
        ));
    }
    // The visual clusters that form triplets: the dataset's K, or its visual K when the
    // terrains' K is chosen after training.
    let k = dataset_classes(env, ctx)?
        .ok_or_else(|| abort("train_audio runs on a dataset: give dataset_id"))?
        .visual_k();
    let (recording_ids, preprocess) = resolve_recordings(env, ctx, None, request.preprocess)?;

    // Data: 30% of the progress, training the rest.
    let mut data = DatasetClips {
        clips: Vec::new(),
        spectrograms: Vec::new(),
        visual: Vec::new(),
    };
    let mut efficientnet = None;
    for (i, recording_id) in recording_ids.iter().enumerate() {
        let n = recording_ids.len() as f64;
        let (pre, features) = ensure_patch_features(
            env,
            ctx,
            recording_id,
            &preprocess,
            request.patch_batch_size,
            &mut efficientnet,
            (0.3 * i as f64 / n, 0.3 / n),
        )?;
        add_recording(env, &pre, Some(&features), &mut data)?;
    }
    drop(efficientnet);
    if data.spectrograms.is_empty() {
        return Err(abort("the dataset has no kept audio clip"));
    }
    let with_patch = data.visual.iter().filter(|v| v.is_some()).count();
    let defaults = TripletParams::for_clips(&data.visual, k);
    let triplet_params = TripletParams {
        mechanism: request.triplets.mechanism,
        count: request.triplets.count.unwrap_or(defaults.count).max(1),
        redraw_each_epoch: request.triplets.redraw_each_epoch,
        seed: request.triplets.seed,
        kmeans: KMeansParams {
            seed: request.triplets.seed,
            ..defaults.kmeans
        },
        positive_min_gap_s: request.triplets.positive_min_gap_s,
        normalize_visual: request.triplets.normalize_visual,
        positive_min_speed_diff_m_s: request.triplets.positive_min_speed_diff_m_s,
    };
    let redrawn = triplet_params.redraw_each_epoch;
    ctx.progress(
        0.3,
        TRAIN_AUDIO,
        &format!(
            "{} clips, {with_patch} with a terrain patch, {} triplets per epoch{}",
            data.spectrograms.len(),
            triplet_params.count,
            if redrawn { " (redrawn each epoch)" } else { "" }
        ),
    );
    let (trained, per_epoch) = embedding::train_from_visual(
        &data.spectrograms,
        &data.visual,
        &data.times(),
        &triplet_params,
        &request.embedding,
        env.device,
        &EpochProgress { ctx, offset: 0.3 },
    )
    .map_err(embedding_error)?;

    let id = uuid::Uuid::new_v4().to_string();
    let config = AudioModelConfig {
        preprocess,
        triplets: triplet_params,
        embedding: request.embedding,
    };
    let final_loss = trained.curve.epochs.last().map(|e| e.total);
    let metrics = json!({
        "clips": data.spectrograms.len(),
        "clips_with_patch": with_patch,
        "triplets": per_epoch,
        "triplets_redrawn_each_epoch": redrawn,
        "epochs": trained.curve.epochs.len(),
        "final_loss": final_loss,
        "train_seconds": started.elapsed().as_secs_f64(),
    });
    let dir = write_version(
        &env.blobs.tmp_dir(),
        &env.data_dir.models_dir(),
        &id,
        |tmp| {
            trained.save(tmp).map_err(embedding_error)?;
            std::fs::write(tmp.join("done"), b"")
                .map_err(|e| retry(format!("{}: {e}", tmp.display())))
        },
    )?;
    let row = ctx
        .block_on(models::insert_model(
            &env.db,
            &NewModel {
                id: id.clone(),
                kind: ModelKind::Audio,
                dataset_id: ctx.dataset_id.clone(),
                job_id: Some(ctx.job_id.clone()),
                parent_id: None,
                clustering_id: None,
                path: relative_to(env, &dir),
                config_json: serde_json::to_string(&config).map_err(abort)?,
                metrics_json: metrics.to_string(),
            },
        ))
        .map_err(retry)?;
    ctx.progress(1.0, TRAIN_AUDIO, "done");
    Ok(json!({ "audio_model_id": row.id, "metrics": metrics }))
}

/// Payload of `cluster`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClusterRequest {
    /// The newest audio model of the job's dataset when absent.
    audio_model_id: Option<String>,
    /// A K, or `"auto"` to choose it from the embeddings; the dataset's when absent.
    num_classes: Option<ClusterK>,
    /// With `"auto"`: `silhouette` (the default) or `prediction_strength`.
    k_criterion: Option<String>,
    /// `kmeans` (the default), `gaussian_mixture` or `spectral`.
    #[serde(default)]
    method: ClusteringMethod,
    #[serde(default)]
    kmeans: KMeansSettings,
    #[serde(default)]
    mixture: MixtureSettings,
    #[serde(default)]
    spectral: SpectralSettings,
}

/// `num_classes` of `cluster`.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum ClusterK {
    Count(usize),
    Word(String),
}

/// The K a `cluster` job fits: given, or chosen from the embeddings.
#[derive(Debug, Clone, Copy)]
enum TerrainK {
    Given(usize),
    Chosen(KCriterion),
}

/// [`SpectralParams`] but K, which is the job's.
#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct SpectralSettings {
    scale_neighbours: Vec<usize>,
    max_points: usize,
    vote_neighbours: usize,
    n_runs: usize,
    seed: u64,
}

impl Default for SpectralSettings {
    fn default() -> Self {
        let d = SpectralParams::default();
        Self {
            scale_neighbours: d.scale_neighbours,
            max_points: d.max_points,
            vote_neighbours: d.vote_neighbours,
            n_runs: d.n_runs,
            seed: d.seed,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct MixtureSettings {
    components: usize,
    n_runs: usize,
    seed: u64,
}

impl Default for MixtureSettings {
    fn default() -> Self {
        let d = MixtureParams::default();
        Self {
            components: d.components,
            n_runs: d.n_runs,
            seed: d.seed,
        }
    }
}

impl ClusterRequest {
    /// K as the request gives it, else as the job's dataset does.
    fn classes(&self, env: &StageEnv, ctx: &JobContext) -> Result<TerrainK, JobError> {
        let chosen = |name: Option<&String>| -> Result<TerrainK, JobError> {
            match name {
                None => Ok(TerrainK::Chosen(KCriterion::Silhouette)),
                Some(n) => n
                    .parse()
                    .map(TerrainK::Chosen)
                    .map_err(|e: String| abort(format!("invalid params: k_criterion: {e}"))),
            }
        };
        match &self.num_classes {
            Some(ClusterK::Word(w)) if w == "auto" => chosen(self.k_criterion.as_ref()),
            Some(ClusterK::Word(w)) => Err(abort(format!(
                "invalid params: num_classes must be a number or \"auto\", found {w:?}"
            ))),
            Some(ClusterK::Count(_)) | None if self.k_criterion.is_some() => Err(abort(
                "invalid params: k_criterion goes with \"num_classes\": \"auto\"",
            )),
            Some(ClusterK::Count(k)) => Ok(TerrainK::Given(*k)),
            None => match dataset_classes(env, ctx)? {
                Some(DatasetClasses::Given(k)) => Ok(TerrainK::Given(k)),
                Some(DatasetClasses::Chosen { criterion, .. }) => Ok(TerrainK::Chosen(criterion)),
                None => Err(abort("cluster needs num_classes or a dataset_id")),
            },
        }
    }

    /// Whether k-means runs beyond K and merges back the clusters that look the same.
    fn merges_by_look(&self) -> bool {
        self.method == ClusteringMethod::Kmeans && self.kmeans.merge_by_look
    }

    fn clustering(&self, k: usize) -> TerrainClustering {
        match self.method {
            ClusteringMethod::GaussianMixture => {
                TerrainClustering::GaussianMixture(MixtureParams {
                    k,
                    components: self.mixture.components,
                    n_runs: self.mixture.n_runs,
                    seed: self.mixture.seed,
                    ..MixtureParams::default()
                })
            }
            ClusteringMethod::Spectral => TerrainClustering::Spectral(SpectralParams {
                k,
                scale_neighbours: self.spectral.scale_neighbours.clone(),
                max_points: self.spectral.max_points,
                vote_neighbours: self.spectral.vote_neighbours,
                n_runs: self.spectral.n_runs,
                seed: self.spectral.seed,
            }),
            ClusteringMethod::Kmeans => TerrainClustering::KMeans(KMeansParams {
                k,
                n_runs: self.kmeans.n_runs,
                max_iter: self.kmeans.max_iter,
                seed: self.kmeans.seed,
                ..KMeansParams::default()
            }),
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct KMeansSettings {
    n_runs: usize,
    max_iter: u64,
    seed: u64,
    /// k-means at K + 1 to K + 3, the clusters whose terrain patches look the same merged back
    /// to K (`clustering::look`; the default); false for k-means at K.
    merge_by_look: bool,
}

impl Default for KMeansSettings {
    fn default() -> Self {
        let d = KMeansParams::default();
        Self {
            n_runs: AUDIO_KMEANS_RUNS,
            max_iter: d.max_iter,
            seed: d.seed,
            merge_by_look: MERGE_BY_LOOK,
        }
    }
}

/// A stored audio model, loaded with the preprocessing it was trained on.
pub struct AudioModel {
    pub id: String,
    pub config: AudioModelConfig,
    pub trained: TrainedEmbedding,
}

pub fn load_audio_model(
    env: &StageEnv,
    ctx: &JobContext,
    id: &str,
) -> Result<AudioModel, JobError> {
    let row = ctx
        .block_on(models::get_model(&env.db, ModelKind::Audio, id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no audio model {id}")))?;
    let config: AudioModelConfig = serde_json::from_str(&row.config_json)
        .map_err(|e| abort(format!("audio model {id}: config: {e}")))?;
    let trained = TrainedEmbedding::load(&env.data_dir.root().join(&row.path), env.device)
        .map_err(embedding_error)?;
    Ok(AudioModel {
        id: row.id,
        config,
        trained,
    })
}

/// The newest `what` of the job's dataset, for a job given no id (`fetch` finds it; `make`
/// names the kind that makes one).
pub(super) fn newest_of_dataset<F, Fut>(
    ctx: &JobContext,
    what: &str,
    make: &str,
    fetch: F,
) -> Result<String, JobError>
where
    F: FnOnce(String) -> Fut,
    Fut: std::future::Future<Output = Result<Option<String>, crate::store::StoreError>>,
{
    let dataset = ctx
        .dataset_id
        .clone()
        .ok_or_else(|| abort(format!("{} needs a {what} id or a dataset_id", ctx.kind)))?;
    ctx.block_on(fetch(dataset.clone()))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("dataset {dataset} has no {what}: run {make} first")))
}

/// The kept clips of `recording_ids` with their spectrograms, preprocessed as `params` (made
/// when missing).
/// The recordings' kept clips, with their patch features when `with_patches` (computed where
/// `train_audio` has not left them).
fn recordings_clips(
    env: &StageEnv,
    ctx: &JobContext,
    recording_ids: &[String],
    params: &PreprocessParams,
    with_patches: bool,
    (offset, scale): (f64, f64),
) -> Result<DatasetClips, JobError> {
    let mut data = DatasetClips {
        clips: Vec::new(),
        spectrograms: Vec::new(),
        visual: Vec::new(),
    };
    let mut efficientnet = None;
    for (i, recording_id) in recording_ids.iter().enumerate() {
        let n = recording_ids.len() as f64;
        let progress = (offset + scale * i as f64 / n, scale / n);
        if with_patches {
            let (pre, features) = ensure_patch_features(
                env,
                ctx,
                recording_id,
                params,
                default_patch_batch(),
                &mut efficientnet,
                progress,
            )?;
            add_recording(env, &pre, Some(&features), &mut data)?;
        } else {
            let pre = preprocess_recording(env, ctx, recording_id, params, progress)?;
            add_recording(env, &pre, None, &mut data)?;
        }
    }
    Ok(data)
}

#[derive(Serialize, Deserialize)]
struct CentroidsFile {
    audio_model_id: String,
    /// A representative point of each cluster (kept for readers of the k-means era).
    centroids: Vec<Vec<f32>>,
    /// What assigns new clips; absent in clusterings stored before it, which were k-means.
    #[serde(default)]
    model: Option<TerrainModel>,
}

pub fn cluster_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let request: ClusterRequest = ctx.params()?;
    let classes = request.classes(env, ctx)?;
    let model_id = match request.audio_model_id.clone() {
        Some(id) => id,
        None => newest_of_dataset(ctx, "audio model", TRAIN_AUDIO, |d| async move {
            models::newest_model_id(&env.db, ModelKind::Audio, &d).await
        })?,
    };
    let model = load_audio_model(env, ctx, &model_id)?;
    let (recording_ids, _) = resolve_recordings(env, ctx, None, model.config.preprocess.clone())?;
    let data = recordings_clips(
        env,
        ctx,
        &recording_ids,
        &model.config.preprocess,
        request.merges_by_look(),
        (0.0, 0.4),
    )?;
    if let TerrainK::Given(k) = classes {
        if data.spectrograms.len() < k {
            return Err(abort(format!(
                "{} clips cannot form {k} clusters",
                data.spectrograms.len()
            )));
        }
    }
    ctx.checkpoint()?;
    ctx.progress(
        0.4,
        CLUSTER,
        &format!("embedding {} clips", data.spectrograms.len()),
    );
    let embeddings = model
        .trained
        .embed(&data.spectrograms)
        .map_err(embedding_error)?;
    ctx.checkpoint()?;
    let (k, k_choice) = match classes {
        TerrainK::Given(k) => (k, None),
        TerrainK::Chosen(criterion) => {
            ctx.progress(0.5, CLUSTER, &format!("choosing K by {}", criterion.name()));
            let choice = choose_k(&embeddings, K_RANGE, criterion, 0).map_err(abort)?;
            (choice.chosen, Some(choice))
        }
    };
    let params = request.clustering(k);
    ctx.progress(0.6, CLUSTER, &format!("{}, k = {k}", params.name()));
    let fit = if request.merges_by_look() {
        cluster_terrains_by_look(&embeddings, &data.visual, &params)
    } else {
        cluster_terrains(&embeddings, &params)
    }
    .map_err(abort)?;
    ctx.checkpoint()?;

    let confidences = fit
        .model
        .assign_with_confidence(&embeddings)
        .map_err(abort)?;
    ctx.progress(0.9, CLUSTER, "acoustic roughness of each cluster");
    let roughness = clusters_roughness(env, ctx, &data.clips, &fit.assignments, k, &model)?;
    let id = uuid::Uuid::new_v4().to_string();
    let assignments: Vec<AssignmentRow> = data
        .clips
        .iter()
        .zip(&fit.assignments)
        .zip(&confidences)
        .map(|((c, &cluster), a)| AssignmentRow {
            recording_id: c.recording_id.clone(),
            clip_index: c.clip_index as i64,
            t_start: c.t_start,
            t_end: c.t_end,
            cluster: cluster as i64,
            confidence: Some(f64::from(a.confidence)),
        })
        .collect();
    let dir = write_version(
        &env.blobs.tmp_dir(),
        &env.data_dir.clusterings_dir(),
        &id,
        |tmp| write_clustering_files(tmp, &model.id, &fit.model, &embeddings, &fit.assignments),
    )?;
    let mut metrics = json!({
        "clips": assignments.len(),
        "cluster_sizes": fit.cluster_sizes(),
        "clustering": params,
    });
    metrics[fit.fit_measure.0] = json!(fit.fit_measure.1);
    if let Some(choice) = &k_choice {
        metrics["k_choice"] = json!(choice);
    }
    let row = ctx
        .block_on(models::insert_clustering(
            &env.db,
            &NewClustering {
                id,
                dataset_id: ctx.dataset_id.clone(),
                audio_model_id: Some(model.id.clone()),
                job_id: Some(ctx.job_id.clone()),
                num_classes: k as u32,
                path: relative_to(env, &dir),
                metrics_json: metrics.to_string(),
                assignments,
                roughness: Some(roughness),
            },
        ))
        .map_err(retry)?;
    ctx.progress(1.0, CLUSTER, "done");
    Ok(json!({ "clustering_id": row.id, "audio_model_id": model.id, "metrics": metrics }))
}

/// Each cluster's median acoustic roughness (`audio::roughness`) over its clips, measured on
/// the recordings' samples (the spectrograms drop the phase, and with it the impacts' shape).
fn clusters_roughness(
    env: &StageEnv,
    ctx: &JobContext,
    clips: &[ClipRef],
    assignments: &[usize],
    k: usize,
    model: &AudioModel,
) -> Result<Vec<ClusterRoughness>, JobError> {
    let mut measured: Vec<(usize, f64)> = Vec::with_capacity(clips.len());
    // Each recording once, in the clips' order (its clips need not be adjacent).
    let mut seen = std::collections::HashSet::new();
    let recording_ids: Vec<&str> = clips
        .iter()
        .map(|c| c.recording_id.as_str())
        .filter(|id| seen.insert(*id))
        .collect();
    for recording_id in recording_ids {
        ctx.checkpoint()?;
        let of_recording: Vec<(usize, usize)> = clips
            .iter()
            .zip(assignments)
            .filter(|(c, _)| c.recording_id == recording_id)
            .map(|(c, &cluster)| (c.clip_index, cluster))
            .collect();
        let input = super::mapping::load_recording_input(env, ctx, recording_id)?;
        let file = std::fs::File::open(&input.audio_path)
            .map_err(|e| retry(format!("{}: {e}", input.audio_path.display())))?;
        let audio = decode_wav(std::io::BufReader::new(file))
            .map_err(|e| abort(format!("recording {recording_id}: audio: {e}")))?;
        let indices: Vec<usize> = of_recording.iter().map(|&(clip, _)| clip).collect();
        let roughness = clips_roughness(
            &audio,
            input.manifest.audio.start_time,
            model.config.preprocess.clip_seconds,
            &indices,
        );
        measured.extend(
            of_recording
                .iter()
                .zip(roughness)
                .filter_map(|(&(_, cluster), r)| Some((cluster, r?))),
        );
    }
    Ok(cluster_roughness(measured, k))
}

/// `centroids.json`, `embeddings.f32` (rows in assignment order) and `scatter.png`.
fn write_clustering_files(
    dir: &Path,
    audio_model_id: &str,
    model: &TerrainModel,
    embeddings: &[Vec<f32>],
    assignments: &[usize],
) -> Result<(), JobError> {
    let io = |path: PathBuf| move |e: std::io::Error| retry(format!("{}: {e}", path.display()));
    let file = CentroidsFile {
        audio_model_id: audio_model_id.to_string(),
        centroids: model.centroids(),
        model: Some(model.clone()),
    };
    let path = dir.join("centroids.json");
    std::fs::write(&path, serde_json::to_vec(&file).map_err(abort)?).map_err(io(path))?;
    let bytes: Vec<u8> = embeddings
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let path = dir.join("embeddings.f32");
    std::fs::write(&path, bytes).map_err(io(path))?;
    let scatter = scatter_image(&pca_2d(embeddings), assignments, 640);
    let path = dir.join("scatter.png");
    scatter
        .save(&path)
        .map_err(|e| retry(format!("{}: {e}", path.display())))?;
    let path = dir.join("done");
    std::fs::write(&path, b"").map_err(io(path))
}

/// A stored clustering and the audio model it lives in, to assign the clips of recordings
/// outside its dataset (fine-tuning on new recordings).
pub struct ClusterAssigner {
    pub clustering_id: String,
    pub model: AudioModel,
    terrains: TerrainModel,
}

impl ClusterAssigner {
    pub fn load(env: &StageEnv, ctx: &JobContext, clustering_id: &str) -> Result<Self, JobError> {
        let row = ctx
            .block_on(models::get_clustering(&env.db, clustering_id))
            .map_err(retry)?
            .ok_or_else(|| abort(format!("no clustering {clustering_id}")))?;
        let path = env.data_dir.root().join(&row.path).join("centroids.json");
        let file: CentroidsFile = serde_json::from_slice(
            &std::fs::read(&path).map_err(|e| retry(format!("{}: {e}", path.display())))?,
        )
        .map_err(|e| abort(format!("{}: {e}", path.display())))?;
        let model = load_audio_model(env, ctx, &file.audio_model_id)?;
        let terrains = file.model.unwrap_or(TerrainModel::KMeans {
            centroids: file.centroids,
            cluster_of: None,
        });
        Ok(Self {
            clustering_id: row.id,
            model,
            terrains,
        })
    }

    pub fn num_classes(&self) -> usize {
        self.terrains.k()
    }

    /// Clip index → cluster for the kept clips of a preprocessed recording: each cluster's
    /// `share` most confident of them.
    pub fn assign(
        &self,
        artifacts: &Artifacts,
        share: f64,
    ) -> Result<HashMap<usize, u8>, JobError> {
        let spectrograms = artifacts.spectrograms().map_err(stage_error)?;
        let kept: Vec<(usize, usize)> = artifacts
            .clips
            .iter()
            .filter(|c| c.kept)
            .filter_map(|c| c.spectrogram.map(|slot| (c.index, slot)))
            .filter(|&(_, slot)| slot < spectrograms.len())
            .collect();
        let inputs: Vec<Spectrogram> = kept.iter().map(|&(_, s)| spectrograms[s].clone()).collect();
        let embeddings = self.model.trained.embed(&inputs).map_err(embedding_error)?;
        let assigned = self
            .terrains
            .assign_with_confidence(&embeddings)
            .map_err(abort)?;
        let confident = most_confident(&assigned, self.terrains.k(), share);
        Ok(kept
            .iter()
            .zip(assigned)
            .zip(confident)
            .filter(|(_, keep)| *keep)
            .map(|((&(clip, _), a), _)| (clip, a.cluster as u8))
            .collect())
    }
}

//! The job kinds that run the method's stages: glue between the queue, the store and the
//! library. A handler reads its inputs from the store, calls one library function on a
//! blocking thread, and records what it wrote.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::json;
use sha2::{Digest, Sha256};

use super::context::JobContext;
use super::registry::JobError;
use crate::preprocess::{self, PreprocessError, PreprocessParams, ARTIFACT_FORMAT};
use crate::store::artifacts::{self, ArtifactRow};
use crate::store::{datasets, recordings, BlobStore, DataDir, Db};

/// What stage handlers need besides their payload.
#[derive(Debug, Clone)]
pub struct StageEnv {
    pub device: tch::Device,
    pub data_dir: DataDir,
    pub db: Db,
    pub blobs: BlobStore,
}

/// Payload of `preprocess`: one recording, or every recording of the job's dataset (whose
/// `clip_seconds` then wins over the parameters').
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PreprocessRequest {
    recording_id: Option<String>,
    #[serde(flatten)]
    params: PreprocessParams,
}

pub const PREPROCESS: &str = "preprocess";

/// The stable key of a stage's parameters: SHA-256 of their canonical JSON and the format.
pub fn params_key(format: &str, params: &impl serde::Serialize) -> String {
    let canonical = serde_json::to_string(params).unwrap_or_default();
    let digest = Sha256::digest(format!("{format}\n{canonical}").as_bytes());
    hex::encode(&digest[..8])
}

pub fn preprocess_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let request: PreprocessRequest = ctx.params()?;
    let (recording_ids, params) = resolve_recordings(
        env,
        ctx,
        request.recording_id.map(|id| vec![id]),
        request.params,
    )?;
    let mut results = Vec::new();
    for (k, recording_id) in recording_ids.iter().enumerate() {
        let share = (
            k as f64 / recording_ids.len() as f64,
            1.0 / recording_ids.len() as f64,
        );
        results.push(preprocess_recording(env, ctx, recording_id, &params, share)?.to_json());
    }
    ctx.progress(1.0, PREPROCESS, "done");
    Ok(json!({ "params_key": params_key(ARTIFACT_FORMAT, &params), "recordings": results }))
}

/// The recordings a stage job works on: the one named, or every recording of the job's
/// dataset (whose `clip_seconds` then wins), with validated preprocessing parameters.
pub(super) fn resolve_recordings(
    env: &StageEnv,
    ctx: &JobContext,
    recording_ids: Option<Vec<String>>,
    mut params: PreprocessParams,
) -> Result<(Vec<String>, PreprocessParams), JobError> {
    let recording_ids = match (recording_ids, &ctx.dataset_id) {
        (Some(ids), _) if ids.is_empty() => {
            return Err(JobError::Abort(format!(
                "invalid params for {}: recording_ids is empty",
                ctx.kind
            )))
        }
        (Some(ids), _) => known_recordings(env, ctx, ids)?,
        (None, Some(dataset_id)) => {
            let dataset = ctx
                .block_on(datasets::get(&env.db, dataset_id))
                .map_err(retry)?
                .ok_or_else(|| JobError::Abort(format!("no dataset {dataset_id}")))?;
            params.clip_seconds = dataset.row.clip_seconds;
            dataset.recording_ids
        }
        (None, None) => {
            return Err(JobError::Abort(format!(
                "{} needs a recording_id or a dataset_id",
                ctx.kind
            )))
        }
    };
    params
        .validate()
        .map_err(|e| JobError::Abort(format!("invalid params: {e}")))?;
    Ok((recording_ids, params))
}

/// `ids` when every one is a stored recording, else an abort naming the first that is not.
fn known_recordings(
    env: &StageEnv,
    ctx: &JobContext,
    ids: Vec<String>,
) -> Result<Vec<String>, JobError> {
    for id in &ids {
        if ctx
            .block_on(crate::store::recordings::get(&env.db, id))
            .map_err(retry)?
            .is_none()
        {
            return Err(JobError::Abort(format!("no recording {id}")));
        }
    }
    Ok(ids)
}

/// A stage's stored output for one recording.
pub(super) struct StageOutput {
    pub recording_id: String,
    pub reused: bool,
    /// Relative to the data directory.
    pub path: PathBuf,
    pub summary: serde_json::Value,
}

impl StageOutput {
    pub fn to_json(&self) -> serde_json::Value {
        json!({ "recording_id": self.recording_id, "reused": self.reused, "path": self.path, "summary": self.summary })
    }
}

/// The folder of a stage's output, absolute and relative to the data directory.
pub(super) fn stage_dir(
    env: &StageEnv,
    stage: &str,
    recording_id: &str,
    key: &str,
) -> (PathBuf, PathBuf) {
    let relative = PathBuf::from("artifacts")
        .join(stage)
        .join(recording_id)
        .join(key);
    (env.data_dir.root().join(&relative), relative)
}

/// The stored output of `stage` for these parameters, if its folder is complete.
pub(super) fn stored_output(
    env: &StageEnv,
    ctx: &JobContext,
    stage: &str,
    recording_id: &str,
    key: &str,
    complete_file: &str,
) -> Result<Option<StageOutput>, JobError> {
    let (dir, relative) = stage_dir(env, stage, recording_id, key);
    let row = ctx
        .block_on(artifacts::get(&env.db, recording_id, stage, key))
        .map_err(retry)?;
    Ok(row
        .filter(|_| dir.join(complete_file).is_file())
        .map(|row| StageOutput {
            recording_id: recording_id.to_string(),
            reused: true,
            path: relative,
            summary: serde_json::from_str(&row.summary_json).unwrap_or_default(),
        }))
}

/// Records a finished folder (already placed) and returns its output.
pub(super) fn record_output(
    env: &StageEnv,
    ctx: &JobContext,
    stage: &str,
    recording_id: &str,
    key: &str,
    params: &impl serde::Serialize,
    summary: serde_json::Value,
) -> Result<StageOutput, JobError> {
    let (_, relative) = stage_dir(env, stage, recording_id, key);
    let row = ArtifactRow {
        recording_id: recording_id.to_string(),
        stage: stage.to_string(),
        params_key: key.to_string(),
        params_json: serde_json::to_string(params).unwrap_or_default(),
        path: relative.display().to_string(),
        summary_json: summary.to_string(),
        created_at: String::new(),
    };
    ctx.block_on(artifacts::insert(&env.db, &row))
        .map_err(retry)?;
    Ok(StageOutput {
        recording_id: recording_id.to_string(),
        reused: false,
        path: relative,
        summary,
    })
}

/// A stage's folder being written, in this process's own temp folder of the blob store (same
/// file system, so it renames into place): a process killed mid-write leaves it to the sweep
/// of the next store to open, never to a live process's (issue 16).
pub(super) fn tmp_dir(
    env: &StageEnv,
    ctx: &JobContext,
    stage: &str,
    recording_id: &str,
) -> PathBuf {
    let tmp = env
        .blobs
        .tmp_dir()
        .join(format!("{}-{stage}-{recording_id}", ctx.job_id));
    let _ = std::fs::remove_dir_all(&tmp);
    tmp
}

/// Preprocesses one recording, or reuses its stored artifacts for the same parameters.
pub(super) fn preprocess_recording(
    env: &StageEnv,
    ctx: &JobContext,
    recording_id: &str,
    params: &PreprocessParams,
    (offset, scale): (f64, f64),
) -> Result<StageOutput, JobError> {
    let key = params_key(ARTIFACT_FORMAT, params);
    if let Some(output) = stored_output(env, ctx, PREPROCESS, recording_id, &key, "manifest.json")?
    {
        return Ok(output);
    }
    let input = ctx
        .block_on(recordings::recording_input(
            &env.db,
            &env.blobs,
            recording_id,
        ))
        .map_err(retry)?
        .ok_or_else(|| JobError::Abort(format!("no recording {recording_id}")))?;
    let tmp = tmp_dir(env, ctx, PREPROCESS, recording_id);
    let progress = JobProgress {
        ctx,
        offset,
        scale,
        what: recording_id,
    };
    let summary = preprocess::preprocess(&input, params, &tmp, &progress).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp);
        stage_error(e)
    })?;
    place(
        &tmp,
        &stage_dir(env, PREPROCESS, recording_id, &key).0,
        "manifest.json",
    )?;
    record_output(
        env,
        ctx,
        PREPROCESS,
        recording_id,
        &key,
        params,
        serde_json::to_value(&summary).unwrap_or_default(),
    )
}

/// Renames a finished folder into place; if another run placed a complete one first (it has
/// `complete_file`, written last), keeps that one.
pub(super) fn place(tmp: &Path, dir: &Path, complete_file: &str) -> Result<(), JobError> {
    if let Some(parent) = dir.parent() {
        std::fs::create_dir_all(parent).map_err(|e| retry(format!("{}: {e}", parent.display())))?;
    }
    if dir.join(complete_file).is_file() {
        let _ = std::fs::remove_dir_all(tmp);
        return Ok(());
    }
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(tmp, dir).map_err(|e| retry(format!("{}: {e}", dir.display())))
}

pub(super) fn retry(e: impl std::fmt::Display) -> JobError {
    JobError::Retry(e.to_string())
}

/// Bad stored data or parameters will not heal on a retry; I/O might.
pub(super) fn stage_error(e: PreprocessError) -> JobError {
    match e {
        PreprocessError::Cancelled => JobError::Cancelled,
        PreprocessError::Io { .. } => JobError::Retry(e.to_string()),
        PreprocessError::Params(_)
        | PreprocessError::Wav { .. }
        | PreprocessError::Poses { .. }
        | PreprocessError::Image { .. }
        | PreprocessError::Encode { .. }
        | PreprocessError::Frame { .. } => JobError::Abort(e.to_string()),
    }
}

/// The library's progress, mapped into this recording's share of the job.
struct JobProgress<'a> {
    ctx: &'a JobContext,
    offset: f64,
    scale: f64,
    what: &'a str,
}

impl preprocess::Progress for JobProgress<'_> {
    fn report(&self, fraction: f64, stage: &str) {
        self.ctx.progress(
            self.offset + self.scale * fraction,
            PREPROCESS,
            &format!("{}: {stage}", self.what),
        );
    }

    fn cancelled(&self) -> bool {
        self.ctx.is_cancelled()
    }
}

pub const EMBED_PATCHES: &str = "embed_patches";
/// Bumped when the feature files change meaning.
const FEATURES_FORMAT: &str = "terrasense-patch-features/1";

/// Payload of `embed_patches`: the recordings as for `preprocess` (whose artifacts it makes
/// first when missing), and the inference batch size.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EmbedPatchesRequest {
    recording_id: Option<String>,
    #[serde(default)]
    preprocess: PreprocessParams,
    #[serde(default = "default_batch")]
    batch_size: usize,
}

fn default_batch() -> usize {
    32
}

/// EfficientNet-Lite0 features (ImageNet weights, 1280-d pooled) of every clip's terrain
/// patch: `features.f32` (little-endian, one row per clip in `clips.json` order) beside
/// `clips.json` (`{"dim": 1280, "clips": [clip index, ...]}`).
pub fn embed_patches_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let request: EmbedPatchesRequest = ctx.params()?;
    if !(1..=512).contains(&request.batch_size) {
        return Err(JobError::Abort(format!(
            "invalid params: batch_size must be between 1 and 512, found {}",
            request.batch_size
        )));
    }
    let (recording_ids, params) = resolve_recordings(
        env,
        ctx,
        request.recording_id.map(|id| vec![id]),
        request.preprocess,
    )?;
    let mut model = None;
    let mut results = Vec::new();
    for (k, recording_id) in recording_ids.iter().enumerate() {
        let share = (
            k as f64 / recording_ids.len() as f64,
            1.0 / recording_ids.len() as f64,
        );
        let (_, features) = ensure_patch_features(
            env,
            ctx,
            recording_id,
            &params,
            request.batch_size,
            &mut model,
            share,
        )?;
        results.push(features.to_json());
    }
    ctx.progress(1.0, EMBED_PATCHES, "done");
    Ok(json!({ "recordings": results }))
}

/// The preprocessing artifacts and patch features of one recording, made when missing (the
/// EfficientNet is loaded into `model` on first need).
pub(super) fn ensure_patch_features(
    env: &StageEnv,
    ctx: &JobContext,
    recording_id: &str,
    params: &PreprocessParams,
    batch_size: usize,
    model: &mut Option<crate::vision::efficientnet::EfficientNetLite0>,
    (offset, scale): (f64, f64),
) -> Result<(StageOutput, StageOutput), JobError> {
    let pre = preprocess_recording(env, ctx, recording_id, params, (offset, 0.5 * scale))?;
    let precision = crate::device::Precision::for_inference(env.device);
    // f32 features keep the key they had before bf16 inference existed.
    let net_name = match precision {
        crate::device::Precision::F32 => "efficientnet-lite0".to_string(),
        other => format!("efficientnet-lite0-{}", other.name()),
    };
    let key = params_key(
        FEATURES_FORMAT,
        &(params_key(ARTIFACT_FORMAT, params), net_name),
    );
    if let Some(output) = stored_output(env, ctx, EMBED_PATCHES, recording_id, &key, "clips.json")?
    {
        return Ok((pre, output));
    }
    if model.is_none() {
        let path = crate::vision::efficientnet::weights_path();
        *model = Some(
            crate::vision::efficientnet::EfficientNetLite0::load_in(&path, env.device, precision)
                .map_err(|e| JobError::Abort(e.to_string()))?,
        );
    }
    let net = model
        .as_ref()
        .ok_or_else(|| JobError::Abort("model not loaded".into()))?;
    let tmp = tmp_dir(env, ctx, EMBED_PATCHES, recording_id);
    let written = write_patch_features(
        env,
        ctx,
        net,
        &pre,
        &tmp,
        batch_size,
        (offset + 0.5 * scale, 0.5 * scale),
    )
    .inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&tmp);
    })?;
    place(
        &tmp,
        &stage_dir(env, EMBED_PATCHES, recording_id, &key).0,
        "clips.json",
    )?;
    let summary = json!({ "patches": written, "dim": crate::vision::efficientnet::FEATURE_DIM, "preprocess_path": pre.path });
    let features = record_output(env, ctx, EMBED_PATCHES, recording_id, &key, params, summary)?;
    Ok((pre, features))
}

/// Embeds the patches of one preprocessed recording into `out`; returns how many.
fn write_patch_features(
    env: &StageEnv,
    ctx: &JobContext,
    net: &crate::vision::efficientnet::EfficientNetLite0,
    pre: &StageOutput,
    out: &Path,
    batch_size: usize,
    (offset, scale): (f64, f64),
) -> Result<usize, JobError> {
    let artifacts =
        preprocess::Artifacts::open(&env.data_dir.root().join(&pre.path)).map_err(stage_error)?;
    let clips: Vec<usize> = artifacts
        .clips
        .iter()
        .filter(|c| c.patch.is_some())
        .map(|c| c.index)
        .collect();
    std::fs::create_dir_all(out).map_err(|e| retry(format!("{}: {e}", out.display())))?;
    let mut features: Vec<u8> =
        Vec::with_capacity(clips.len() * crate::vision::efficientnet::FEATURE_DIM * 4);
    let chunk = (batch_size * 4).max(1);
    for (n, group) in clips.chunks(chunk).enumerate() {
        ctx.checkpoint()?;
        let patches = group
            .iter()
            .map(|&clip| {
                let path = artifacts.patch_path(clip);
                image::open(&path)
                    .map(|i| i.into_rgb8())
                    .map_err(|e| JobError::Abort(format!("{}: {e}", path.display())))
            })
            .collect::<Result<Vec<_>, _>>()?;
        for row in net
            .embed_patches(&patches, batch_size)
            .map_err(|e| JobError::Abort(e.to_string()))?
        {
            features.extend(row.iter().flat_map(|v| v.to_le_bytes()));
        }
        let done = ((n + 1) * chunk).min(clips.len());
        ctx.progress(
            offset + scale * done as f64 / clips.len().max(1) as f64,
            EMBED_PATCHES,
            &format!("{}: {done} of {} patches", pre.recording_id, clips.len()),
        );
    }
    let write = |name: &str, bytes: &[u8]| {
        std::fs::write(out.join(name), bytes)
            .map_err(|e| retry(format!("{}: {e}", out.join(name).display())))
    };
    write("features.f32", &features)?;
    write(
        "clips.json",
        json!({ "dim": crate::vision::efficientnet::FEATURE_DIM, "clips": clips })
            .to_string()
            .as_bytes(),
    )?;
    Ok(clips.len())
}

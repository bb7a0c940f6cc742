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
    let mut params = request.params;
    let recording_ids = match (&request.recording_id, &ctx.dataset_id) {
        (Some(id), _) => vec![id.clone()],
        (None, Some(dataset_id)) => {
            let dataset = ctx
                .block_on(datasets::get(&env.db, dataset_id))
                .map_err(retry)?
                .ok_or_else(|| JobError::Abort(format!("no dataset {dataset_id}")))?;
            params.clip_seconds = dataset.row.clip_seconds;
            dataset.recording_ids
        }
        (None, None) => {
            return Err(JobError::Abort(
                "preprocess needs a recording_id or a dataset_id".into(),
            ))
        }
    };
    params
        .validate()
        .map_err(|e| JobError::Abort(format!("invalid params: {e}")))?;
    let mut results = Vec::new();
    for (k, recording_id) in recording_ids.iter().enumerate() {
        let share = (
            k as f64 / recording_ids.len() as f64,
            1.0 / recording_ids.len() as f64,
        );
        results.push(preprocess_recording(
            env,
            ctx,
            recording_id,
            &params,
            share,
        )?);
    }
    ctx.progress(1.0, PREPROCESS, "done");
    Ok(json!({ "params_key": params_key(ARTIFACT_FORMAT, &params), "recordings": results }))
}

/// Preprocesses one recording, or reuses its stored artifacts for the same parameters.
fn preprocess_recording(
    env: &StageEnv,
    ctx: &JobContext,
    recording_id: &str,
    params: &PreprocessParams,
    (offset, scale): (f64, f64),
) -> Result<serde_json::Value, JobError> {
    let key = params_key(ARTIFACT_FORMAT, params);
    let relative = PathBuf::from("artifacts")
        .join(PREPROCESS)
        .join(recording_id)
        .join(&key);
    let dir = env.data_dir.root().join(&relative);
    if let Some(row) = ctx
        .block_on(artifacts::get(&env.db, recording_id, PREPROCESS, &key))
        .map_err(retry)?
    {
        if dir.join("manifest.json").is_file() {
            let summary: serde_json::Value =
                serde_json::from_str(&row.summary_json).unwrap_or_default();
            return Ok(
                json!({ "recording_id": recording_id, "reused": true, "path": row.path, "summary": summary }),
            );
        }
    }
    let input = ctx
        .block_on(recordings::recording_input(
            &env.db,
            &env.blobs,
            recording_id,
        ))
        .map_err(retry)?
        .ok_or_else(|| JobError::Abort(format!("no recording {recording_id}")))?;
    let tmp = env
        .data_dir
        .artifacts_dir()
        .join("tmp")
        .join(format!("{}-{recording_id}", ctx.job_id));
    let _ = std::fs::remove_dir_all(&tmp);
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
    place(&tmp, &dir)?;
    let row = ArtifactRow {
        recording_id: recording_id.to_string(),
        stage: PREPROCESS.to_string(),
        params_key: key,
        params_json: serde_json::to_string(params).unwrap_or_default(),
        path: relative.display().to_string(),
        summary_json: serde_json::to_string(&summary).unwrap_or_default(),
        created_at: String::new(),
    };
    ctx.block_on(artifacts::insert(&env.db, &row))
        .map_err(retry)?;
    Ok(
        json!({ "recording_id": recording_id, "reused": false, "path": row.path, "summary": summary }),
    )
}

/// Renames a finished folder into place; if another run placed it first, keeps that one.
fn place(tmp: &Path, dir: &Path) -> Result<(), JobError> {
    if let Some(parent) = dir.parent() {
        std::fs::create_dir_all(parent).map_err(|e| retry(format!("{}: {e}", parent.display())))?;
    }
    if dir.join("manifest.json").is_file() {
        let _ = std::fs::remove_dir_all(tmp);
        return Ok(());
    }
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(tmp, dir).map_err(|e| retry(format!("{}: {e}", dir.display())))
}

fn retry(e: impl std::fmt::Display) -> JobError {
    JobError::Retry(e.to_string())
}

/// Bad stored data or parameters will not heal on a retry; I/O might.
fn stage_error(e: PreprocessError) -> JobError {
    match e {
        PreprocessError::Cancelled => JobError::Cancelled,
        PreprocessError::Io { .. } => JobError::Retry(e.to_string()),
        PreprocessError::Params(_)
        | PreprocessError::Wav { .. }
        | PreprocessError::Poses { .. }
        | PreprocessError::Image { .. }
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

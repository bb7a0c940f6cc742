//! The `adapt` job kind: lifelong learning as the service's own behaviour (issue 17). A new
//! recording of a trained dataset is measured by how surely the dataset's newest segmentation
//! model sees it against how surely it sees the dataset's own recordings
//! ([`crate::segmentation::Drift`]); past the threshold the model is adapted to it by an
//! `update` child (its clips labelled through the existing audio model, since sound does not
//! change with the light, the model fine-tuned into a child version, the map fused again).
//! `POST /v1/recordings?dataset_id=D` enqueues one for every new recording of a dataset with
//! a trained model unless the dataset's `auto_adapt` is off.

use serde::Deserialize;
use serde_json::{json, Value};

use super::context::JobContext;
use super::mapping::{load_inference_model, load_recording_input};
use super::registry::JobError;
use super::stages::{retry, StageEnv};
use super::update::UPDATE;
use crate::preprocess::views::recording_ground_sample;
use crate::segmentation::drift::Sight;
use crate::segmentation::{Drift, SegmentationModel};
use crate::store::datasets;
use crate::store::models::{self, ModelKind};

pub const ADAPT: &str = "adapt";

/// The drop in mean confidence past which a recording is adapted to (docs/results/adaptation.md:
/// 0.008 for a day drive of another world, 0.026 for a dusk drive of the training world).
pub const DEFAULT_DRIFT_THRESHOLD: f64 = 0.02;
/// The change of light (the color constancy gain, either way) past which a recording is
/// adapted to: dusk drives need 3–5 ×, day drives of other worlds little (docs/results/adaptation.md).
pub const DEFAULT_LIGHT_THRESHOLD: f64 = 2.0;

/// Frames sampled, evenly spread, from each recording measured.
const SIGHT_FRAMES: usize = 32;
/// Dataset recordings measured for the reference (the first ones).
const REFERENCE_RECORDINGS: usize = 4;
/// Share of the job's progress that measuring takes (the update the rest).
const MEASURE_SHARE: f64 = 0.05;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AdaptRequest {
    /// The new recording.
    recording_id: String,
    /// Drop of mean confidence at which to adapt; [`DEFAULT_DRIFT_THRESHOLD`] when absent.
    threshold: Option<f64>,
    /// Light change at which to adapt; [`DEFAULT_LIGHT_THRESHOLD`] when absent.
    light_threshold: Option<f64>,
    /// Fine-tuning epochs, as `update`'s.
    epochs: Option<usize>,
    /// Adapt whatever the drift (it is still measured and reported).
    #[serde(default)]
    force: bool,
}

fn abort(e: impl std::fmt::Display) -> JobError {
    JobError::Abort(e.to_string())
}

pub fn adapt_job(env: &StageEnv, ctx: &JobContext) -> Result<Value, JobError> {
    let started = std::time::Instant::now();
    let request: AdaptRequest = ctx.params()?;
    let threshold = request.threshold.unwrap_or(DEFAULT_DRIFT_THRESHOLD);
    if !(0.0..=1.0).contains(&threshold) {
        return Err(abort(format!(
            "invalid params: threshold must be in [0, 1], found {threshold}"
        )));
    }
    let light_threshold = request.light_threshold.unwrap_or(DEFAULT_LIGHT_THRESHOLD);
    if !(light_threshold >= 1.0 && light_threshold.is_finite()) {
        return Err(abort(format!(
            "invalid params: light_threshold must be at least 1, found {light_threshold}"
        )));
    }
    let dataset_id = ctx
        .dataset_id
        .clone()
        .ok_or_else(|| abort("adapt needs the trained dataset's dataset_id"))?;
    let dataset = ctx
        .block_on(datasets::get(&env.db, &dataset_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no dataset {dataset_id}")))?;
    let Some(model_id) = ctx
        .block_on(models::newest_model_id(
            &env.db,
            ModelKind::Segmentation,
            &dataset_id,
        ))
        .map_err(retry)?
    else {
        ctx.progress(1.0, ADAPT, "no segmentation model yet: nothing to adapt");
        return Ok(
            json!({ "adapted": false, "reason": "the dataset has no segmentation model yet" }),
        );
    };
    let model = load_inference_model(env, ctx, &model_id)?;
    ctx.progress(
        0.0,
        ADAPT,
        "measuring how surely the model sees the recording",
    );
    let new = sight(env, ctx, &model, &request.recording_id)?;
    let mut reference = Vec::new();
    for id in dataset.recording_ids.iter().take(REFERENCE_RECORDINGS) {
        reference.push(sight(env, ctx, &model, id)?.confidence);
    }
    let drift = Drift {
        reference_confidence: reference.iter().sum::<f64>() / reference.len().max(1) as f64,
        confidence: new.confidence,
        threshold,
        light_change: new.light_change,
        light_threshold,
    };
    let measured = json!({
        "segmentation_model_id": model_id,
        "recording_id": request.recording_id,
        "drift": {
            "reference_confidence": drift.reference_confidence,
            "confidence": drift.confidence,
            "drop": drift.drop(),
            "threshold": drift.threshold,
            "light_change": drift.light_change,
            "light_threshold": drift.light_threshold,
            "frames_per_recording": SIGHT_FRAMES,
        },
    });
    if !(request.force || drift.needs_adaptation()) {
        ctx.progress(
            1.0,
            ADAPT,
            "the model sees the recording as surely: not adapted",
        );
        return Ok(merge(
            measured,
            json!({ "adapted": false, "stages": [], "seconds": started.elapsed().as_secs_f64() }),
        ));
    }
    let mut update =
        json!({ "recording_ids": [request.recording_id], "segmentation_model_id": model_id });
    if let Some(epochs) = request.epochs {
        update["epochs"] = json!(epochs);
    }
    let updated = ctx.run_child_scaled(
        UPDATE,
        update,
        (MEASURE_SHARE, 1.0 - MEASURE_SHARE),
        "adapting",
    )?;
    ctx.progress(1.0, ADAPT, "adapted");
    Ok(merge(
        measured,
        json!({
            "adapted": true,
            "parent_id": model_id,
            "segmentation_model_id": updated["segmentation_model_id"],
            "map_id": updated["map_id"],
            "stages": updated["stages"],
            "seconds": started.elapsed().as_secs_f64(),
            "update": updated,
        }),
    ))
}

/// How the model sees frames spread over one recording.
fn sight(
    env: &StageEnv,
    ctx: &JobContext,
    model: &SegmentationModel,
    recording_id: &str,
) -> Result<Sight, JobError> {
    ctx.checkpoint()?;
    let input = load_recording_input(env, ctx, recording_id)?;
    let frames = recording_ground_sample(&input, SIGHT_FRAMES).map_err(abort)?;
    model.sight(&frames).map_err(abort)?.ok_or_else(|| {
        abort(format!(
            "recording {recording_id}: no frame sees the ground"
        ))
    })
}

/// `a`'s fields with `b`'s added (both objects).
fn merge(mut a: Value, b: Value) -> Value {
    if let (Some(a), Value::Object(b)) = (a.as_object_mut(), b) {
        a.extend(b);
    }
    a
}

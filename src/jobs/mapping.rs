//! The `build_map` job kind: every frame of the dataset's recordings segmented by a model
//! version, projected into the world by its pose and fused per cell into a map version.

use serde::Deserialize;
use serde_json::json;

use super::context::JobContext;
use super::learning::newest_of_dataset;
use super::registry::JobError;
use super::stages::{resolve_recordings, retry, StageEnv};
use crate::geometry::Trajectory;
use crate::mapping::{FrameLabels, Fusion, MapBuilder, MapParams};
use crate::preprocess::views::{recording_ground_sample, warp_frame, GROUND_COLOR_FRAMES};
use crate::preprocess::{PreprocessParams, RecordingInput};
use crate::segmentation::SegmentationModel;
use crate::store::maps::{save_map, MapLineage};
use crate::store::models::{self, ModelKind};
use crate::store::recordings;
use crate::vision::ColorGains;

pub const BUILD_MAP: &str = "build_map";
/// Frames segmented per forward pass.
const PREDICTION_BATCH: usize = 8;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BuildMapRequest {
    /// The newest segmentation model of the job's dataset when absent.
    segmentation_model_id: Option<String>,
    /// The recordings fused; the job's dataset's when absent.
    recording_ids: Option<Vec<String>>,
    #[serde(default)]
    map: MapParams,
}

fn abort(e: impl std::fmt::Display) -> JobError {
    JobError::Abort(e.to_string())
}

/// The gains `model` wants on the frames of `input` (color constancy; identity for models
/// without it, so their recordings are not read twice).
fn recording_gains(
    model: &SegmentationModel,
    input: &RecordingInput,
) -> Result<ColorGains, JobError> {
    if !model.uses_color_constancy() {
        return Ok(ColorGains::IDENTITY);
    }
    let sample = recording_ground_sample(input, GROUND_COLOR_FRAMES).map_err(abort)?;
    model.recording_gains(&sample).map_err(abort)
}

/// A recording's poses (the TUM trajectory of its bundle).
pub(super) fn recording_trajectory(
    input: &RecordingInput,
    recording_id: &str,
) -> Result<Trajectory, JobError> {
    let text = std::fs::read_to_string(&input.poses_path)
        .map_err(|e| retry(format!("{}: {e}", input.poses_path.display())))?;
    Trajectory::parse_tum(&text).map_err(|e| abort(format!("recording {recording_id}: poses: {e}")))
}

/// A stored segmentation model version, converted for inference.
pub(super) fn load_inference_model(
    env: &StageEnv,
    ctx: &JobContext,
    model_id: &str,
) -> Result<SegmentationModel, JobError> {
    let row = ctx
        .block_on(models::get_model(
            &env.db,
            ModelKind::Segmentation,
            model_id,
        ))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no segmentation model {model_id}")))?;
    Ok(
        SegmentationModel::load(&env.data_dir.root().join(&row.path), env.device)
            .map_err(abort)?
            .into_inference(),
    )
}

/// The recording a job reads, or why not.
pub(super) fn load_recording_input(
    env: &StageEnv,
    ctx: &JobContext,
    recording_id: &str,
) -> Result<RecordingInput, JobError> {
    ctx.block_on(recordings::recording_input(
        &env.db,
        &env.blobs,
        recording_id,
    ))
    .map_err(retry)?
    .ok_or_else(|| abort(format!("no recording {recording_id}")))
}

pub fn build_map_job(env: &StageEnv, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    let started = std::time::Instant::now();
    let request: BuildMapRequest = ctx.params()?;
    request
        .map
        .validate()
        .map_err(|e| abort(format!("invalid params: map: {e}")))?;
    let model_id = match request.segmentation_model_id {
        Some(id) => id,
        None => newest_of_dataset(
            ctx,
            "segmentation model",
            super::segmentation::TRAIN_SEGMENTATION,
            |d| async move { models::newest_model_id(&env.db, ModelKind::Segmentation, &d).await },
        )?,
    };
    let model = load_inference_model(env, ctx, &model_id)?;
    // The recordings only: preprocessing parameters do not matter to a map.
    let (recording_ids, _) =
        resolve_recordings(env, ctx, request.recording_ids, PreprocessParams::default())?;
    let mut builder: Option<MapBuilder> = None;
    let (mut fused, mut skipped) = (0usize, 0usize);
    for (r, recording_id) in recording_ids.iter().enumerate() {
        let input = load_recording_input(env, ctx, recording_id)?;
        let trajectory = recording_trajectory(&input, recording_id)?;
        if builder.is_none() {
            builder =
                Some(MapBuilder::new(request.map, &input.bev, model.num_classes()).map_err(abort)?);
        }
        let map = builder.as_mut().ok_or_else(|| abort("no map builder"))?;
        let gains = recording_gains(&model, &input)?;
        let posed: Vec<_> = input
            .frames
            .iter()
            .filter(|f| trajectory.pose_at(f.timestamp).is_some())
            .collect();
        skipped += input.frames.len() - posed.len();
        for batch in posed.chunks(PREDICTION_BATCH) {
            ctx.checkpoint()?;
            let bevs = batch
                .iter()
                .map(|frame| {
                    let mut bev = warp_frame(&input, frame.index).map_err(abort)?;
                    gains.apply(&mut bev.rgb);
                    Ok(bev)
                })
                .collect::<Result<Vec<_>, JobError>>()?;
            let inputs: Vec<_> = bevs.iter().map(|b| (&b.rgb, &b.visible[..])).collect();
            let predictions = model.predict_batch(&inputs).map_err(abort)?;
            for ((frame, bev), prediction) in batch.iter().zip(&bevs).zip(&predictions) {
                let probabilities = match request.map.fusion {
                    Fusion::Majority | Fusion::Confidence => None,
                    Fusion::Bayes => Some(
                        model
                            .class_probabilities(&bev.rgb, &bev.visible)
                            .map_err(abort)?,
                    ),
                };
                map.add_frame_at(
                    &trajectory,
                    frame.timestamp,
                    FrameLabels {
                        mask: &prediction.classes,
                        probabilities: probabilities.as_deref(),
                        confidence: Some(&prediction.confidence),
                    },
                )
                .map_err(|e| abort(format!("recording {recording_id}: {e}")))?;
            }
            fused += batch.len();
            let done = batch.last().map_or(0, |f| f.index + 1);
            ctx.progress(
                (r as f64 + done as f64 / input.frames.len().max(1) as f64)
                    / recording_ids.len() as f64
                    * 0.95,
                BUILD_MAP,
                &format!("{fused} frames fused"),
            );
        }
    }
    let map = builder
        .ok_or_else(|| abort("the dataset has no recording"))?
        .finish()
        .map_err(abort)?;
    let metrics = json!({
        "frames_fused": fused,
        "frames_skipped": skipped,
        "build_seconds": started.elapsed().as_secs_f64(),
    });
    let saved = ctx
        .block_on(save_map(
            &env.data_dir,
            &env.db,
            &env.blobs.tmp_dir(),
            &map,
            MapLineage {
                dataset_id: ctx.dataset_id.clone(),
                segmentation_model_id: Some(model_id.clone()),
                job_id: Some(ctx.job_id.clone()),
                metrics: metrics.clone(),
            },
        ))
        .map_err(retry)?;
    ctx.progress(1.0, BUILD_MAP, "done");
    Ok(json!({ "map_id": saved.id, "segmentation_model_id": model_id, "metrics": metrics }))
}

//! The `update` job kind: new recordings folded into a trained dataset without training from
//! scratch (the incremental work of issue 12). The new clips go to the existing clusters
//! through the existing audio model, the dataset's segmentation model is fine-tuned on the
//! frames they label (`finetune`), and the map is fused again from the dataset's recordings
//! and the new ones with the fine-tuned model (`build_map`), each stage a child job as in
//! `pipeline`. The dataset itself is not changed: its recordings stay those it was made with.

use std::time::Instant;

use serde::Deserialize;
use serde_json::{json, Value};

use super::context::JobContext;
use super::learning::newest_of_dataset;
use super::mapping::BUILD_MAP;
use super::registry::JobError;
use super::segmentation::{FINETUNE, TRAIN_SEGMENTATION};
use super::stages::{retry, StageEnv};
use crate::store::datasets;
use crate::store::models::{self, ModelKind};

pub const UPDATE: &str = "update";

/// Fine-tuning epochs of an update when not given: half of a `finetune`'s 10, which keeps a
/// 15-minute recording's update inside issue 12's 5 minutes on a 2-core CPU
/// (docs/benchmarks.md); the model starts from a trained version, not from ImageNet.
pub const DEFAULT_UPDATE_EPOCHS: usize = 5;

/// Share of an update's progress that fine-tuning takes (the map the rest).
const FINETUNE_SHARE: f64 = 0.6;

/// Payload of `update` (the job's `dataset_id` is the trained dataset).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct UpdateRequest {
    /// The new recordings.
    recording_ids: Vec<String>,
    /// The version fine-tuned; the dataset's newest when absent.
    segmentation_model_id: Option<String>,
    /// Labels the new clips; the model's clustering when absent.
    clustering_id: Option<String>,
    #[serde(default = "default_update_epochs")]
    epochs: usize,
    /// As `finetune`'s.
    label_share: Option<f64>,
    /// As `finetune`'s: frames of the dataset replayed per new frame.
    replay: Option<f64>,
    /// As `finetune`'s: the learning rate (a tenth of the version's when absent).
    lr: Option<f64>,
    /// As `build_map`'s.
    #[serde(default)]
    map: Value,
}

fn default_update_epochs() -> usize {
    DEFAULT_UPDATE_EPOCHS
}

fn abort(e: impl std::fmt::Display) -> JobError {
    JobError::Abort(e.to_string())
}

pub fn update_job(env: &StageEnv, ctx: &JobContext) -> Result<Value, JobError> {
    let started = Instant::now();
    let request: UpdateRequest = ctx.params()?;
    if request.recording_ids.is_empty() {
        return Err(abort("invalid params for update: recording_ids is empty"));
    }
    let dataset_id = ctx
        .dataset_id
        .clone()
        .ok_or_else(|| abort("update needs the trained dataset's dataset_id"))?;
    let dataset = ctx
        .block_on(datasets::get(&env.db, &dataset_id))
        .map_err(retry)?
        .ok_or_else(|| abort(format!("no dataset {dataset_id}")))?;
    let parent_id = match request.segmentation_model_id {
        Some(id) => id,
        None => newest_of_dataset(
            ctx,
            "segmentation model",
            TRAIN_SEGMENTATION,
            |d| async move { models::newest_model_id(&env.db, ModelKind::Segmentation, &d).await },
        )?,
    };
    let mut finetune = json!({
        "segmentation_model_id": parent_id,
        "recording_ids": request.recording_ids,
        "epochs": request.epochs,
    });
    if let Some(id) = request.clustering_id {
        finetune["clustering_id"] = json!(id);
    }
    if let Some(share) = request.label_share {
        finetune["label_share"] = json!(share);
    }
    if let Some(replay) = request.replay {
        finetune["replay"] = json!(replay);
    }
    if let Some(lr) = request.lr {
        finetune["lr"] = json!(lr);
    }
    let clock = Instant::now();
    let tuned = ctx.run_child_scaled(FINETUNE, finetune, (0.0, FINETUNE_SHARE), "fine-tuning")?;
    let finetune_seconds = clock.elapsed().as_secs_f64();
    let model_id = tuned["segmentation_model_id"]
        .as_str()
        .ok_or_else(|| abort("finetune returned no segmentation_model_id"))?
        .to_string();
    let fused = fused_recordings(dataset.recording_ids, &request.recording_ids);
    let map = match request.map {
        Value::Null => json!({}),
        given => given,
    };
    let clock = Instant::now();
    let mapped = ctx.run_child_scaled(
        BUILD_MAP,
        json!({ "segmentation_model_id": model_id, "recording_ids": fused, "map": map }),
        (FINETUNE_SHARE, 1.0 - FINETUNE_SHARE),
        "map building",
    )?;
    let map_seconds = clock.elapsed().as_secs_f64();
    ctx.progress(1.0, UPDATE, "done");
    Ok(json!({
        "segmentation_model_id": model_id,
        "parent_id": parent_id,
        "clustering_id": tuned["clustering_id"],
        "map_id": mapped["map_id"],
        "recording_ids": fused,
        "stages": [
            { "name": "fine-tuning", "kind": FINETUNE, "seconds": finetune_seconds,
              "metrics": tuned["metrics"] },
            { "name": "map building", "kind": BUILD_MAP, "seconds": map_seconds,
              "metrics": mapped["metrics"] },
        ],
        "seconds": started.elapsed().as_secs_f64(),
    }))
}

/// The dataset's recordings, then each new one not among them, in order.
fn fused_recordings(mut dataset: Vec<String>, new: &[String]) -> Vec<String> {
    for id in new {
        if !dataset.contains(id) {
            dataset.push(id.clone());
        }
    }
    dataset
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_map_fuses_the_dataset_and_each_new_recording_once() {
        let ids = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            fused_recordings(ids(&["a", "b"]), &ids(&["c", "a", "c"])),
            ids(&["a", "b", "c"])
        );
    }
}

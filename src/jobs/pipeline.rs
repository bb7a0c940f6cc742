//! The contract's `pipeline` job kind: every stage of the method on a dataset, each as a child
//! job (preprocessing, patch embedding, audio training, clustering, weak labelling with
//! segmentation training, map building), with overall progress, each stage's timing, and
//! reuse of stages whose inputs and parameters did not change.

use serde::Deserialize;
use serde_json::{json, Value};

use super::context::JobContext;
use super::learning::{CLUSTER, TRAIN_AUDIO};
use super::mapping::BUILD_MAP;
use super::registry::JobError;
use super::segmentation::TRAIN_SEGMENTATION;
use super::stages::{params_key, retry, StageEnv, EMBED_PATCHES, PREPROCESS};
use crate::store::Db;

pub const PIPELINE: &str = "pipeline";
const STAGE_FORMAT: &str = "terrasense-pipeline-stage/1";

/// Payload of `pipeline`: each stage's own parameters (see the stage kinds), all optional.
#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct PipelineRequest {
    preprocess: Value,
    triplets: Value,
    embedding: Value,
    cluster: Value,
    segmentation: Value,
    map: Value,
    /// Run every stage again even when a finished one could be reused.
    force: bool,
}

/// Object parameters or none.
fn object_or_empty(v: &Value) -> Value {
    if v.is_null() {
        json!({})
    } else {
        v.clone()
    }
}

/// One stage of the pipeline: its name (the contract's words), kind and payload.
struct Stage {
    name: &'static str,
    kind: &'static str,
    /// Share of the pipeline's expected time (for overall progress).
    weight: f64,
}

const STAGES: [Stage; 6] = [
    Stage {
        name: "preprocessing",
        kind: PREPROCESS,
        weight: 0.10,
    },
    Stage {
        name: "patch embedding",
        kind: EMBED_PATCHES,
        weight: 0.05,
    },
    Stage {
        name: "audio embedding training",
        kind: TRAIN_AUDIO,
        weight: 0.35,
    },
    Stage {
        name: "clustering",
        kind: CLUSTER,
        weight: 0.05,
    },
    Stage {
        name: "weak labelling and segmentation training",
        kind: TRAIN_SEGMENTATION,
        weight: 0.35,
    },
    Stage {
        name: "map building",
        kind: BUILD_MAP,
        weight: 0.10,
    },
];

async fn stored_stage(db: &Db, key: &str) -> Result<Option<(String, Value)>, sqlx::Error> {
    let row: Option<(String, String)> =
        sqlx::query_as("SELECT job_id, result_json FROM pipeline_stages WHERE stage_key = $1")
            .bind(key)
            .fetch_optional(&db.reader)
            .await?;
    Ok(row.map(|(job, result)| (job, serde_json::from_str(&result).unwrap_or(Value::Null))))
}

async fn record_stage(
    db: &Db,
    key: &str,
    kind: &str,
    job_id: &str,
    result: &Value,
) -> Result<(), crate::store::StoreError> {
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO pipeline_stages (stage_key, kind, job_id, result_json) VALUES ($1, $2, $3, $4) \
         ON CONFLICT (stage_key) DO UPDATE SET kind = excluded.kind, job_id = excluded.job_id, \
         result_json = excluded.result_json, created_at = excluded.created_at",
    )
    .bind(key)
    .bind(kind)
    .bind(job_id)
    .bind(result.to_string())
    .execute(&mut *tx)
    .await
    .map_err(crate::store::StoreError::from)?;
    tx.commit().await.map_err(crate::store::StoreError::from)?;
    Ok(())
}

/// Whether the rows a stored result names still exist (a deleted model is not reused).
async fn result_still_valid(db: &Db, result: &Value) -> Result<bool, sqlx::Error> {
    for (field, sql) in [
        ("audio_model_id", "SELECT 1 FROM models WHERE id = $1"),
        ("clustering_id", "SELECT 1 FROM clusterings WHERE id = $1"),
        (
            "segmentation_model_id",
            "SELECT 1 FROM models WHERE id = $1",
        ),
        ("map_id", "SELECT 1 FROM maps WHERE id = $1"),
    ] {
        if let Some(id) = result.get(field).and_then(Value::as_str) {
            let found: Option<(i64,)> = sqlx::query_as(sql)
                .bind(id)
                .fetch_optional(&db.reader)
                .await?;
            if found.is_none() {
                return Ok(false);
            }
        }
    }
    Ok(true)
}

pub fn pipeline_job(env: &StageEnv, ctx: &JobContext) -> Result<Value, JobError> {
    let request: PipelineRequest = ctx.params()?;
    let dataset_id = ctx
        .dataset_id
        .clone()
        .ok_or_else(|| JobError::Abort("pipeline runs on a dataset: give dataset_id".into()))?;
    let preprocess = object_or_empty(&request.preprocess);
    let mut done_share = 0.0;
    let mut stages = Vec::new();
    let mut ids = serde_json::Map::new();
    for stage in &STAGES {
        ctx.checkpoint()?;
        // Each stage consumes the ids the earlier ones produced (the newest of the dataset
        // would race with other pipelines on the same dataset).
        let payload = match stage.kind {
            PREPROCESS => preprocess.clone(),
            EMBED_PATCHES => json!({ "preprocess": preprocess }),
            TRAIN_AUDIO => json!({
                "preprocess": preprocess,
                "triplets": object_or_empty(&request.triplets),
                "embedding": object_or_empty(&request.embedding),
            }),
            CLUSTER => {
                let mut p = object_or_empty(&request.cluster);
                p["audio_model_id"] = ids.get("audio_model_id").cloned().unwrap_or(Value::Null);
                p
            }
            TRAIN_SEGMENTATION => {
                let mut p = object_or_empty(&request.segmentation);
                p["clustering_id"] = ids.get("clustering_id").cloned().unwrap_or(Value::Null);
                p
            }
            _ => json!({
                "segmentation_model_id": ids.get("segmentation_model_id").cloned().unwrap_or(Value::Null),
                "map": object_or_empty(&request.map),
            }),
        };
        let key = params_key(STAGE_FORMAT, &(stage.kind, &dataset_id, &payload));
        ctx.progress(
            done_share,
            stage.name,
            &format!("{} ({})", stage.name, stage.kind),
        );
        let started = std::time::Instant::now();
        let reusable = if request.force {
            None
        } else {
            ctx.block_on(async {
                match stored_stage(&env.db, &key).await? {
                    Some((job, result)) if result_still_valid(&env.db, &result).await? => {
                        Ok::<_, sqlx::Error>(Some((job, result)))
                    }
                    _ => Ok(None),
                }
            })
            .map_err(retry)?
        };
        let (job_id, result, reused) = match reusable {
            Some((job, result)) => (job, result, true),
            None => {
                let result = ctx
                    .run_child_scaled(stage.kind, payload, (done_share, stage.weight), stage.name)
                    .map_err(|e| match e {
                        JobError::Abort(message) => {
                            JobError::Abort(format!("stage {} failed: {message}", stage.name))
                        }
                        other => other,
                    })?;
                let job_id = result_job_id(env, ctx, stage.kind)?;
                ctx.block_on(record_stage(&env.db, &key, stage.kind, &job_id, &result))
                    .map_err(retry)?;
                (job_id, result, false)
            }
        };
        for field in [
            "audio_model_id",
            "clustering_id",
            "segmentation_model_id",
            "map_id",
        ] {
            if let Some(v) = result.get(field) {
                ids.insert(field.to_string(), v.clone());
            }
        }
        done_share += stage.weight;
        stages.push(json!({
            "name": stage.name,
            "kind": stage.kind,
            "job_id": job_id,
            "seconds": started.elapsed().as_secs_f64(),
            "reused": reused,
        }));
    }
    ctx.progress(1.0, PIPELINE, "done");
    let mut result = Value::Object(ids);
    result["stages"] = Value::Array(stages);
    Ok(result)
}

/// The id of the child job that just finished (the newest child of this kind).
fn result_job_id(env: &StageEnv, ctx: &JobContext, kind: &str) -> Result<String, JobError> {
    let row: Option<(String,)> = ctx
        .block_on(
            sqlx::query_as(
                "SELECT id FROM jobs WHERE parent_id = $1 AND kind = $2 ORDER BY created_at DESC, rowid DESC LIMIT 1",
            )
            .bind(&ctx.job_id)
            .bind(kind)
            .fetch_optional(&env.db.reader),
        )
        .map_err(retry)?;
    Ok(row.map(|(id,)| id).unwrap_or_default())
}

//! The job kinds this build knows, registered in one place so that `serve` (which checks
//! kinds at enqueue) and `terrasense worker` (which runs them) agree. Each stage of the
//! method adds its kind here (`preprocess`, `pipeline`, …), capturing the torch device its
//! workers use.

use serde_json::json;

use super::adapt;
use super::context::JobContext;
use super::learning;
use super::mapping;
use super::pipeline;
use super::registry::{JobError, JobRegistry};
use super::segmentation;
use super::stages::{self, StageEnv};
use super::update;

/// Every kind of this build; handlers that train or infer run on `env.device`.
pub fn standard_registry(env: StageEnv) -> JobRegistry {
    let mut registry = JobRegistry::new();
    registry.register_with("noop", 1, noop);
    let preprocess_env = env.clone();
    registry.register(stages::PREPROCESS, move |ctx: &JobContext| {
        stages::preprocess_job(&preprocess_env, ctx)
    });
    let embed_env = env.clone();
    registry.register(stages::EMBED_PATCHES, move |ctx: &JobContext| {
        stages::embed_patches_job(&embed_env, ctx)
    });
    let train_env = env.clone();
    registry.register(learning::TRAIN_AUDIO, move |ctx: &JobContext| {
        learning::train_audio_job(&train_env, ctx)
    });
    let cluster_env = env.clone();
    registry.register(learning::CLUSTER, move |ctx: &JobContext| {
        learning::cluster_job(&cluster_env, ctx)
    });
    let segmentation_env = env.clone();
    registry.register(segmentation::TRAIN_SEGMENTATION, move |ctx: &JobContext| {
        segmentation::train_segmentation_job(&segmentation_env, ctx)
    });
    let finetune_env = env.clone();
    registry.register(segmentation::FINETUNE, move |ctx: &JobContext| {
        segmentation::finetune_job(&finetune_env, ctx)
    });
    let map_env = env.clone();
    registry.register(mapping::BUILD_MAP, move |ctx: &JobContext| {
        mapping::build_map_job(&map_env, ctx)
    });
    let adapt_env = env.clone();
    registry.register(adapt::ADAPT, move |ctx: &JobContext| {
        adapt::adapt_job(&adapt_env, ctx)
    });
    let update_env = env.clone();
    registry.register(update::UPDATE, move |ctx: &JobContext| {
        update::update_job(&update_env, ctx)
    });
    registry.register(pipeline::PIPELINE, move |ctx: &JobContext| {
        pipeline::pipeline_job(&env, ctx)
    });
    registry
}

/// Echoes its params: checks that a deployment's workers pick up and finish jobs.
fn noop(ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    ctx.checkpoint()?;
    ctx.progress(1.0, "noop", "done");
    Ok(json!({ "params": ctx.payload }))
}

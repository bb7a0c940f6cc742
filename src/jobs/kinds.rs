//! The job kinds this build knows, registered in one place so that `serve` (which checks
//! kinds at enqueue) and `terrasense worker` (which runs them) agree. Each stage of the
//! method adds its kind here (`preprocess`, `pipeline`, …), capturing the torch device its
//! workers use.

use serde_json::json;

use super::context::JobContext;
use super::registry::{JobError, JobRegistry};

/// Every kind of this build; handlers that train or infer run on `device`.
pub fn standard_registry(device: tch::Device) -> JobRegistry {
    let mut registry = JobRegistry::new();
    registry.register_with("noop", 1, noop);
    // The device is captured by the stages' kinds as they are added.
    let _ = device;
    registry
}

/// Echoes its params: checks that a deployment's workers pick up and finish jobs.
fn noop(ctx: &JobContext) -> Result<serde_json::Value, JobError> {
    ctx.checkpoint()?;
    ctx.progress(1.0, "noop", "done");
    Ok(json!({ "params": ctx.payload }))
}

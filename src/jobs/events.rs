//! Job state and progress changes, broadcast in-process for the SSE endpoint. Jobs run by
//! other processes do not appear here; the endpoint also polls the row for those.

use serde::Serialize;

use crate::store::jobs::{JobRecord, JobStatus};

/// A snapshot of what a dashboard shows of a job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobEvent {
    pub id: String,
    pub kind: String,
    pub status: JobStatus,
    pub progress: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub attempt: i64,
    pub error: Option<String>,
}

impl JobEvent {
    pub fn of(job: &JobRecord) -> Self {
        Self {
            id: job.id.clone(),
            kind: job.kind.clone(),
            status: job.status,
            progress: job.progress,
            stage: job.stage.clone(),
            message: job.message.clone(),
            attempt: job.attempt,
            error: job.last_error.clone(),
        }
    }
}

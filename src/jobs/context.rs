//! What a running job's handler sees: its payload, attempt, cancellation token, a progress
//! reporter, and child jobs, so that a pipeline runs the method's stages as jobs of their own.
//!
//! Handlers run on blocking threads; the context's methods block on the runtime where they
//! need the database.

use std::time::Duration;

use serde::de::DeserializeOwned;
use tokio::runtime::Handle;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::registry::JobError;
use super::worker;
use super::Queue;
use crate::store::jobs::{JobRecord, JobStatus, NewJob};

/// The latest progress a handler reported; the worker writes it to the row.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    pub fraction: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
}

pub struct JobContext {
    pub job_id: String,
    pub kind: String,
    /// 1 on the first run, counting runs cut short by a lost worker.
    pub attempt: i64,
    pub payload: serde_json::Value,
    pub dataset_id: Option<String>,
    pub(crate) cancel: CancellationToken,
    pub(crate) progress: watch::Sender<Option<Progress>>,
    pub(crate) queue: Queue,
    pub(crate) owner: String,
    pub(crate) shutdown: CancellationToken,
    pub(crate) runtime: Handle,
}

impl JobContext {
    /// The payload as the stage's parameter type; a payload that does not fit aborts the job
    /// (running it again would not help).
    pub fn params<T: DeserializeOwned>(&self) -> Result<T, JobError> {
        serde_json::from_value(self.payload.clone())
            .map_err(|e| JobError::Abort(format!("invalid params for {}: {e}", self.kind)))
    }

    /// Set when the job's cancel was requested, its lease was lost, or the worker shuts down.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }

    pub fn cancellation_token(&self) -> &CancellationToken {
        &self.cancel
    }

    /// Runs a future (a store call) to completion from the handler's blocking thread.
    pub fn block_on<F: std::future::Future>(&self, future: F) -> F::Output {
        self.runtime.block_on(future)
    }

    /// `Err(Cancelled)` once cancelled: `ctx.checkpoint()?` between steps.
    pub fn checkpoint(&self) -> Result<(), JobError> {
        if self.is_cancelled() {
            Err(JobError::Cancelled)
        } else {
            Ok(())
        }
    }

    /// Reports progress in [0, 1] (clamped; NaN counts as 0) with a stage name and message.
    /// Cheap: only the latest report is kept and written by the worker.
    pub fn progress(&self, fraction: f64, stage: &str, message: &str) {
        let fraction = if fraction.is_nan() {
            0.0
        } else {
            fraction.clamp(0.0, 1.0)
        };
        self.progress.send_replace(Some(Progress {
            fraction,
            stage: Some(stage.to_string()),
            message: Some(message.to_string()),
        }));
    }

    fn child_job(&self, kind: &str, payload: serde_json::Value) -> NewJob {
        let mut job = NewJob::new(kind, payload);
        job.parent_id = Some(self.job_id.clone());
        job.dataset_id = self.dataset_id.clone();
        job
    }

    /// Runs a child job on this worker now, and returns its result. The child is a row of its
    /// own (with its own progress, retries and result); it is claimed at insert, so no other
    /// worker can take it, and a pipeline needs no second free worker. A child that fails
    /// fails the parent (`Abort`); one that is queued for retry is waited for.
    pub fn run_child(
        &self,
        kind: &str,
        payload: serde_json::Value,
    ) -> Result<serde_json::Value, JobError> {
        self.run_child_with_progress(kind, payload, None)
    }

    /// [`Self::run_child`], mirroring the child's progress into this job's as
    /// `offset + scale · child progress` under `stage` (a pipeline's overall progress).
    pub fn run_child_scaled(
        &self,
        kind: &str,
        payload: serde_json::Value,
        (offset, scale): (f64, f64),
        stage: &str,
    ) -> Result<serde_json::Value, JobError> {
        self.run_child_with_progress(kind, payload, Some((offset, scale, stage)))
    }

    fn run_child_with_progress(
        &self,
        kind: &str,
        payload: serde_json::Value,
        mirror: Option<(f64, f64, &str)>,
    ) -> Result<serde_json::Value, JobError> {
        let job = self.child_job(kind, payload);
        let queue = self.queue.clone();
        let owner = self.owner.clone();
        let shutdown = self.shutdown.clone();
        let parent_cancel = self.cancel.clone();
        let child = self.runtime.block_on(async move {
            let child = queue
                .enqueue_claimed(job, &owner)
                .await
                .map_err(|e| JobError::Retry(format!("could not enqueue child: {e}")))?;
            let run = worker::run_claimed(
                &queue,
                child.clone(),
                &owner,
                &shutdown,
                Some(&parent_cancel),
                worker::OnShutdown::Cancel,
            );
            match mirror {
                None => run.await,
                Some(mirror) => {
                    tokio::pin!(run);
                    loop {
                        tokio::select! {
                            () = &mut run => break,
                            () = tokio::time::sleep(Duration::from_millis(500)) => {
                                self.mirror_progress(&queue, &child.id, mirror).await;
                            }
                        }
                    }
                }
            }
            Ok::<_, JobError>(child)
        })?;
        let mut results = self.wait_for(&[child.id])?;
        Ok(results.pop().unwrap_or(serde_json::Value::Null))
    }

    async fn mirror_progress(
        &self,
        queue: &Queue,
        child: &str,
        (offset, scale, stage): (f64, f64, &str),
    ) {
        if let Ok(job) = queue.get(child).await {
            let message = format!("{stage}: {}", job.message.as_deref().unwrap_or(""));
            self.progress(offset + scale * job.progress, stage, &message);
        }
    }

    /// Enqueues a child for any worker to run; wait for it with [`Self::wait_for`]. Children
    /// run in parallel only when other workers are free.
    pub fn spawn_child(&self, kind: &str, payload: serde_json::Value) -> Result<String, JobError> {
        let job = self.child_job(kind, payload);
        let queue = self.queue.clone();
        let child = self
            .runtime
            .block_on(async move { queue.enqueue(job).await })
            .map_err(|e| match e {
                super::QueueError::UnknownKind { .. } => JobError::Abort(e.to_string()),
                super::QueueError::Store(_) => JobError::Retry(e.to_string()),
            })?;
        Ok(child.id)
    }

    /// Waits until every listed job has finished and returns their results in order. Fails
    /// with `Abort` naming the first child that failed or was cancelled; if this job is
    /// cancelled meanwhile, asks the children to stop and returns `Cancelled`.
    pub fn wait_for(&self, ids: &[String]) -> Result<Vec<serde_json::Value>, JobError> {
        let poll = self
            .queue
            .config()
            .poll_interval
            .min(Duration::from_millis(200));
        self.runtime.block_on(async {
            let mut results = Vec::with_capacity(ids.len());
            for id in ids {
                let job = self.wait_final(id, poll).await?;
                // A child stopped by this job's own cancellation (or shutdown) is not a failure.
                self.checkpoint()?;
                results.push(child_result(&job)?);
            }
            Ok(results)
        })
    }

    async fn wait_final(&self, id: &str, poll: Duration) -> Result<JobRecord, JobError> {
        loop {
            let job = self
                .queue
                .get(id)
                .await
                .map_err(|e| JobError::Retry(format!("could not read child {id}: {e}")))?;
            if job.status.is_final() {
                return Ok(job);
            }
            tokio::select! {
                _ = self.cancel.cancelled() => {
                    // Best effort: the parent is going away either way.
                    let _ = self.queue.cancel(id).await;
                    return Err(JobError::Cancelled);
                }
                _ = tokio::time::sleep(poll) => {}
            }
        }
    }
}

fn child_result(job: &JobRecord) -> Result<serde_json::Value, JobError> {
    match job.status {
        JobStatus::Succeeded => Ok(job.result.clone().unwrap_or(serde_json::Value::Null)),
        JobStatus::Cancelled => Err(JobError::Abort(format!(
            "child job {} ({}) was cancelled",
            job.id, job.kind
        ))),
        JobStatus::Failed | JobStatus::Queued | JobStatus::Running => {
            Err(JobError::Abort(format!(
                "child job {} ({}) failed: {}",
                job.id,
                job.kind,
                job.last_error.as_deref().unwrap_or("no error recorded")
            )))
        }
    }
}

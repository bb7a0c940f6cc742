//! The job queue: every stage of the method runs as a job of a registered kind, claimed by
//! workers in this process (`serve --workers N`) or in others (`terrasense worker`) from the
//! SQLite `jobs` table, with leases, heartbeats, retries with backoff, cancellation, and
//! parent/child jobs so that a pipeline runs as stages.
//!
//! [`Queue`] is the handle the API and the workers share: it checks kinds against the
//! [`JobRegistry`], wakes idle in-process workers on enqueue, and broadcasts [`JobEvent`]s.

pub mod adapt;
pub mod context;
pub mod events;
pub mod kinds;
pub mod learning;
pub mod mapping;
pub mod pipeline;
pub mod registry;
pub mod segmentation;
pub mod stages;
pub mod update;
pub mod worker;

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tokio::sync::{broadcast, Notify};

use crate::store::jobs::{CancelOutcome, JobRecord, JobStore, JobStoreError, NewJob};
use crate::store::Db;

pub use context::{JobContext, Progress};
pub use events::JobEvent;
pub use kinds::standard_registry;
pub use registry::{JobError, JobHandler, JobKind, JobRegistry};
pub use worker::{worker_id_prefix, WorkerPool};

#[derive(Debug, thiserror::Error)]
pub enum QueueError {
    #[error("unknown job kind {kind:?}; known kinds: {known:?}")]
    UnknownKind { kind: String, known: Vec<String> },
    #[error(transparent)]
    Store(#[from] JobStoreError),
}

/// Timing of the queue; the defaults suit training jobs, tests shorten them.
#[derive(Debug, Clone, Copy)]
pub struct QueueConfig {
    /// How long a claim lasts without a heartbeat; heartbeats come every third of it.
    pub lease: Duration,
    /// Retry delay base: a retried job waits `base · 2^attempt`.
    pub backoff_base: Duration,
    /// How often an idle worker looks for due jobs (enqueues in this process wake it at
    /// once; other processes' enqueues and retry times are found by polling).
    pub poll_interval: Duration,
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            lease: Duration::from_secs(30),
            backoff_base: Duration::from_secs(5),
            poll_interval: Duration::from_millis(500),
        }
    }
}

#[derive(Clone, Debug)]
pub struct Queue {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    store: JobStore,
    registry: JobRegistry,
    config: QueueConfig,
    events: broadcast::Sender<JobEvent>,
    wake: Notify,
    on_final: OnceLock<FinalObserver>,
}

/// Told of every job this process's workers bring to a final state (metrics).
pub type FinalObserverFn = dyn Fn(&JobRecord) + Send + Sync;

struct FinalObserver(Arc<FinalObserverFn>);

impl std::fmt::Debug for FinalObserver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FinalObserver")
    }
}

impl Queue {
    pub fn new(db: Db, registry: JobRegistry, config: QueueConfig) -> Self {
        let (events, _) = broadcast::channel(1024);
        Self {
            inner: Arc::new(Inner {
                store: JobStore::new(db, config.backoff_base),
                registry,
                config,
                events,
                wake: Notify::new(),
                on_final: OnceLock::new(),
            }),
        }
    }

    pub fn store(&self) -> &JobStore {
        &self.inner.store
    }

    pub fn registry(&self) -> &JobRegistry {
        &self.inner.registry
    }

    pub fn config(&self) -> QueueConfig {
        self.inner.config
    }

    /// State and progress changes of jobs run or changed by this process.
    pub fn subscribe(&self) -> broadcast::Receiver<JobEvent> {
        self.inner.events.subscribe()
    }

    /// Sets the observer of final states (once; later calls are ignored), e.g. to record
    /// job durations by kind: `finished_at_ms - started_at_ms` of the record.
    pub fn set_final_observer(&self, observer: impl Fn(&JobRecord) + Send + Sync + 'static) {
        let _ = self.inner.on_final.set(FinalObserver(Arc::new(observer)));
    }

    pub(crate) fn publish(&self, job: &JobRecord) {
        if job.status.is_final() {
            if let Some(observer) = self.inner.on_final.get() {
                (observer.0)(job);
            }
        }
        // No subscribers is the normal case; nothing to do then.
        let _ = self.inner.events.send(JobEvent::of(job));
    }

    pub(crate) async fn wait_for_work(&self) {
        self.inner.wake.notified().await;
    }

    /// Wakes this process's idle workers (a job was enqueued here or, told by PostgreSQL,
    /// elsewhere).
    pub(crate) fn wake_workers(&self) {
        self.inner.wake.notify_waiters();
    }

    /// Checks the kind, fills in its default attempts, stores the job and wakes a worker.
    pub async fn enqueue(&self, mut job: NewJob) -> Result<JobRecord, QueueError> {
        self.prepare(&mut job)?;
        let record = self.store().enqueue(&job).await?;
        self.publish(&record);
        self.inner.wake.notify_waiters();
        Ok(record)
    }

    /// Enqueues a job already claimed by `owner` (a child a parent runs inline).
    pub(crate) async fn enqueue_claimed(
        &self,
        mut job: NewJob,
        owner: &str,
    ) -> Result<JobRecord, QueueError> {
        self.prepare(&mut job)?;
        let record = self
            .store()
            .enqueue_claimed(&job, owner, self.inner.config.lease)
            .await?;
        self.publish(&record);
        Ok(record)
    }

    fn prepare(&self, job: &mut NewJob) -> Result<(), QueueError> {
        let kind = self
            .registry()
            .get(&job.kind)
            .ok_or_else(|| QueueError::UnknownKind {
                kind: job.kind.clone(),
                known: self.registry().names().map(str::to_string).collect(),
            })?;
        job.max_attempts.get_or_insert(kind.max_attempts);
        Ok(())
    }

    pub async fn get(&self, id: &str) -> Result<JobRecord, QueueError> {
        Ok(self.store().get(id).await?)
    }

    /// Cancels a queued job at once, or asks a running one to stop.
    pub async fn cancel(&self, id: &str) -> Result<CancelOutcome, QueueError> {
        let outcome = self.store().request_cancel(id).await?;
        if outcome == CancelOutcome::Cancelled {
            if let Ok(job) = self.store().get(id).await {
                self.publish(&job);
            }
        }
        Ok(outcome)
    }
}

//! Workers: claim loops that run jobs' handlers on blocking threads while they keep the
//! lease alive, pass progress to the row and cancellation to the handler.
//!
//! A [`WorkerPool`] owns its workers' join handles and a shutdown token. On shutdown each
//! worker cancels its running handler and, once the handler returns, hands the job back to
//! the queue without counting the attempt; `join` returns when every worker has stopped. A
//! worker that dies without that (its process killed) just stops heartbeating: its lease runs
//! out and another worker reclaims the job.
//!
//! Idle workers wake when this process enqueues a job. On SQLite they also poll for other
//! processes' jobs; on PostgreSQL a listener (`LISTEN`) wakes them when any process enqueues
//! or hands back a job, and between notifications they sleep until the next job falls due
//! by the clock (a retry, a lease running out).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use super::context::{JobContext, Progress};
use super::registry::JobError;
use super::Queue;
use crate::store::jobs::{
    now_ms, Finish, JobRecord, JobStoreError, KindFilter, Lease, JOBS_CHANNEL,
};

/// The longest an idle worker on PostgreSQL sleeps between looks at the queue while it
/// listens: a guard against a lost notification, not the way jobs are found.
const MAX_IDLE_WAIT: Duration = Duration::from_secs(30);

/// `hostname-pid`: worker `n` of this process is `hostname-pid-n`.
pub fn worker_id_prefix() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_string());
    format!("{host}-{}", std::process::id())
}

pub struct WorkerPool {
    handles: Vec<JoinHandle<()>>,
    shutdown: CancellationToken,
}

impl WorkerPool {
    /// Starts `workers` claim loops on the current runtime; they stop when `shutdown` is
    /// cancelled.
    pub fn start(queue: Queue, workers: usize, shutdown: CancellationToken) -> Self {
        Self::start_taking(queue, workers, KindFilter::Any, shutdown)
    }

    /// [`WorkerPool::start`] claiming only the jobs of the kinds `kinds` takes. Children a
    /// claimed job runs inline (a pipeline's stages) run in its worker whatever their kind.
    pub fn start_taking(
        queue: Queue,
        workers: usize,
        kinds: KindFilter,
        shutdown: CancellationToken,
    ) -> Self {
        let prefix = worker_id_prefix();
        let listening = Arc::new(AtomicBool::new(false));
        let mut handles: Vec<JoinHandle<()>> = (0..workers)
            .map(|n| {
                let queue = queue.clone();
                let shutdown = shutdown.clone();
                let owner = format!("{prefix}-{n}");
                let kinds = kinds.clone();
                let listening = Arc::clone(&listening);
                tokio::spawn(
                    async move { claim_loop(queue, owner, kinds, listening, shutdown).await },
                )
            })
            .collect();
        if let Some(url) = queue.store().db().postgres_url().map(str::to_string) {
            let shutdown = shutdown.clone();
            handles.push(tokio::spawn(async move {
                listen_for_jobs(queue, url, listening, shutdown).await
            }));
        }
        Self { handles, shutdown }
    }

    pub fn shutdown(&self) {
        self.shutdown.cancel();
    }

    /// Waits for every worker to stop (after `shutdown`, or the token's cancellation).
    pub async fn join(self) {
        for handle in self.handles {
            if let Err(e) = handle.await {
                tracing::error!(error = %e, "a worker task panicked");
            }
        }
    }
}

/// Wakes the workers on every notification of [`JOBS_CHANNEL`]; `listening` says whether
/// notifications arrive now (the workers poll while they do not).
async fn listen_for_jobs(
    queue: Queue,
    url: String,
    listening: Arc<AtomicBool>,
    shutdown: CancellationToken,
) {
    while !shutdown.is_cancelled() {
        let connected = async {
            let mut listener = sqlx::postgres::PgListener::connect(&url).await?;
            // Reconnecting is ours, with a pause: the listener's own retries without one
            // spin a core while the server is away.
            listener.eager_reconnect(false);
            listener.listen(JOBS_CHANNEL).await?;
            Ok::<_, sqlx::Error>(listener)
        };
        let mut listener = match connected.await {
            Ok(listener) => listener,
            Err(e) => {
                tracing::warn!(error = %e, "listening for jobs failed; polling meanwhile");
                tokio::select! {
                    _ = shutdown.cancelled() => {}
                    _ = tokio::time::sleep(Duration::from_secs(5)) => {}
                }
                continue;
            }
        };
        listening.store(true, Ordering::Relaxed);
        // A look at the queue first: notifications sent before LISTEN are not delivered.
        queue.wake_workers();
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => break,
                received = listener.try_recv() => match received {
                    Ok(Some(_)) => queue.wake_workers(),
                    Ok(None) => {
                        tracing::warn!("the job listener lost its connection");
                        break;
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "the job listener failed");
                        break;
                    }
                },
            }
        }
        listening.store(false, Ordering::Relaxed);
    }
}

/// How long an idle worker waits before it looks at the queue again, unless woken: the poll
/// interval, or while notifications arrive, until the next job falls due by the clock (the
/// poll interval when one is due already: a due job of a kind this worker does not take).
async fn idle_wait(queue: &Queue, listening: &AtomicBool) -> Duration {
    let poll = queue.config().poll_interval;
    if !listening.load(Ordering::Relaxed) {
        return poll;
    }
    match queue.store().next_due_ms().await {
        Ok(Some(due)) => match u64::try_from(due - now_ms()) {
            Ok(ms) if ms > 0 => Duration::from_millis(ms).min(MAX_IDLE_WAIT),
            _ => poll,
        },
        Ok(None) => MAX_IDLE_WAIT,
        Err(e) => {
            tracing::warn!(error = %e, "reading when the next job is due failed");
            poll
        }
    }
}

async fn claim_loop(
    queue: Queue,
    owner: String,
    kinds: KindFilter,
    listening: Arc<AtomicBool>,
    shutdown: CancellationToken,
) {
    tracing::info!(worker = %owner, ?kinds, "worker started");
    let poll = queue.config().poll_interval;
    let lease = queue.config().lease;
    while !shutdown.is_cancelled() {
        match queue.store().claim_kinds(&owner, lease, &kinds).await {
            Ok(Some(job)) => {
                queue.publish(&job);
                run_claimed(&queue, job, &owner, &shutdown, None, OnShutdown::Release).await;
            }
            Ok(None) => {
                let idle = idle_wait(&queue, &listening).await;
                tokio::select! {
                    _ = shutdown.cancelled() => {}
                    _ = queue.wait_for_work() => {}
                    _ = tokio::time::sleep(idle) => {}
                }
            }
            Err(e) => {
                tracing::warn!(worker = %owner, error = %e, "claiming a job failed");
                tokio::select! {
                    _ = shutdown.cancelled() => {}
                    _ = tokio::time::sleep(poll) => {}
                }
            }
        }
    }
    tracing::info!(worker = %owner, "worker stopped");
}

/// What a job interrupted by shutdown becomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum OnShutdown {
    /// Back to the queue, attempt not counted: top-level jobs.
    Release,
    /// Cancelled: inline children, which their parent creates afresh when it runs again.
    Cancel,
}

/// Runs a claimed job's handler to the end, heartbeating meanwhile, and records the outcome.
/// `parent_cancel` links an inline child's cancellation to its parent's.
pub(crate) async fn run_claimed(
    queue: &Queue,
    job: JobRecord,
    owner: &str,
    shutdown: &CancellationToken,
    parent_cancel: Option<&CancellationToken>,
    on_shutdown: OnShutdown,
) {
    let Some(lease) = job.lease() else {
        tracing::error!(job = %job.id, "run_claimed called with a job that is not running");
        return;
    };
    let Some(kind) = queue.registry().get(&job.kind).cloned() else {
        // Enqueued by a process of another build. Releasing it would have this worker claim
        // it again at once, in a loop; failing it says what is wrong.
        tracing::warn!(job = %job.id, kind = %job.kind, "no handler here for this kind");
        let error = format!("worker {owner} has no handler for job kind {:?}", job.kind);
        record(queue, &lease, Outcome::Finish(Finish::Failed(error))).await;
        return;
    };
    let cancel = parent_cancel.map_or_else(CancellationToken::new, |p| p.child_token());
    let (progress_tx, mut progress_rx) = watch::channel(None);
    let ctx = JobContext {
        job_id: job.id.clone(),
        kind: job.kind.clone(),
        attempt: job.attempt,
        payload: job.payload.clone(),
        dataset_id: job.dataset_id.clone(),
        cancel: cancel.clone(),
        progress: progress_tx,
        queue: queue.clone(),
        owner: owner.to_string(),
        shutdown: shutdown.clone(),
        runtime: tokio::runtime::Handle::current(),
    };
    let handler = kind.handler.clone();
    let mut task = tokio::task::spawn_blocking(move || handler.run(&ctx));

    let lease_time = queue.config().lease;
    let mut heartbeat = tokio::time::interval(heartbeat_period(lease_time));
    heartbeat.tick().await; // the first tick is immediate; the claim just set the lease
    let mut progress_tick = tokio::time::interval(PROGRESS_WRITE_PERIOD);
    progress_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut lost = false;
    let mut shutting_down = false;
    let joined = loop {
        tokio::select! {
            joined = &mut task => break joined,
            _ = heartbeat.tick(), if !lost => {
                match queue.store().heartbeat(&lease, lease_time).await {
                    Ok(true) => cancel.cancel(),
                    Ok(false) => {}
                    Err(JobStoreError::LeaseLost(_)) => {
                        tracing::warn!(job = %lease.job_id, "lease lost; stopping the handler");
                        lost = true;
                        cancel.cancel();
                    }
                    Err(e) => tracing::warn!(job = %lease.job_id, error = %e, "heartbeat failed"),
                }
            }
            // At most one progress write per tick, however often the handler reports: the
            // writer connection is shared with uploads.
            _ = progress_tick.tick(), if !lost => {
                if progress_rx.has_changed().unwrap_or(false) {
                    let latest = progress_rx.borrow_and_update().clone();
                    write_progress(queue, &lease, latest, &mut lost).await;
                }
            }
            _ = shutdown.cancelled(), if !shutting_down => {
                shutting_down = true;
                cancel.cancel();
            }
        }
    };
    if lost {
        return;
    }
    if progress_rx.has_changed().unwrap_or(false) {
        let latest = progress_rx.borrow_and_update().clone();
        write_progress(queue, &lease, latest, &mut lost).await;
    }
    let result = joined.unwrap_or_else(|e| Err(JobError::Retry(format!("handler panicked: {e}"))));
    let outcome = decide(result, shutting_down, on_shutdown);
    record(queue, &lease, outcome).await;
}

/// How often a running job's latest progress report is written to its row.
const PROGRESS_WRITE_PERIOD: Duration = Duration::from_millis(200);

fn heartbeat_period(lease: Duration) -> Duration {
    (lease / 3).max(Duration::from_millis(50))
}

#[derive(Debug)]
enum Outcome {
    Finish(Finish),
    Release,
}

/// During shutdown any error may have been caused by the shutdown itself, so the job goes
/// back to the queue (or, for an inline child, is cancelled) instead of failing.
fn decide(
    result: Result<serde_json::Value, JobError>,
    shutting_down: bool,
    on_shutdown: OnShutdown,
) -> Outcome {
    match (result, shutting_down, on_shutdown) {
        (Ok(value), _, _) => Outcome::Finish(Finish::Succeeded(value)),
        (Err(_), true, OnShutdown::Release) => Outcome::Release,
        (Err(_), true, OnShutdown::Cancel) => Outcome::Finish(Finish::Cancelled),
        (Err(JobError::Retry(msg)), false, _) => Outcome::Finish(Finish::Retry(msg)),
        (Err(JobError::Abort(msg)), false, _) => Outcome::Finish(Finish::Failed(msg)),
        (Err(JobError::Cancelled), false, _) => Outcome::Finish(Finish::Cancelled),
    }
}

async fn record(queue: &Queue, lease: &Lease, outcome: Outcome) {
    let done = match outcome {
        Outcome::Finish(how) => queue.store().finish(lease, how).await.map(Some),
        Outcome::Release => queue.store().release(lease).await.map(|()| None),
    };
    match done {
        Ok(Some(job)) => queue.publish(&job),
        Ok(None) => {
            if let Ok(job) = queue.store().get(&lease.job_id).await {
                queue.publish(&job);
            }
        }
        Err(e) => tracing::warn!(job = %lease.job_id, error = %e, "recording the outcome failed"),
    }
}

async fn write_progress(queue: &Queue, lease: &Lease, latest: Option<Progress>, lost: &mut bool) {
    let Some(p) = latest else { return };
    let written = queue
        .store()
        .set_progress(lease, p.fraction, p.stage.as_deref(), p.message.as_deref())
        .await;
    match written {
        Ok(()) => {
            if let Ok(job) = queue.store().get(&lease.job_id).await {
                queue.publish(&job);
            }
        }
        Err(JobStoreError::LeaseLost(_)) => *lost = true,
        Err(e) => tracing::warn!(job = %lease.job_id, error = %e, "progress update failed"),
    }
}

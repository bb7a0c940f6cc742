//! SQL for the persistent job queue: the `jobs` table of `migrations/sqlite/0001_jobs.sql`
//! (and of `migrations/postgres/0001_schema.sql`).
//!
//! Every stage of the method (preprocessing, embedding training, clustering, labelling,
//! segmentation training, mapping) runs as a job. Workers in any process claim a job with a
//! lease that they renew by heartbeat; a lease that runs out (its worker died) lets another
//! worker reclaim the job. Every statement that changes a claimed job is guarded by its
//! [`Lease`] (id, owner and attempt), so a worker that lost its lease can no longer touch it.
//! Times are integer milliseconds since the Unix epoch.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sqlx::any::AnyRow;
use sqlx::{Any, Row, Transaction};

use super::db::{Backend, Db, StoreError};

/// The states of a job; `succeeded`, `failed` and `cancelled` are final.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        Self::Queued,
        Self::Running,
        Self::Succeeded,
        Self::Failed,
        Self::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|status| status.as_str() == s)
    }

    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

impl std::fmt::Display for JobStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum JobStoreError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("job {0} not found")]
    NotFound(String),
    /// The job was reclaimed by another worker, finished or released: this worker's claim
    /// on it is gone.
    #[error("the lease on job {0} was lost")]
    LeaseLost(String),
    #[error("invalid pagination cursor {0:?}")]
    BadCursor(String),
    #[error("progress must be a number in [0, 1], got {0}")]
    BadProgress(f64),
    #[error("job {id}: column {column} holds invalid data: {detail}")]
    Corrupt {
        id: String,
        column: &'static str,
        detail: String,
    },
}

impl From<sqlx::Error> for JobStoreError {
    fn from(e: sqlx::Error) -> Self {
        Self::Store(StoreError::Sqlx(e))
    }
}

/// One row of the `jobs` table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobRecord {
    pub id: String,
    pub kind: String,
    pub payload: serde_json::Value,
    pub dataset_id: Option<String>,
    pub status: JobStatus,
    pub priority: i64,
    pub run_at_ms: i64,
    pub attempt: i64,
    pub max_attempts: i64,
    pub lease_owner: Option<String>,
    pub lease_expires_at_ms: Option<i64>,
    pub heartbeat_at_ms: Option<i64>,
    pub progress: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub cancel_requested: bool,
    pub last_error: Option<String>,
    pub result: Option<serde_json::Value>,
    pub parent_id: Option<String>,
    pub created_at_ms: i64,
    pub started_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    pub updated_at_ms: i64,
}

impl JobRecord {
    /// The claim a worker holds on this job, when it is running.
    pub fn lease(&self) -> Option<Lease> {
        match (&self.status, &self.lease_owner) {
            (JobStatus::Running, Some(owner)) => Some(Lease {
                job_id: self.id.clone(),
                owner: owner.clone(),
                attempt: self.attempt,
            }),
            _ => None,
        }
    }

    fn from_row(row: &AnyRow) -> Result<Self, JobStoreError> {
        let id: String = row.try_get("id")?;
        let status_text: String = row.try_get("status")?;
        let status = JobStatus::parse(&status_text).ok_or_else(|| JobStoreError::Corrupt {
            id: id.clone(),
            column: "status",
            detail: status_text.clone(),
        })?;
        let payload_text: String = row.try_get("payload")?;
        let payload = parse_json(&id, "payload", &payload_text)?;
        let result = match row.try_get::<Option<String>, _>("result")? {
            Some(text) => Some(parse_json(&id, "result", &text)?),
            None => None,
        };
        Ok(Self {
            kind: row.try_get("kind")?,
            payload,
            dataset_id: row.try_get("dataset_id")?,
            status,
            priority: row.try_get("priority")?,
            run_at_ms: row.try_get("run_at")?,
            attempt: row.try_get("attempt")?,
            max_attempts: row.try_get("max_attempts")?,
            lease_owner: row.try_get("lease_owner")?,
            lease_expires_at_ms: row.try_get("lease_expires_at")?,
            heartbeat_at_ms: row.try_get("heartbeat_at")?,
            progress: row.try_get("progress")?,
            stage: row.try_get("stage")?,
            message: row.try_get("message")?,
            cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            last_error: row.try_get("last_error")?,
            result,
            parent_id: row.try_get("parent_id")?,
            created_at_ms: row.try_get("created_at")?,
            started_at_ms: row.try_get("started_at")?,
            finished_at_ms: row.try_get("finished_at")?,
            updated_at_ms: row.try_get("updated_at")?,
            id,
        })
    }
}

fn parse_json(
    id: &str,
    column: &'static str,
    text: &str,
) -> Result<serde_json::Value, JobStoreError> {
    serde_json::from_str(text).map_err(|e| JobStoreError::Corrupt {
        id: id.to_string(),
        column,
        detail: e.to_string(),
    })
}

/// A worker's claim on a running job. The attempt number tells one claim from a later one
/// by the same owner.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    pub job_id: String,
    pub owner: String,
    pub attempt: i64,
}

/// A job to enqueue. The kind is checked against the registry by `jobs::Queue`, not here.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub kind: String,
    pub payload: serde_json::Value,
    pub dataset_id: Option<String>,
    pub parent_id: Option<String>,
    pub priority: i64,
    /// `None`: the kind's default (filled in by `jobs::Queue`), else 3.
    pub max_attempts: Option<i64>,
    /// Not before this long from now.
    pub delay: Duration,
}

impl NewJob {
    pub fn new(kind: impl Into<String>, payload: serde_json::Value) -> Self {
        Self {
            kind: kind.into(),
            payload,
            dataset_id: None,
            parent_id: None,
            priority: 0,
            max_attempts: None,
            delay: Duration::ZERO,
        }
    }
}

/// How a claimed job ended.
#[derive(Debug, Clone)]
pub enum Finish {
    Succeeded(serde_json::Value),
    /// Failed for good (the handler aborted).
    Failed(String),
    /// Failed but may succeed later: queued again with backoff until `max_attempts`.
    Retry(String),
    Cancelled,
}

/// Which job kinds a worker claims: every kind, or only some (a GPU host taking the training
/// kinds, say). A list is never empty: [`KindFilter::only`] makes an empty one [`KindFilter::Any`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum KindFilter {
    #[default]
    Any,
    Only(Vec<String>),
}

impl KindFilter {
    /// Only `kinds`; every kind when there are none.
    pub fn only(kinds: Vec<String>) -> Self {
        match kinds.is_empty() {
            true => Self::Any,
            false => Self::Only(kinds),
        }
    }

    pub fn takes(&self, kind: &str) -> bool {
        match self {
            Self::Any => true,
            Self::Only(kinds) => kinds.iter().any(|k| k == kind),
        }
    }

    /// The kinds as the JSON array `claim` binds (SQLite's `json_each`), `None` for any.
    fn as_json(&self) -> Option<String> {
        match self {
            Self::Any => None,
            Self::Only(kinds) => serde_json::to_string(kinds).ok(),
        }
    }
}

/// Filters and page of `list`; `None` filters match everything.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub status: Option<JobStatus>,
    pub kind: Option<String>,
    pub dataset_id: Option<String>,
    pub parent_id: Option<String>,
}

#[derive(Debug, Clone)]
pub struct JobPage {
    pub jobs: Vec<JobRecord>,
    /// Pass as `after` to get the next page; `None` on the last page.
    pub next: Option<String>,
}

/// What `request_cancel` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CancelOutcome {
    /// It was queued and is now cancelled.
    Cancelled,
    /// It is running; its handler is told through its cancellation token.
    Requested,
    /// It had already finished in this state; nothing changed.
    AlreadyFinal(JobStatus),
}

pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

fn ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

/// The share of a retry's delay that jitter may take off: jobs that failed together (a
/// store or a device down for a while) come back spread over the last quarter of their
/// backoff instead of all in one millisecond.
pub const BACKOFF_JITTER: f64 = 0.25;

/// The PostgreSQL notification channel on which new and released jobs wake idle workers.
pub const JOBS_CHANNEL: &str = "terrasense_jobs";

/// The claim: the due job of the highest priority (the oldest first) becomes running under a
/// new lease. A running job is due when its lease has run out, unless settling would end it
/// (cancel requested, or no attempt left): claimers that skip settling pass over those.
/// `$4` is the kinds' JSON array or NULL for any; `$tail` what follows the subselect's LIMIT.
macro_rules! claim_sql {
    ($kinds:literal, $tail:literal) => {
        concat!(
            "UPDATE jobs SET status = 'running', attempt = attempt + 1, lease_owner = $1,
                 lease_expires_at = $3, heartbeat_at = $2, started_at = $2, updated_at = $2
             WHERE id = (
                 SELECT id FROM jobs
                 WHERE ((status = 'queued' AND run_at <= $2)
                        OR (status = 'running' AND lease_expires_at < $2
                            AND cancel_requested = 0 AND attempt < max_attempts))
                   AND ($4 IS NULL OR kind IN (SELECT value FROM ",
            $kinds,
            "))
                 ORDER BY priority DESC, run_at, created_at, rowid
                 LIMIT 1",
            $tail,
            ")
             RETURNING *"
        )
    };
}

/// The attempts of the job `$1` if `$2` holds its lease for attempt `$3`.
const LEASED_ATTEMPTS: &str = "SELECT max_attempts FROM jobs \
     WHERE id = $1 AND lease_owner = $2 AND attempt = $3 AND status = 'running'";
const LEASED_ATTEMPTS_LOCKED: &str = "SELECT max_attempts FROM jobs \
     WHERE id = $1 AND lease_owner = $2 AND attempt = $3 AND status = 'running' FOR UPDATE";

const CLAIM_SQLITE: &str = claim_sql!("json_each($4)", "");
const CLAIM_POSTGRES: &str = claim_sql!(
    "json_array_elements_text($4::json)",
    " FOR UPDATE SKIP LOCKED"
);

/// The delay before retry number `attempt` + 1: `base · 2^attempt` less up to
/// [`BACKOFF_JITTER`] of it, `u` in [0, 1) drawing how much; capped so it cannot overflow.
pub fn backoff_ms(base: Duration, attempt: i64, u: f64) -> i64 {
    let exponent = attempt.clamp(0, 30) as u32;
    let full = ms(base).saturating_mul(1i64 << exponent);
    let jitter = (full as f64 * BACKOFF_JITTER * u.clamp(0.0, 1.0)) as i64;
    full - jitter
}

/// The queue's SQL over the shared database.
#[derive(Debug, Clone)]
pub struct JobStore {
    db: Db,
    /// Retry delay base: a retried job waits `base · 2^attempt`.
    backoff_base: Duration,
}

impl JobStore {
    pub fn new(db: Db, backoff_base: Duration) -> Self {
        Self { db, backoff_base }
    }

    pub fn db(&self) -> &Db {
        &self.db
    }

    pub async fn enqueue(&self, job: &NewJob) -> Result<JobRecord, JobStoreError> {
        let record = self.insert(job, None).await?;
        self.notify_workers().await?;
        Ok(record)
    }

    /// Wakes the idle workers of every process listening on PostgreSQL (`NOTIFY` on
    /// [`JOBS_CHANNEL`]); on SQLite other processes find new jobs by polling.
    async fn notify_workers(&self) -> Result<(), JobStoreError> {
        if self.db.backend() == Backend::Postgres {
            sqlx::query("SELECT pg_notify($1, '')")
                .bind(JOBS_CHANNEL)
                .execute(&self.db.writer)
                .await?;
        }
        Ok(())
    }

    /// When the next job falls due by the clock alone (a retry's or a delayed job's
    /// `run_at`, a running job's lease running out): what an idle worker woken by
    /// notifications still has to wait for. `None` when nothing is queued or running.
    pub async fn next_due_ms(&self) -> Result<Option<i64>, JobStoreError> {
        let (due,): (Option<i64>,) = sqlx::query_as(
            "SELECT MIN(t) FROM (SELECT MIN(run_at) AS t FROM jobs WHERE status = 'queued' \
             UNION ALL SELECT MIN(lease_expires_at) FROM jobs WHERE status = 'running') AS due",
        )
        .fetch_one(&self.db.reader)
        .await?;
        Ok(due)
    }

    /// Inserts a job already claimed by `owner`: a parent running a stage inline creates its
    /// child this way, so no other worker can take it between insert and claim.
    pub async fn enqueue_claimed(
        &self,
        job: &NewJob,
        owner: &str,
        lease: Duration,
    ) -> Result<JobRecord, JobStoreError> {
        self.insert(job, Some((owner, lease))).await
    }

    async fn insert(
        &self,
        job: &NewJob,
        claimed_by: Option<(&str, Duration)>,
    ) -> Result<JobRecord, JobStoreError> {
        let now = now_ms();
        let id = uuid::Uuid::new_v4().to_string();
        let (status, attempt, owner, expires, started) = match claimed_by {
            Some((owner, lease)) => (
                JobStatus::Running,
                1,
                Some(owner.to_string()),
                Some(now + ms(lease)),
                Some(now),
            ),
            None => (JobStatus::Queued, 0, None, None, None),
        };
        let row = sqlx::query(
            "INSERT INTO jobs (id, kind, payload, dataset_id, status, priority, run_at, attempt,
                 max_attempts, lease_owner, lease_expires_at, heartbeat_at, parent_id,
                 created_at, started_at, updated_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $14)
             RETURNING *",
        )
        .bind(id)
        .bind(job.kind.clone())
        .bind(job.payload.to_string())
        .bind(job.dataset_id.clone())
        .bind(status.as_str())
        .bind(job.priority)
        .bind(now + ms(job.delay))
        .bind(attempt)
        .bind(job.max_attempts.unwrap_or(3).max(1))
        .bind(owner)
        .bind(expires)
        .bind(started)
        .bind(job.parent_id.clone())
        .bind(now)
        .bind(started)
        .fetch_one(&self.db.writer)
        .await?;
        JobRecord::from_row(&row)
    }

    pub async fn get(&self, id: &str) -> Result<JobRecord, JobStoreError> {
        let row = sqlx::query("SELECT * FROM jobs WHERE id = $1")
            .bind(id.to_string())
            .fetch_optional(&self.db.reader)
            .await?
            .ok_or_else(|| JobStoreError::NotFound(id.to_string()))?;
        JobRecord::from_row(&row)
    }

    /// Newest first, keyset-paginated on (created_at, id); `after` is a previous page's `next`.
    pub async fn list(
        &self,
        filter: &JobFilter,
        after: Option<&str>,
        limit: u32,
    ) -> Result<JobPage, JobStoreError> {
        let limit = limit.clamp(1, 500);
        let (after_created, after_id) = match after {
            Some(cursor) => {
                let (created, id) = parse_cursor(cursor)?;
                (Some(created), Some(id))
            }
            None => (None, None),
        };
        let rows = sqlx::query(
            "SELECT * FROM jobs
             WHERE ($1 IS NULL OR status = $1) AND ($2 IS NULL OR kind = $2)
               AND ($3 IS NULL OR dataset_id = $3) AND ($4 IS NULL OR parent_id = $4)
               AND ($5 IS NULL OR created_at < $5 OR (created_at = $5 AND id < $6))
             ORDER BY created_at DESC, id DESC
             LIMIT $7",
        )
        .bind(filter.status.map(JobStatus::as_str))
        .bind(filter.kind.clone())
        .bind(filter.dataset_id.clone())
        .bind(filter.parent_id.clone())
        .bind(after_created)
        .bind(after_id)
        .bind(i64::from(limit) + 1)
        .fetch_all(&self.db.reader)
        .await?;
        let mut jobs = rows
            .iter()
            .map(JobRecord::from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let next = if jobs.len() > limit as usize {
            jobs.truncate(limit as usize);
            jobs.last()
                .map(|last| format!("{}_{}", last.created_at_ms, last.id))
        } else {
            None
        };
        Ok(JobPage { jobs, next })
    }

    /// A queued job is cancelled at once; a running one gets `cancel_requested`, which its
    /// worker sees at the next heartbeat.
    pub async fn request_cancel(&self, id: &str) -> Result<CancelOutcome, JobStoreError> {
        let now = now_ms();
        let mut tx = self.db.begin_write().await?;
        let status = status_in(&mut tx, id).await?;
        let outcome = match status {
            JobStatus::Queued => {
                sqlx::query(
                    "UPDATE jobs SET status = 'cancelled', cancel_requested = 1,
                         finished_at = $2, updated_at = $2
                     WHERE id = $1",
                )
                .bind(id.to_string())
                .bind(now)
                .execute(&mut *tx)
                .await?;
                CancelOutcome::Cancelled
            }
            JobStatus::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = $2 WHERE id = $1")
                    .bind(id.to_string())
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                CancelOutcome::Requested
            }
            other => CancelOutcome::AlreadyFinal(other),
        };
        tx.commit().await?;
        Ok(outcome)
    }

    /// Claims the next due job for `owner`: the highest priority, then the earliest `run_at`,
    /// then the oldest (insertion order breaks ties within a millisecond); a running job whose lease expired counts as due. Expired jobs out of
    /// attempts are failed, and expired jobs whose cancel was requested are cancelled, first.
    pub async fn claim(
        &self,
        owner: &str,
        lease: Duration,
    ) -> Result<Option<JobRecord>, JobStoreError> {
        self.claim_kinds(owner, lease, &KindFilter::Any).await
    }

    /// [`JobStore::claim`] among the jobs of the kinds `kinds` takes. On PostgreSQL concurrent
    /// claimers skip each other's locked rows (`FOR UPDATE SKIP LOCKED`) instead of queueing on
    /// the writers' lock; a claimer that reclaims a job whose children it must supersede takes
    /// that lock, and should a writer hold it while waiting for the same job's row, the
    /// server's deadlock detection fails one of the two (the worker's loop claims again).
    pub async fn claim_kinds(
        &self,
        owner: &str,
        lease: Duration,
        kinds: &KindFilter,
    ) -> Result<Option<JobRecord>, JobStoreError> {
        let now = now_ms();
        let mut tx = self.db.begin_row_locking().await?;
        // Settling is housekeeping any claimer may do; on PostgreSQL the one that finds the
        // writers' lock free does it, the others claim without waiting (the claim passes
        // over the jobs that settling would end).
        if self.db.try_lock_writers(&mut tx).await? {
            settle_expired(&mut tx, now).await?;
        }
        let claim = match self.db.backend() {
            Backend::Sqlite => CLAIM_SQLITE,
            Backend::Postgres => CLAIM_POSTGRES,
        };
        let row = sqlx::query(claim)
            .bind(owner.to_string())
            .bind(now)
            .bind(now + ms(lease))
            .bind(kinds.as_json())
            .fetch_optional(&mut *tx)
            .await?;
        let job = row.as_ref().map(JobRecord::from_row).transpose()?;
        if let Some(job) = job.as_ref().filter(|j| j.attempt > 1) {
            // A child of a previous attempt may be written by any writer: take their lock.
            self.db.lock_writers(&mut tx).await?;
            supersede_children(&mut tx, &job.id, now).await?;
        }
        tx.commit().await?;
        Ok(job)
    }

    /// Extends the lease; returns whether a cancel was requested.
    pub async fn heartbeat(&self, lease: &Lease, extend: Duration) -> Result<bool, JobStoreError> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET lease_expires_at = $4, heartbeat_at = $5, updated_at = $5
             WHERE id = $1 AND lease_owner = $2 AND attempt = $3 AND status = 'running'
             RETURNING cancel_requested",
        )
        .bind(lease.job_id.clone())
        .bind(lease.owner.clone())
        .bind(lease.attempt)
        .bind(now + ms(extend))
        .bind(now)
        .fetch_optional(&self.db.writer)
        .await?
        .ok_or_else(|| JobStoreError::LeaseLost(lease.job_id.clone()))?;
        Ok(row.try_get::<i64, _>("cancel_requested")? != 0)
    }

    pub async fn set_progress(
        &self,
        lease: &Lease,
        progress: f64,
        stage: Option<&str>,
        message: Option<&str>,
    ) -> Result<(), JobStoreError> {
        if !(0.0..=1.0).contains(&progress) {
            return Err(JobStoreError::BadProgress(progress));
        }
        let done = sqlx::query(
            "UPDATE jobs SET progress = $4, stage = $5, message = $6, updated_at = $7
             WHERE id = $1 AND lease_owner = $2 AND attempt = $3 AND status = 'running'",
        )
        .bind(lease.job_id.clone())
        .bind(lease.owner.clone())
        .bind(lease.attempt)
        .bind(progress)
        .bind(stage.map(str::to_string))
        .bind(message.map(str::to_string))
        .bind(now_ms())
        .execute(&self.db.writer)
        .await?;
        lease_held(done.rows_affected(), lease)
    }

    /// Ends a claimed job; returns the row as it now stands.
    pub async fn finish(&self, lease: &Lease, how: Finish) -> Result<JobRecord, JobStoreError> {
        let now = now_ms();
        // Only the job's own row is read and written: its row lock is enough (PostgreSQL
        // finishes of different jobs then run side by side).
        let mut tx = self.db.begin_row_locking().await?;
        let leased = match self.db.backend() {
            Backend::Sqlite => LEASED_ATTEMPTS,
            Backend::Postgres => LEASED_ATTEMPTS_LOCKED,
        };
        let max_attempts: i64 = sqlx::query_scalar(leased)
            .bind(lease.job_id.clone())
            .bind(lease.owner.clone())
            .bind(lease.attempt)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| JobStoreError::LeaseLost(lease.job_id.clone()))?;
        let id = lease.job_id.clone();
        let query = match how {
            Finish::Succeeded(result) => sqlx::query(
                "UPDATE jobs SET status = 'succeeded', progress = 1, result = $3,
                     lease_owner = NULL, lease_expires_at = NULL, finished_at = $1,
                     updated_at = $1
                 WHERE id = $2 RETURNING *",
            )
            .bind(now)
            .bind(id)
            .bind(result.to_string()),
            Finish::Retry(error) if lease.attempt < max_attempts => sqlx::query(
                "UPDATE jobs SET status = 'queued', run_at = $1 + $4, last_error = $3,
                     lease_owner = NULL, lease_expires_at = NULL, updated_at = $1
                 WHERE id = $2 RETURNING *",
            )
            .bind(now)
            .bind(id)
            .bind(error)
            .bind(backoff_ms(
                self.backoff_base,
                lease.attempt,
                rand::random::<f64>(),
            )),
            Finish::Retry(error) | Finish::Failed(error) => sqlx::query(
                "UPDATE jobs SET status = 'failed', last_error = $3, lease_owner = NULL,
                     lease_expires_at = NULL, finished_at = $1, updated_at = $1
                 WHERE id = $2 RETURNING *",
            )
            .bind(now)
            .bind(id)
            .bind(error),
            Finish::Cancelled => sqlx::query(
                "UPDATE jobs SET status = 'cancelled', lease_owner = NULL,
                     lease_expires_at = NULL, finished_at = $1, updated_at = $1
                 WHERE id = $2 RETURNING *",
            )
            .bind(now)
            .bind(id),
        };
        let row = query.fetch_one(&mut *tx).await?;
        tx.commit().await?;
        JobRecord::from_row(&row)
    }

    /// Hands a running job back to the queue without counting the attempt (graceful
    /// shutdown).
    pub async fn release(&self, lease: &Lease) -> Result<(), JobStoreError> {
        let now = now_ms();
        let done = sqlx::query(
            "UPDATE jobs SET status = 'queued', attempt = attempt - 1, lease_owner = NULL,
                 lease_expires_at = NULL, run_at = $4, updated_at = $4
             WHERE id = $1 AND lease_owner = $2 AND attempt = $3 AND status = 'running'",
        )
        .bind(lease.job_id.clone())
        .bind(lease.owner.clone())
        .bind(lease.attempt)
        .bind(now)
        .execute(&self.db.writer)
        .await?;
        lease_held(done.rows_affected(), lease)?;
        self.notify_workers().await
    }

    /// The number of jobs in each state (every state present, zeros included).
    pub async fn counts_by_status(&self) -> Result<Vec<(JobStatus, i64)>, JobStoreError> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
            .fetch_all(&self.db.reader)
            .await?;
        let mut counts: Vec<(JobStatus, i64)> = JobStatus::ALL.map(|s| (s, 0)).to_vec();
        for row in rows {
            let status: String = row.try_get("status")?;
            let n: i64 = row.try_get("n")?;
            if let Some(slot) = counts.iter_mut().find(|(s, _)| s.as_str() == status) {
                slot.1 = n;
            }
        }
        Ok(counts)
    }

    /// Jobs per (kind, status) pair the queue holds; pairs with no job are absent.
    pub async fn counts_by_kind_and_status(
        &self,
    ) -> Result<Vec<(String, JobStatus, i64)>, JobStoreError> {
        let rows = sqlx::query(
            "SELECT kind, status, COUNT(*) AS n FROM jobs GROUP BY kind, status ORDER BY kind, status",
        )
        .fetch_all(&self.db.reader)
        .await?;
        let mut counts = Vec::with_capacity(rows.len());
        for row in rows {
            let kind: String = row.try_get("kind")?;
            let text: String = row.try_get("status")?;
            let status = JobStatus::parse(&text).ok_or_else(|| JobStoreError::Corrupt {
                id: format!("kind {kind}"),
                column: "status",
                detail: format!("unknown status {text:?}"),
            })?;
            counts.push((kind, status, row.try_get("n")?));
        }
        Ok(counts)
    }
}

async fn status_in(
    tx: &mut Transaction<'static, Any>,
    id: &str,
) -> Result<JobStatus, JobStoreError> {
    let text: String = sqlx::query_scalar("SELECT status FROM jobs WHERE id = $1")
        .bind(id.to_string())
        .fetch_optional(&mut **tx)
        .await?
        .ok_or_else(|| JobStoreError::NotFound(id.to_string()))?;
    JobStatus::parse(&text).ok_or_else(|| JobStoreError::Corrupt {
        id: id.to_string(),
        column: "status",
        detail: text,
    })
}

/// Running jobs whose worker vanished: cancelled if a cancel was asked for, failed if they
/// have used all their attempts. The rest stay running-expired and are reclaimable.
async fn settle_expired(tx: &mut Transaction<'static, Any>, now: i64) -> Result<(), JobStoreError> {
    sqlx::query(
        "UPDATE jobs SET status = 'cancelled', lease_owner = NULL, lease_expires_at = NULL,
             finished_at = $1, updated_at = $1
         WHERE status = 'running' AND lease_expires_at < $1 AND cancel_requested = 1",
    )
    .bind(now)
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "UPDATE jobs SET status = 'failed', lease_owner = NULL, lease_expires_at = NULL,
             last_error = 'the lease expired (worker lost) on the last attempt',
             finished_at = $1, updated_at = $1
         WHERE status = 'running' AND lease_expires_at < $1 AND attempt >= max_attempts",
    )
    .bind(now)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// A job claimed again (its earlier attempt's worker died) redoes its children, so the
/// unfinished children of that attempt are cancelled in the claim's own transaction: queued or
/// expired ones at once, before any worker can take them over as orphans; running ones (on a
/// live worker elsewhere) are asked to stop.
async fn supersede_children(
    tx: &mut Transaction<'static, Any>,
    parent_id: &str,
    now: i64,
) -> Result<(), JobStoreError> {
    sqlx::query(
        "UPDATE jobs SET status = 'cancelled', lease_owner = NULL, lease_expires_at = NULL,
             cancel_requested = 1,
             last_error = 'superseded: its parent job started again after its worker was lost',
             finished_at = $2, updated_at = $2
         WHERE parent_id = $1
           AND (status = 'queued' OR (status = 'running' AND lease_expires_at < $2))",
    )
    .bind(parent_id)
    .bind(now)
    .execute(&mut **tx)
    .await?;
    sqlx::query(
        "UPDATE jobs SET cancel_requested = 1, updated_at = $2
         WHERE parent_id = $1 AND status = 'running'",
    )
    .bind(parent_id)
    .bind(now)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

fn lease_held(rows_affected: u64, lease: &Lease) -> Result<(), JobStoreError> {
    if rows_affected == 1 {
        Ok(())
    } else {
        Err(JobStoreError::LeaseLost(lease.job_id.clone()))
    }
}

fn parse_cursor(cursor: &str) -> Result<(i64, String), JobStoreError> {
    let bad = || JobStoreError::BadCursor(cursor.to_string());
    let (created, id) = cursor.split_once('_').ok_or_else(bad)?;
    let created = created.parse::<i64>().map_err(|_| bad())?;
    Ok((created, id.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_per_attempt_and_saturates() {
        let base = Duration::from_millis(100);
        assert_eq!(backoff_ms(base, 1, 0.0), 200);
        assert_eq!(backoff_ms(base, 2, 0.0), 400);
        assert_eq!(backoff_ms(base, 3, 0.0), 800);
        // Jitter takes up to a quarter off, never more.
        assert_eq!(backoff_ms(base, 3, 0.5), 700);
        assert_eq!(backoff_ms(base, 3, 0.999_999), 601);
        assert_eq!(backoff_ms(base, 3, 7.0), 600);
        let huge = backoff_ms(Duration::from_secs(u64::MAX / 2), 40, 0.0);
        assert_eq!(huge, i64::MAX);
    }

    #[test]
    fn cursor_round_trips_and_rejects_garbage() {
        let (created, id) = parse_cursor("1700000000000_ab-cd").unwrap();
        assert_eq!((created, id.as_str()), (1700000000000, "ab-cd"));
        assert!(matches!(
            parse_cursor("nope"),
            Err(JobStoreError::BadCursor(_))
        ));
        assert!(matches!(
            parse_cursor("x_y"),
            Err(JobStoreError::BadCursor(_))
        ));
    }
}

//! `/v1/jobs`: enqueue a stage of the method (or the whole pipeline) on a dataset, follow it,
//! cancel it. Handlers only extract, authorise and call the queue ([`crate::jobs::Queue`]).
//!
//! Scopes: reading jobs needs `read`; creating and cancelling need `admin` (they start or stop
//! training on the shared machine). Timestamps in responses are Unix seconds (floating point),
//! as everywhere in the contract; the queue stores integer milliseconds.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::{header, Method, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use futures::Stream;
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;

use super::auth::{Admin, Authorized, Read};
use super::limits::Compute;
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::jobs::{JobEvent, Queue, QueueError};
use crate::service::AppState;
use crate::store::jobs::{CancelOutcome, JobFilter, JobRecord, JobStatus, JobStoreError, NewJob};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::POST,
        path: "/v1/jobs",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, create_job),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/jobs",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list_jobs),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/jobs/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get_job),
    },
    RouteSpec {
        method: Method::POST,
        path: "/v1/jobs/{id}/cancel",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, cancel_job),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/jobs/{id}/events",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, job_events),
    },
];

/// How often the events stream re-reads the row, for jobs run by other processes.
const EVENTS_POLL: Duration = Duration::from_millis(500);
const DEFAULT_PAGE: u32 = 50;
const MAX_PAGE: u32 = 500;

#[derive(Debug, Deserialize)]
pub struct CreateJob {
    pub kind: String,
    #[serde(default)]
    pub dataset_id: Option<String>,
    /// The stage's parameters; an object (absent or null means `{}`).
    #[serde(default)]
    pub params: Option<serde_json::Value>,
    /// Higher runs first; 0 by default.
    #[serde(default)]
    pub priority: Option<i64>,
    /// Defaults to the kind's own.
    #[serde(default)]
    pub max_attempts: Option<i64>,
}

#[derive(Debug, Serialize)]
pub struct Created {
    pub id: String,
}

/// The contract's job document (`id`, `kind`, `status`, `progress`, `error`, `result`) and
/// more: where it is, how often it ran, when, and its parent.
#[derive(Debug, Serialize)]
pub struct JobView {
    pub id: String,
    pub kind: String,
    pub status: JobStatus,
    pub progress: f64,
    /// Why it failed; `null` unless `status` is `failed`.
    pub error: Option<String>,
    pub result: Option<serde_json::Value>,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub dataset_id: Option<String>,
    pub parent_id: Option<String>,
    pub params: serde_json::Value,
    pub priority: i64,
    pub attempt: i64,
    pub max_attempts: i64,
    pub cancel_requested: bool,
    /// The error of the latest failed attempt, also while a retry is queued.
    pub last_error: Option<String>,
    pub run_at: f64,
    pub created_at: f64,
    pub started_at: Option<f64>,
    pub finished_at: Option<f64>,
    pub updated_at: f64,
}

fn seconds(ms: i64) -> f64 {
    ms as f64 / 1000.0
}

impl From<JobRecord> for JobView {
    fn from(job: JobRecord) -> Self {
        Self {
            error: match job.status {
                JobStatus::Failed => job.last_error.clone(),
                JobStatus::Queued
                | JobStatus::Running
                | JobStatus::Succeeded
                | JobStatus::Cancelled => None,
            },
            id: job.id,
            kind: job.kind,
            status: job.status,
            progress: job.progress,
            result: job.result,
            stage: job.stage,
            message: job.message,
            dataset_id: job.dataset_id,
            parent_id: job.parent_id,
            params: job.payload,
            priority: job.priority,
            attempt: job.attempt,
            max_attempts: job.max_attempts,
            cancel_requested: job.cancel_requested,
            last_error: job.last_error,
            run_at: seconds(job.run_at_ms),
            created_at: seconds(job.created_at_ms),
            started_at: job.started_at_ms.map(seconds),
            finished_at: job.finished_at_ms.map(seconds),
            updated_at: seconds(job.updated_at_ms),
        }
    }
}

#[derive(Debug, Deserialize)]
pub struct ListQuery {
    /// Also accepted as `state`.
    #[serde(alias = "state")]
    pub status: Option<JobStatus>,
    pub kind: Option<String>,
    pub dataset_id: Option<String>,
    pub parent_id: Option<String>,
    /// Page size, 1 to 500 (default 50).
    pub limit: Option<u32>,
    /// The `next` of the previous page.
    pub after: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct JobList {
    pub jobs: Vec<JobView>,
    /// Pass as `after` for the next page; `null` on the last one.
    pub next: Option<String>,
}

fn queue_error(e: QueueError) -> ApiError {
    match e {
        QueueError::UnknownKind { kind, known } => ApiError::unprocessable(
            "unknown-job-kind",
            format!("unknown job kind {kind:?}; this service knows {known:?}"),
            Location::field("kind"),
        ),
        QueueError::Store(e) => store_error(e),
    }
}

fn store_error(e: JobStoreError) -> ApiError {
    match e {
        JobStoreError::NotFound(id) => ApiError::NotFound { kind: "job", id },
        JobStoreError::BadCursor(cursor) => ApiError::BadRequest {
            slug: "invalid-query",
            detail: format!("invalid pagination cursor {cursor:?}"),
            location: Location::field("after"),
        },
        JobStoreError::Store(e) => e.into(),
        JobStoreError::LeaseLost(_) => ApiError::internal("jobs-lease", e),
        JobStoreError::BadProgress(_) => ApiError::internal("jobs-progress", e),
        JobStoreError::Corrupt { .. } => ApiError::internal("jobs-corrupt", e),
    }
}

fn validate(body: CreateJob) -> Result<NewJob, ApiError> {
    let params = match body.params {
        None | Some(serde_json::Value::Null) => serde_json::json!({}),
        Some(p @ serde_json::Value::Object(_)) => p,
        Some(_) => {
            return Err(ApiError::unprocessable(
                "invalid-job-params",
                "`params` must be a JSON object",
                Location::field("params"),
            ))
        }
    };
    if let Some(n) = body.max_attempts {
        if !(1..=100).contains(&n) {
            return Err(ApiError::unprocessable(
                "invalid-job-params",
                format!("`max_attempts` must be in 1..=100, got {n}"),
                Location::field("max_attempts"),
            ));
        }
    }
    let mut job = NewJob::new(body.kind, params);
    job.dataset_id = body.dataset_id;
    job.priority = body.priority.unwrap_or(0);
    job.max_attempts = body.max_attempts;
    Ok(job)
}

async fn create_job(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    AppJson(body): AppJson<CreateJob>,
) -> Result<Response, ApiError> {
    let job = validate(body)?;
    if let Some(dataset_id) = &job.dataset_id {
        if crate::store::datasets::get(&state.db, dataset_id)
            .await?
            .is_none()
        {
            return Err(ApiError::unprocessable(
                "unknown-dataset",
                format!("no dataset with id {dataset_id:?}"),
                Location::field("dataset_id"),
            ));
        }
    }
    let record = state.queue.enqueue(job).await.map_err(queue_error)?;
    let location = format!("/v1/jobs/{}", record.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        AppJson(Created { id: record.id }),
    )
        .into_response())
}

async fn list_jobs(
    _: Authorized<Read>,
    State(state): State<AppState>,
    AppQuery(query): AppQuery<ListQuery>,
) -> Result<AppJson<JobList>, ApiError> {
    let filter = JobFilter {
        status: query.status,
        kind: query.kind,
        dataset_id: query.dataset_id,
        parent_id: query.parent_id,
    };
    let limit = query.limit.unwrap_or(DEFAULT_PAGE);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(ApiError::BadRequest {
            slug: "invalid-query",
            detail: format!("`limit` must be in 1..={MAX_PAGE}, got {limit}"),
            location: Location::field("limit"),
        });
    }
    let page = state
        .queue
        .store()
        .list(&filter, query.after.as_deref(), limit)
        .await
        .map_err(store_error)?;
    Ok(AppJson(JobList {
        jobs: page.jobs.into_iter().map(JobView::from).collect(),
        next: page.next,
    }))
}

async fn get_job(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<JobView>, ApiError> {
    let job = state.queue.get(&id).await.map_err(queue_error)?;
    Ok(AppJson(job.into()))
}

/// 200 with the job once cancelled (it was queued); 202 while a running job is asked to stop;
/// 409 when it had already finished.
async fn cancel_job(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let outcome = state.queue.cancel(&id).await.map_err(queue_error)?;
    let status = match outcome {
        CancelOutcome::Cancelled => StatusCode::OK,
        CancelOutcome::Requested => StatusCode::ACCEPTED,
        CancelOutcome::AlreadyFinal(status) => {
            return Err(ApiError::Conflict {
                slug: "job-finished",
                detail: format!("job {id} has already finished ({status})"),
            })
        }
    };
    let job = state.queue.get(&id).await.map_err(queue_error)?;
    Ok((status, AppJson(JobView::from(job))).into_response())
}

/// Server-Sent Events, `event: job` with the job's state and progress each time either
/// changes; the stream ends after the final state. Changes made in this process arrive at
/// once; those of other processes' workers within [`EVENTS_POLL`].
async fn job_events(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    // Subscribe before the first read, so that no change falls between the two.
    let events = state.queue.subscribe();
    let job = state.queue.get(&id).await.map_err(queue_error)?;
    let watch = JobWatch {
        queue: state.queue.clone(),
        id,
        events,
        pending: Some(JobEvent::of(&job)),
        last: None,
        done: false,
        poll: poll_interval(),
    };
    let stream = futures::stream::unfold(watch, |mut watch| async move {
        let event = watch.next_change().await?;
        let sse = Event::default()
            .event("job")
            .json_data(&event)
            .unwrap_or_else(|_| Event::default().event("job"));
        Some((Ok(sse), watch))
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

struct JobWatch {
    queue: Queue,
    id: String,
    events: broadcast::Receiver<JobEvent>,
    pending: Option<JobEvent>,
    last: Option<JobEvent>,
    done: bool,
    /// Re-reads the row even while other jobs' events keep arriving.
    poll: tokio::time::Interval,
}

fn poll_interval() -> tokio::time::Interval {
    let mut poll = tokio::time::interval_at(tokio::time::Instant::now() + EVENTS_POLL, EVENTS_POLL);
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    poll
}

impl JobWatch {
    /// The next snapshot that differs from the last one sent; `None` once the final state
    /// was sent (or the job vanished).
    async fn next_change(&mut self) -> Option<JobEvent> {
        if self.done {
            return None;
        }
        loop {
            let snapshot = match self.pending.take() {
                Some(event) => event,
                None => self.wait().await?,
            };
            if self.last.as_ref() != Some(&snapshot) {
                self.done = snapshot.status.is_final();
                self.last = Some(snapshot.clone());
                return Some(snapshot);
            }
        }
    }

    async fn wait(&mut self) -> Option<JobEvent> {
        loop {
            tokio::select! {
                received = self.events.recv() => match received {
                    Ok(event) if event.id == self.id => return Some(event),
                    Ok(_) => continue,
                    // Missed some: the row has the latest state.
                    Err(broadcast::error::RecvError::Lagged(_)) => return self.read().await,
                    Err(broadcast::error::RecvError::Closed) => {
                        self.poll.tick().await;
                        return self.read().await;
                    }
                },
                _ = self.poll.tick() => return self.read().await,
            }
        }
    }

    async fn read(&self) -> Option<JobEvent> {
        match self.queue.get(&self.id).await {
            Ok(job) => Some(JobEvent::of(&job)),
            Err(e) => {
                tracing::warn!(job = %self.id, error = %e, "job events: reading the job failed");
                None
            }
        }
    }
}

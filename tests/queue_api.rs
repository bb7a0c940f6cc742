//! The jobs endpoints against the real server on an ephemeral port with a real SQLite file:
//! create, read, list, cancel, events (SSE), the problem documents, scopes, and that
//! `GET /v1/jobs/{id}` stays fast while CPU-bound jobs run in the same process.
//!
//! The server registers only this build's kinds (`noop`); jobs of test kinds are enqueued
//! and run by a second `Queue` and `WorkerPool` of the test over the same database and in
//! the same runtime as the server, which is what responsiveness depends on.

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::{json, Value};
use terrasense::device::DeviceChoice;
use terrasense::jobs::{JobContext, JobError, JobRegistry, Queue, QueueConfig, WorkerPool};
use terrasense::service::{AppState, AuthMode, BoundService, ServeConfig};
use terrasense::store::jobs::{JobStatus, NewJob};
use terrasense::store::tokens::{create_token, Scope};
use tokio_util::sync::CancellationToken;

struct Server {
    _tmp: tempfile::TempDir,
    base: String,
    state: AppState,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<Result<(), terrasense::service::ServiceError>>>,
    http: reqwest::Client,
}

impl Server {
    async fn start(workers: usize, auth: AuthMode) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let mut config = ServeConfig::new(tmp.path(), "127.0.0.1:0".parse().unwrap());
        config.workers = workers;
        config.auth = auth;
        config.device = DeviceChoice::Cpu;
        let service = BoundService::bind(config).await.unwrap();
        let base = format!("http://{}", service.local_addr().unwrap());
        let state = service.state().clone();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(service.run(async move {
            let _ = stopped.await;
        }));
        Self {
            _tmp: tmp,
            base,
            state,
            stop: Some(stop),
            handle: Some(handle),
            http: reqwest::Client::new(),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    async fn post(&self, path: &str, body: Value) -> (StatusCode, Value) {
        let r = self
            .http
            .post(self.url(path))
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = r.status();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn get(&self, path: &str) -> (StatusCode, Value) {
        let r = self.http.get(self.url(path)).send().await.unwrap();
        let status = r.status();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn wait_status(&self, id: &str, want: &str) -> Value {
        let start = Instant::now();
        loop {
            let (status, job) = self.get(&format!("/v1/jobs/{id}")).await;
            assert_eq!(status, StatusCode::OK);
            if job["status"] == want {
                return job;
            }
            assert!(start.elapsed() < Duration::from_secs(10), "{job}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(handle) = self.handle.take() {
            handle.await.unwrap().unwrap();
        }
    }
}

fn test_queue(state: &AppState) -> Queue {
    let mut registry = JobRegistry::new();
    registry.register("spin", |ctx: &JobContext| {
        let end = Instant::now() + Duration::from_millis(1500);
        let mut x = 1u64;
        while Instant::now() < end {
            for _ in 0..10_000 {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
            }
            ctx.checkpoint()?;
        }
        Ok(json!(x % 7))
    });
    registry.register("steps", |ctx: &JobContext| {
        for step in 1..=1000 {
            ctx.checkpoint()?;
            ctx.progress(
                f64::from(step) / 1000.0,
                "stepping",
                &format!("step {step}"),
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Err(JobError::Abort("ran out of steps".into()))
    });
    let config = QueueConfig {
        lease: Duration::from_secs(1),
        backoff_base: Duration::from_millis(50),
        poll_interval: Duration::from_millis(50),
    };
    Queue::new(state.db.clone(), registry, config)
}

fn assert_problem(body: &Value, status: u16, slug: &str) {
    assert_eq!(body["status"], status, "{body}");
    assert_eq!(
        body["type"],
        format!("urn:terrasense:problem:{slug}"),
        "{body}"
    );
    assert!(
        body["title"].is_string() && body["detail"].is_string(),
        "{body}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_is_created_run_by_the_in_process_worker_and_read_in_the_contract_shape() {
    let server = Server::start(1, AuthMode::Off).await;
    let r = server
        .http
        .post(server.url("/v1/jobs"))
        .json(&json!({ "kind": "noop", "params": { "x": 1 } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let created: Value = r.json().await.unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(location, format!("/v1/jobs/{id}"));

    let job = server.wait_status(&id, "succeeded").await;
    for field in ["id", "kind", "status", "progress", "error", "result"] {
        assert!(job.get(field).is_some(), "missing {field}: {job}");
    }
    assert_eq!(job["kind"], "noop");
    assert_eq!(job["progress"], 1.0);
    assert_eq!(job["error"], Value::Null);
    assert_eq!(job["result"], json!({ "params": { "x": 1 } }));
    assert_eq!(job["attempt"], 1);
    assert!(job["finished_at"].as_f64().unwrap() >= job["created_at"].as_f64().unwrap());

    // Cancelling a finished job is a conflict.
    let (status, body) = server
        .post(&format!("/v1/jobs/{id}/cancel"), json!({}))
        .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert_problem(&body, 409, "job-finished");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_job_requests_get_problem_documents() {
    let server = Server::start(0, AuthMode::Off).await;
    let (status, body) = server.post("/v1/jobs", json!({ "kind": "nope" })).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_problem(&body, 422, "unknown-job-kind");
    assert_eq!(body["field"], "kind");

    let (status, body) = server
        .post(
            "/v1/jobs",
            json!({ "kind": "noop", "dataset_id": "no-such-dataset" }),
        )
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_problem(&body, 422, "unknown-dataset");
    assert_eq!(body["field"], "dataset_id");

    let (status, body) = server
        .post("/v1/jobs", json!({ "kind": "noop", "params": [1, 2] }))
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(body["field"], "params");

    let (status, body) = server.post("/v1/jobs", json!({ "params": {} })).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");

    let r = server
        .http
        .post(server.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::BAD_REQUEST);

    let (status, body) = server.get("/v1/jobs/does-not-exist").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_problem(&body, 404, "not-found");
    let (status, _) = server
        .post("/v1/jobs/does-not-exist/cancel", json!({}))
        .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let (status, _) = server.get("/v1/jobs/does-not-exist/events").await;
    assert_eq!(status, StatusCode::NOT_FOUND);

    let (status, body) = server.get("/v1/jobs?status=sleeping").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_problem(&body, 400, "invalid-query");
    let (status, _) = server.get("/v1/jobs?after=garbage").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    let (status, _) = server.get("/v1/jobs?limit=0").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_are_listed_with_filters_and_a_next_cursor_and_queued_ones_cancel_at_once() {
    let server = Server::start(0, AuthMode::Off).await;
    let mut ids = Vec::new();
    for n in 0..5 {
        let (status, body) = server
            .post("/v1/jobs", json!({ "kind": "noop", "params": { "n": n } }))
            .await;
        assert_eq!(status, StatusCode::ACCEPTED);
        ids.push(body["id"].as_str().unwrap().to_string());
    }
    let (status, body) = server
        .post(&format!("/v1/jobs/{}/cancel", ids[0]), json!({}))
        .await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(body["status"], "cancelled");

    let mut seen = Vec::new();
    let mut next: Option<String> = None;
    loop {
        let path = match &next {
            Some(after) => format!("/v1/jobs?limit=2&after={after}"),
            None => "/v1/jobs?limit=2".to_string(),
        };
        let (status, page) = server.get(&path).await;
        assert_eq!(status, StatusCode::OK);
        let jobs = page["jobs"].as_array().unwrap();
        assert!(jobs.len() <= 2);
        seen.extend(jobs.iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next"].as_str() {
            Some(cursor) => next = Some(cursor.to_string()),
            None => break,
        }
    }
    seen.sort();
    let mut all = ids.clone();
    all.sort();
    assert_eq!(seen, all);

    let (_, queued) = server.get("/v1/jobs?status=queued&kind=noop").await;
    assert_eq!(queued["jobs"].as_array().unwrap().len(), 4);
    let (_, cancelled) = server.get("/v1/jobs?state=cancelled").await;
    assert_eq!(cancelled["jobs"][0]["id"], ids[0].as_str());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_stream_progress_then_the_final_state_and_end() {
    let server = Server::start(0, AuthMode::Off).await;
    let queue = test_queue(&server.state);
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(queue.clone(), 1, shutdown.clone());
    let job = queue
        .enqueue(NewJob::new("steps", json!({})))
        .await
        .unwrap();

    let r = server
        .http
        .get(server.url(&format!("/v1/jobs/{}/events", job.id)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    // The test's worker runs the job, not the server's: the stream sees it by polling.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let (status, _) = server
        .post(&format!("/v1/jobs/{}/cancel", job.id), json!({}))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED);
    let text = tokio::time::timeout(Duration::from_secs(10), r.text())
        .await
        .expect("the stream ends after the final state")
        .unwrap();
    let events: Vec<Value> = text
        .split("\n\n")
        .filter_map(|block| {
            let mut lines = block.lines();
            let is_job = lines.clone().any(|l| l == "event: job");
            let data = lines.find_map(|l| l.strip_prefix("data: "))?;
            is_job.then(|| serde_json::from_str(data).unwrap())
        })
        .collect();
    assert!(events.len() >= 3, "{text}");
    assert_eq!(events.last().unwrap()["status"], "cancelled");
    let progressed: Vec<f64> = events
        .iter()
        .filter(|e| e["status"] == "running")
        .map(|e| e["progress"].as_f64().unwrap())
        .collect();
    assert!(progressed.len() >= 2, "{text}");
    assert!(
        progressed.windows(2).all(|w| w[0] <= w[1]),
        "{progressed:?}"
    );
    assert!(events.iter().any(|e| e["stage"] == "stepping"));
    shutdown.cancel();
    pool.join().await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_routes_need_read_or_admin_scope() {
    let server = Server::start(0, AuthMode::On).await;
    let read = create_token(&server.state.db, &[Scope::Read])
        .await
        .unwrap();
    let admin = create_token(&server.state.db, &[Scope::Admin])
        .await
        .unwrap();
    let create = |token: Option<&str>| {
        let mut req = server
            .http
            .post(server.url("/v1/jobs"))
            .json(&json!({ "kind": "noop" }));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        req.send()
    };
    assert_eq!(
        create(None).await.unwrap().status(),
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        create(Some("ts_wrong")).await.unwrap().status(),
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        create(Some(&read.secret)).await.unwrap().status(),
        StatusCode::FORBIDDEN
    );
    let r = create(Some(&admin.secret)).await.unwrap();
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let get = |token: &str| {
        server
            .http
            .get(server.url(&format!("/v1/jobs/{id}")))
            .bearer_auth(token.to_string())
            .send()
    };
    assert_eq!(get(&read.secret).await.unwrap().status(), StatusCode::OK);
    let r = server
        .http
        .post(server.url(&format!("/v1/jobs/{id}/cancel")))
        .bearer_auth(&read.secret)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_status_requests_stay_fast_while_cpu_bound_jobs_run() {
    let server = Server::start(0, AuthMode::Off).await;
    let queue = test_queue(&server.state);
    let shutdown = CancellationToken::new();
    // Two CPU-bound jobs on two workers: both cores of this machine busy.
    let pool = WorkerPool::start(queue.clone(), 2, shutdown.clone());
    let a = queue.enqueue(NewJob::new("spin", json!({}))).await.unwrap();
    let b = queue.enqueue(NewJob::new("spin", json!({}))).await.unwrap();
    server.wait_status(&a.id, "running").await;
    server.wait_status(&b.id, "running").await;
    let path = format!("/v1/jobs/{}", a.id);
    let mut latencies = Vec::new();
    loop {
        let t = Instant::now();
        let (status, job) = server.get(&path).await;
        latencies.push(t.elapsed());
        assert_eq!(status, StatusCode::OK);
        if job["status"] != "running" || latencies.len() == 100 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    latencies.sort();
    let p99 = latencies[(latencies.len() * 99).div_ceil(100) - 1];
    eprintln!(
        "GET /v1/jobs/{{id}} while 2 CPU-bound jobs run: {} requests, p50 {:?}, p99 {:?}",
        latencies.len(),
        latencies[latencies.len() / 2],
        p99
    );
    assert!(latencies.len() >= 20, "{latencies:?}");
    // Generous for a shared 2-core box; a handler on the async runtime would hold requests
    // for the whole 1.5 s job.
    assert!(p99 < Duration::from_millis(250), "p99 {p99:?}");
    let job = queue.get(&a.id).await.unwrap();
    assert!(matches!(
        job.status,
        JobStatus::Running | JobStatus::Succeeded
    ));
    shutdown.cancel();
    pool.join().await;
    server.stop().await;
}

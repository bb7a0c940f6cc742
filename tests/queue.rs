//! The persistent job queue on both backends, a real SQLite file and a real PostgreSQL
//! server (a throwaway cluster per test, `pg_support`): exactly-once over two processes,
//! reclaiming after a killed worker, cancellation, backoff and max_attempts, shutdown,
//! child jobs, and status reads while CPU-bound jobs run. Every test runs twice, as
//! `sqlite::NAME` and `postgres::NAME`.
//!
//! The second worker process is this test binary itself, re-run with `--exact
//! worker_process_entry --ignored`: the test job kinds then live only in the tests, and the
//! product binary needs no hidden test-only kind or flag.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use serde_json::json;
use terrasense::jobs::{JobContext, JobError, JobRegistry, Queue, QueueConfig, WorkerPool};
use terrasense::store::jobs::{CancelOutcome, Finish, JobStatus, KindFilter, NewJob};
use terrasense::store::{DatabaseUrl, Db};
use tokio_util::sync::CancellationToken;

mod pg_support;

const ENV_DB: &str = "TERRASENSE_QUEUE_TEST_DB";
const ENV_DIR: &str = "TERRASENSE_QUEUE_TEST_DIR";
const ENV_WORKERS: &str = "TERRASENSE_QUEUE_TEST_WORKERS";
const ENV_POLL_MS: &str = "TERRASENSE_QUEUE_TEST_POLL_MS";

fn config() -> QueueConfig {
    let poll_ms = std::env::var(ENV_POLL_MS)
        .ok()
        .and_then(|ms| ms.parse().ok())
        .unwrap_or(50);
    QueueConfig {
        lease: Duration::from_millis(1000),
        backoff_base: Duration::from_millis(50),
        poll_interval: Duration::from_millis(poll_ms),
    }
}

/// Appends one line per handler run: `job_id attempt pid event`. Lines under PIPE_BUF with
/// O_APPEND do not interleave between processes.
fn log_run(dir: &Path, ctx: &JobContext, event: &str) {
    let line = format!(
        "{} {} {} {event}\n",
        ctx.job_id,
        ctx.attempt,
        std::process::id()
    );
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("runs.log"))
        .unwrap();
    file.write_all(line.as_bytes()).unwrap();
}

fn read_runs(dir: &Path) -> Vec<(String, i64, u32, String)> {
    let text = std::fs::read_to_string(dir.join("runs.log")).unwrap_or_default();
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(' ').collect();
            (
                f[0].to_string(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].to_string(),
            )
        })
        .collect()
}

fn sleep_checking(ctx: &JobContext, total: Duration) -> Result<(), JobError> {
    let end = Instant::now() + total;
    while Instant::now() < end {
        ctx.checkpoint()?;
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}

/// The test kinds, the same in both processes.
fn registry(dir: &Path) -> JobRegistry {
    let mut r = JobRegistry::new();
    let d = dir.to_path_buf();
    r.register("record", move |ctx: &JobContext| {
        log_run(&d, ctx, "run");
        std::thread::sleep(Duration::from_millis(5));
        Ok(json!({ "n": ctx.payload["n"] }))
    });
    let d = dir.to_path_buf();
    // Hangs on its first attempt (the process running it gets killed), succeeds after.
    r.register("stall_first", move |ctx: &JobContext| {
        log_run(&d, ctx, "start");
        if ctx.attempt == 1 {
            sleep_checking(ctx, Duration::from_secs(60))?;
        }
        log_run(&d, ctx, "done");
        Ok(json!("ok"))
    });
    let d = dir.to_path_buf();
    r.register("until_cancelled", move |ctx: &JobContext| {
        log_run(&d, ctx, "start");
        let mut step = 0u32;
        while !ctx.is_cancelled() {
            step += 1;
            ctx.progress(f64::from(step % 100) / 100.0, "waiting", "looping");
            std::thread::sleep(Duration::from_millis(10));
        }
        log_run(&d, ctx, "saw_cancel");
        Err(JobError::Cancelled)
    });
    r.register_with("flaky", 3, |ctx: &JobContext| {
        Err(JobError::Retry(format!("boom {}", ctx.attempt)))
    });
    r.register("spin", |ctx: &JobContext| {
        // CPU-bound: no sleeping, just arithmetic for about a second.
        let end = Instant::now() + Duration::from_millis(1200);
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
    r.register("fanout", |ctx: &JobContext| {
        let ids = (0..3)
            .map(|n| ctx.spawn_child("record", json!({ "n": n })))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(json!(ctx.wait_for(&ids)?))
    });
    r.register("stuck_pipeline", |ctx: &JobContext| {
        ctx.run_child("until_cancelled", json!({}))?;
        Ok(json!("the child never ends by itself"))
    });
    r.register("pipeline", |ctx: &JobContext| {
        let a = ctx.run_child("record", json!({ "n": 1 }))?;
        ctx.progress(0.5, "second", "half way");
        let b = ctx.run_child("record", json!({ "n": 2 }))?;
        Ok(json!({ "a": a, "b": b }))
    });
    r
}

#[derive(Debug, Clone, Copy)]
enum Backend {
    Sqlite,
    Postgres,
}

struct Fixture {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    /// The database, as a child worker process opens it (a file path or a URL).
    db_url: String,
    queue: Queue,
    /// Dropped after the queue: the server outlives its connections.
    _cluster: Option<pg_support::PgCluster>,
}

async fn fixture(backend: Backend) -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let (cluster, db_url) = match backend {
        Backend::Sqlite => (None, dir.join("terrasense.db").display().to_string()),
        Backend::Postgres => {
            let cluster = pg_support::PgCluster::start();
            let url = cluster.url();
            (Some(cluster), url)
        }
    };
    let queue = Queue::new(open(&db_url).await, registry(&dir), config());
    Fixture {
        _tmp: tmp,
        dir,
        db_url,
        queue,
        _cluster: cluster,
    }
}

async fn open(db_url: &str) -> Db {
    Db::connect(&DatabaseUrl::parse(db_url).unwrap())
        .await
        .unwrap()
}

/// Each named test body, `async fn NAME(backend: Backend)`, as `sqlite::NAME` and
/// `postgres::NAME`.
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    super::$name(super::Backend::Sqlite).await
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    super::$name(super::Backend::Postgres).await
                }
            )*
        }
    };
}

/// The second process: a WorkerPool on the same database until `stop` appears in the dir.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "entry point of the child worker process of the queue tests"]
async fn worker_process_entry() {
    let (Ok(db_url), Ok(dir)) = (std::env::var(ENV_DB), std::env::var(ENV_DIR)) else {
        return; // run by hand without the parent: nothing to do
    };
    let dir = PathBuf::from(dir);
    let workers = std::env::var(ENV_WORKERS)
        .ok()
        .and_then(|w| w.parse().ok())
        .unwrap_or(2);
    let queue = Queue::new(open(&db_url).await, registry(&dir), config());
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(queue, workers, shutdown.clone());
    std::fs::write(dir.join("child_ready"), b"").unwrap();
    while !dir.join("stop").exists() {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    shutdown.cancel();
    pool.join().await;
}

fn spawn_child_worker(f: &Fixture, workers: usize) -> Child {
    spawn_child_worker_polling(f, workers, config().poll_interval)
}

fn spawn_child_worker_polling(f: &Fixture, workers: usize, poll: Duration) -> Child {
    let child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "worker_process_entry",
            "--ignored",
            "--nocapture",
        ])
        .env(ENV_DB, &f.db_url)
        .env(ENV_DIR, &f.dir)
        .env(ENV_WORKERS, workers.to_string())
        .env(ENV_POLL_MS, poll.as_millis().to_string())
        .spawn()
        .unwrap();
    let ready = f.dir.join("child_ready");
    let start = Instant::now();
    while !ready.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "child never got ready"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

async fn wait_status(queue: &Queue, id: &str, want: JobStatus, within: Duration) {
    let start = Instant::now();
    loop {
        let job = queue.get(id).await.unwrap();
        if job.status == want {
            return;
        }
        assert!(
            start.elapsed() < within,
            "job {id} still {} after {within:?}, wanted {want}",
            job.status
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn two_hundred_jobs_over_four_workers_in_two_processes_each_succeed_exactly_once(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let mut child = spawn_child_worker(&f, 2);
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 2, shutdown.clone());

    let mut ids = Vec::new();
    for n in 0..200 {
        let job = f
            .queue
            .enqueue(NewJob::new("record", json!({ "n": n })))
            .await
            .unwrap();
        ids.push(job.id);
    }
    let start = Instant::now();
    loop {
        let counts: HashMap<JobStatus, i64> = f
            .queue
            .store()
            .counts_by_status()
            .await
            .unwrap()
            .into_iter()
            .collect();
        if counts[&JobStatus::Succeeded] == 200 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "{counts:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    std::fs::write(f.dir.join("stop"), b"").unwrap();
    shutdown.cancel();
    pool.join().await;
    assert!(child.wait().unwrap().success());

    let runs = read_runs(&f.dir);
    assert_eq!(runs.len(), 200, "every job ran exactly once");
    let mut per_job: HashMap<&str, usize> = HashMap::new();
    let mut per_pid: HashMap<u32, usize> = HashMap::new();
    for (id, attempt, pid, _) in &runs {
        *per_job.entry(id.as_str()).or_default() += 1;
        *per_pid.entry(*pid).or_default() += 1;
        assert_eq!(*attempt, 1);
    }
    assert_eq!(per_job.len(), 200);
    assert!(per_job.values().all(|&n| n == 1));
    assert_eq!(per_pid.len(), 2, "both processes ran jobs: {per_pid:?}");
    for (n, id) in ids.iter().enumerate() {
        let job = f.queue.get(id).await.unwrap();
        assert_eq!(job.status, JobStatus::Succeeded);
        assert_eq!(job.attempt, 1);
        assert_eq!(job.result, Some(json!({ "n": n })));
        assert_eq!(job.progress, 1.0);
    }
}

async fn a_killed_worker_process_loses_its_job_which_runs_again_after_the_lease_expires(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let mut child = spawn_child_worker(&f, 1);
    let job = f
        .queue
        .enqueue(NewJob::new("stall_first", json!({})))
        .await
        .unwrap();
    let start = Instant::now();
    while read_runs(&f.dir).is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "child never started"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    child.kill().unwrap(); // SIGKILL: no release, the lease just runs out
    child.wait().unwrap();
    let killed_at = Instant::now();

    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 1, shutdown.clone());
    wait_status(
        &f.queue,
        &job.id,
        JobStatus::Succeeded,
        Duration::from_secs(10),
    )
    .await;
    // Not before the lease (1 s from the last heartbeat) ran out.
    assert!(killed_at.elapsed() >= Duration::from_millis(300));
    shutdown.cancel();
    pool.join().await;

    let done = f.queue.get(&job.id).await.unwrap();
    assert_eq!(done.attempt, 2);
    let runs = read_runs(&f.dir);
    let events: Vec<(i64, &str)> = runs.iter().map(|r| (r.1, r.3.as_str())).collect();
    assert_eq!(events, [(1, "start"), (2, "start"), (2, "done")]);
    assert_ne!(runs[0].2, runs[1].2, "the second run is in another process");
}

async fn cancelling_a_queued_job_is_immediate_and_a_running_one_stops_its_handler(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let queued = f
        .queue
        .enqueue(NewJob::new("until_cancelled", json!({})))
        .await
        .unwrap();
    assert_eq!(
        f.queue.cancel(&queued.id).await.unwrap(),
        CancelOutcome::Cancelled
    );
    let row = f.queue.get(&queued.id).await.unwrap();
    assert_eq!(row.status, JobStatus::Cancelled);
    assert!(row.finished_at_ms.is_some());

    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 1, shutdown.clone());
    let running = f
        .queue
        .enqueue(NewJob::new("until_cancelled", json!({})))
        .await
        .unwrap();
    wait_status(
        &f.queue,
        &running.id,
        JobStatus::Running,
        Duration::from_secs(5),
    )
    .await;
    let mut events = f.queue.subscribe();
    assert_eq!(
        f.queue.cancel(&running.id).await.unwrap(),
        CancelOutcome::Requested
    );
    // The worker sees the request at its next heartbeat (every lease/3).
    wait_status(
        &f.queue,
        &running.id,
        JobStatus::Cancelled,
        Duration::from_secs(3),
    )
    .await;
    assert_eq!(
        f.queue.cancel(&running.id).await.unwrap(),
        CancelOutcome::AlreadyFinal(JobStatus::Cancelled)
    );
    let mut saw_cancelled_event = false;
    while let Ok(event) = events.try_recv() {
        saw_cancelled_event |= event.id == running.id && event.status == JobStatus::Cancelled;
    }
    assert!(saw_cancelled_event);
    shutdown.cancel();
    pool.join().await;

    let runs = read_runs(&f.dir);
    let events: Vec<(&str, &str)> = runs.iter().map(|r| (r.0.as_str(), r.3.as_str())).collect();
    assert_eq!(
        events,
        [
            (running.id.as_str(), "start"),
            (running.id.as_str(), "saw_cancel")
        ],
        "the queued job never ran"
    );
}

async fn retries_back_off_exponentially_then_fail_with_the_last_error(backend: Backend) {
    let f = fixture(backend).await;
    let store = f.queue.store();
    // By hand first, so the timing is exact: attempts 1 and 2 are retried, 3 fails.
    let job = f
        .queue
        .enqueue(NewJob::new("flaky", json!({})))
        .await
        .unwrap();
    assert_eq!(job.max_attempts, 3);
    let mut delays = Vec::new();
    for attempt in 1..=3 {
        let claimed = loop {
            if let Some(j) = store.claim("hand", Duration::from_secs(5)).await.unwrap() {
                break j;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        };
        assert_eq!(
            (claimed.id.as_str(), claimed.attempt),
            (job.id.as_str(), attempt)
        );
        let lease = claimed.lease().unwrap();
        let after = store
            .finish(&lease, Finish::Retry(format!("boom {attempt}")))
            .await
            .unwrap();
        assert_eq!(
            after.last_error.as_deref(),
            Some(format!("boom {attempt}").as_str())
        );
        if attempt < 3 {
            assert_eq!(after.status, JobStatus::Queued);
            delays.push(after.run_at_ms - after.updated_at_ms);
            // Not claimable before run_at.
            assert!(store
                .claim("hand", Duration::from_secs(5))
                .await
                .unwrap()
                .is_none());
        } else {
            assert_eq!(after.status, JobStatus::Failed);
            assert!(after.finished_at_ms.is_some());
        }
    }
    // Base 50 ms · 2^attempt, less up to a quarter of jitter.
    assert!(
        (75..=100).contains(&delays[0]) && (150..=200).contains(&delays[1]),
        "{delays:?}"
    );

    // And through a worker: the same end state.
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 1, shutdown.clone());
    let job = f
        .queue
        .enqueue(NewJob::new("flaky", json!({})))
        .await
        .unwrap();
    wait_status(&f.queue, &job.id, JobStatus::Failed, Duration::from_secs(5)).await;
    let failed = f.queue.get(&job.id).await.unwrap();
    assert_eq!(failed.attempt, 3);
    assert_eq!(failed.last_error.as_deref(), Some("boom 3"));
    shutdown.cancel();
    pool.join().await;
}

async fn shutdown_hands_a_running_job_back_without_counting_the_attempt(backend: Backend) {
    let f = fixture(backend).await;
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 1, shutdown.clone());
    let job = f
        .queue
        .enqueue(NewJob::new("until_cancelled", json!({})))
        .await
        .unwrap();
    wait_status(
        &f.queue,
        &job.id,
        JobStatus::Running,
        Duration::from_secs(5),
    )
    .await;
    pool.shutdown();
    tokio::time::timeout(Duration::from_secs(5), pool.join())
        .await
        .unwrap();
    let row = f.queue.get(&job.id).await.unwrap();
    assert_eq!(row.status, JobStatus::Queued);
    assert_eq!(row.attempt, 0);
    assert!(row.lease_owner.is_none());
}

async fn unknown_kinds_are_refused_and_a_pipeline_runs_its_stages_as_child_jobs_on_one_worker(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let err = f
        .queue
        .enqueue(NewJob::new("no_such_kind", json!({})))
        .await
        .unwrap_err();
    assert!(matches!(
        err,
        terrasense::jobs::QueueError::UnknownKind { ref kind, .. } if kind == "no_such_kind"
    ));

    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 1, shutdown.clone());
    let mut parent = NewJob::new("pipeline", json!({}));
    parent.dataset_id = Some("ds-1".into());
    let parent = f.queue.enqueue(parent).await.unwrap();
    wait_status(
        &f.queue,
        &parent.id,
        JobStatus::Succeeded,
        Duration::from_secs(5),
    )
    .await;
    let done = f.queue.get(&parent.id).await.unwrap();
    assert_eq!(
        done.result,
        Some(json!({ "a": { "n": 1 }, "b": { "n": 2 } }))
    );
    let filter = terrasense::store::jobs::JobFilter {
        parent_id: Some(parent.id.clone()),
        ..Default::default()
    };
    let children = f.queue.store().list(&filter, None, 10).await.unwrap();
    assert_eq!(children.jobs.len(), 2);
    for child in &children.jobs {
        assert_eq!(child.status, JobStatus::Succeeded);
        assert_eq!(child.dataset_id.as_deref(), Some("ds-1"));
    }
    shutdown.cancel();
    pool.join().await;
}

async fn listing_filters_and_pages_with_a_cursor(backend: Backend) {
    let f = fixture(backend).await;
    for n in 0..7 {
        let mut job = NewJob::new(
            if n % 2 == 0 { "record" } else { "spin" },
            json!({ "n": n }),
        );
        job.dataset_id = Some(format!("ds-{}", n % 3));
        f.queue.enqueue(job).await.unwrap();
    }
    let store = f.queue.store();
    let all = terrasense::store::jobs::JobFilter::default();
    let mut seen = Vec::new();
    let mut after: Option<String> = None;
    loop {
        let page = store.list(&all, after.as_deref(), 3).await.unwrap();
        assert!(page.jobs.len() <= 3);
        seen.extend(page.jobs.iter().map(|j| j.id.clone()));
        match page.next {
            Some(next) => after = Some(next),
            None => break,
        }
    }
    assert_eq!(seen.len(), 7);
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 7, "no job on two pages");

    let records = terrasense::store::jobs::JobFilter {
        kind: Some("record".into()),
        status: Some(JobStatus::Queued),
        ..Default::default()
    };
    assert_eq!(store.list(&records, None, 50).await.unwrap().jobs.len(), 4);
    let ds0 = terrasense::store::jobs::JobFilter {
        dataset_id: Some("ds-0".into()),
        ..Default::default()
    };
    assert_eq!(store.list(&ds0, None, 50).await.unwrap().jobs.len(), 3);
    assert!(store.list(&all, Some("garbage"), 5).await.is_err());
}

async fn status_reads_stay_fast_while_cpu_bound_jobs_run(backend: Backend) {
    let f = fixture(backend).await;
    let shutdown = CancellationToken::new();
    // Two CPU-bound jobs on two workers: both cores of this machine busy.
    let pool = WorkerPool::start(f.queue.clone(), 2, shutdown.clone());
    let a = f
        .queue
        .enqueue(NewJob::new("spin", json!({})))
        .await
        .unwrap();
    let b = f
        .queue
        .enqueue(NewJob::new("spin", json!({})))
        .await
        .unwrap();
    wait_status(&f.queue, &a.id, JobStatus::Running, Duration::from_secs(5)).await;
    wait_status(&f.queue, &b.id, JobStatus::Running, Duration::from_secs(5)).await;
    let mut latencies = Vec::new();
    for _ in 0..100 {
        let t = Instant::now();
        let job = f.queue.get(&a.id).await.unwrap();
        latencies.push(t.elapsed());
        if job.status != JobStatus::Running {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    latencies.sort();
    let p99 = latencies[latencies.len() * 99 / 100 - 1];
    eprintln!(
        "store get while 2 CPU-bound jobs run: {} samples, p50 {:?}, p99 {:?}",
        latencies.len(),
        latencies[latencies.len() / 2],
        p99
    );
    assert!(latencies.len() >= 20);
    // Generous for a shared 2-core box; handlers on the async runtime would block the reads
    // for the whole 1.2 s job.
    assert!(p99 < Duration::from_millis(200), "p99 {p99:?}");
    wait_status(
        &f.queue,
        &a.id,
        JobStatus::Succeeded,
        Duration::from_secs(10),
    )
    .await;
    shutdown.cancel();
    pool.join().await;
}

async fn a_worker_whose_lease_expired_and_was_reclaimed_can_no_longer_touch_the_job(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let store = f.queue.store();
    let job = f
        .queue
        .enqueue(NewJob::new("record", json!({ "n": 0 })))
        .await
        .unwrap();
    let short = Duration::from_millis(100);
    let first = store.claim("worker-a", short).await.unwrap().unwrap();
    let lease_a = first.lease().unwrap();
    assert!(!store.heartbeat(&lease_a, short).await.unwrap());
    assert!(
        store.claim("worker-b", short).await.unwrap().is_none(),
        "lease still held"
    );
    tokio::time::sleep(Duration::from_millis(150)).await;
    let second = store.claim("worker-b", short).await.unwrap().unwrap();
    assert_eq!((second.id.as_str(), second.attempt), (job.id.as_str(), 2));
    let lease_b = second.lease().unwrap();

    use terrasense::store::jobs::JobStoreError;
    assert!(matches!(
        store.heartbeat(&lease_a, short).await,
        Err(JobStoreError::LeaseLost(_))
    ));
    assert!(matches!(
        store.set_progress(&lease_a, 0.5, None, None).await,
        Err(JobStoreError::LeaseLost(_))
    ));
    assert!(matches!(
        store.finish(&lease_a, Finish::Succeeded(json!("a"))).await,
        Err(JobStoreError::LeaseLost(_))
    ));
    assert!(matches!(
        store.set_progress(&lease_b, 1.5, None, None).await,
        Err(JobStoreError::BadProgress(_))
    ));
    store
        .set_progress(&lease_b, 0.25, Some("stage"), Some("msg"))
        .await
        .unwrap();
    let done = store
        .finish(&lease_b, Finish::Succeeded(json!("b")))
        .await
        .unwrap();
    assert_eq!(done.result, Some(json!("b")));
    assert_eq!(done.status, JobStatus::Succeeded);
}

async fn an_expired_job_on_its_last_attempt_fails_and_an_expired_cancel_is_honoured(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let store = f.queue.store();
    let short = Duration::from_millis(50);
    let mut last = NewJob::new("record", json!({}));
    last.max_attempts = Some(1);
    let last = f.queue.enqueue(last).await.unwrap();
    store.claim("gone", short).await.unwrap().unwrap();
    let cancel = f
        .queue
        .enqueue(NewJob::new("record", json!({})))
        .await
        .unwrap();
    store.claim("gone", short).await.unwrap().unwrap();
    assert_eq!(
        f.queue.cancel(&cancel.id).await.unwrap(),
        CancelOutcome::Requested
    );
    tokio::time::sleep(Duration::from_millis(100)).await;
    // Both workers vanished; the next claim settles their jobs instead of running them.
    assert!(store.claim("next", short).await.unwrap().is_none());
    let failed = f.queue.get(&last.id).await.unwrap();
    assert_eq!(failed.status, JobStatus::Failed);
    assert!(failed.last_error.unwrap().contains("lease expired"));
    assert_eq!(
        f.queue.get(&cancel.id).await.unwrap().status,
        JobStatus::Cancelled
    );
}

async fn spawned_children_run_on_other_workers_and_cancelling_a_parent_cancels_its_child(
    backend: Backend,
) {
    let f = fixture(backend).await;
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start(f.queue.clone(), 2, shutdown.clone());
    let fanout = f
        .queue
        .enqueue(NewJob::new("fanout", json!({})))
        .await
        .unwrap();
    wait_status(
        &f.queue,
        &fanout.id,
        JobStatus::Succeeded,
        Duration::from_secs(10),
    )
    .await;
    assert_eq!(
        f.queue.get(&fanout.id).await.unwrap().result,
        Some(json!([{ "n": 0 }, { "n": 1 }, { "n": 2 }]))
    );

    let parent = f
        .queue
        .enqueue(NewJob::new("stuck_pipeline", json!({})))
        .await
        .unwrap();
    let filter = terrasense::store::jobs::JobFilter {
        parent_id: Some(parent.id.clone()),
        ..Default::default()
    };
    let start = Instant::now();
    let child = loop {
        let page = f.queue.store().list(&filter, None, 10).await.unwrap();
        if let Some(child) = page.jobs.into_iter().next() {
            break child;
        }
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "no child appeared"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(child.status, JobStatus::Running);
    assert_eq!(
        f.queue.cancel(&parent.id).await.unwrap(),
        CancelOutcome::Requested
    );
    wait_status(
        &f.queue,
        &parent.id,
        JobStatus::Cancelled,
        Duration::from_secs(5),
    )
    .await;
    assert_eq!(
        f.queue.get(&child.id).await.unwrap().status,
        JobStatus::Cancelled
    );
    shutdown.cancel();
    pool.join().await;
}

/// Issue 16: a parent whose worker died is claimed again and redoes its children, so the
/// children of the dead attempt (one running under the dead lease, one queued) are cancelled
/// in that claim and no worker takes them over as orphans.
async fn a_parent_claimed_again_cancels_the_children_of_its_dead_attempt(backend: Backend) {
    let f = fixture(backend).await;
    let store = f.queue.store();
    let short = Duration::from_millis(1);
    let parent = store
        .enqueue(&NewJob::new("noop", json!({})))
        .await
        .unwrap();
    let claimed = store.claim("dead-0", short).await.unwrap().unwrap();
    assert_eq!(claimed.id, parent.id);
    let mut child = NewJob::new("noop", json!({}));
    child.parent_id = Some(parent.id.clone());
    let running = store
        .enqueue_claimed(&child, "dead-0", short)
        .await
        .unwrap();
    let queued = store.enqueue(&child).await.unwrap();
    tokio::time::sleep(Duration::from_millis(20)).await;

    let again = store
        .claim("live-0", Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!((again.id.as_str(), again.attempt), (parent.id.as_str(), 2));
    for id in [&running.id, &queued.id] {
        let job = store.get(id).await.unwrap();
        assert_eq!(job.status, JobStatus::Cancelled, "{job:?}");
    }
    assert!(store
        .claim("live-1", Duration::from_secs(30))
        .await
        .unwrap()
        .is_none());
}

/// Issue 15: a worker started with `--kinds` claims only those kinds, a due job of another
/// kind waits for a worker that takes it (whatever its priority), and an expired job of
/// another kind is not taken over either.
async fn a_worker_taking_some_kinds_claims_only_those(backend: Backend) {
    let f = fixture(backend).await;
    let store = f.queue.store();
    let lease = Duration::from_millis(200);
    let mut urgent = NewJob::new("spin", json!({}));
    urgent.priority = 10;
    let spin = f.queue.enqueue(urgent).await.unwrap();
    let record = f
        .queue
        .enqueue(NewJob::new("record", json!({ "n": 1 })))
        .await
        .unwrap();
    let only_record = KindFilter::only(vec!["record".into()]);
    let claimed = store.claim_kinds("gpu", lease, &only_record).await.unwrap();
    assert_eq!(claimed.map(|j| j.id), Some(record.id.clone()));
    assert!(store
        .claim_kinds("gpu", lease, &only_record)
        .await
        .unwrap()
        .is_none());
    let any = store
        .claim_kinds("cpu", lease, &KindFilter::Any)
        .await
        .unwrap();
    assert_eq!(any.map(|j| j.id), Some(spin.id.clone()));
    // Both leases run out: the `record` worker takes over its own kind's job only.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let again = store
        .claim_kinds("gpu-2", lease, &only_record)
        .await
        .unwrap()
        .unwrap();
    assert_eq!((again.id.as_str(), again.attempt), (record.id.as_str(), 2));
    assert!(store
        .claim_kinds("gpu-2", lease, &only_record)
        .await
        .unwrap()
        .is_none());
    assert_eq!(
        f.queue.get(&spin.id).await.unwrap().status,
        JobStatus::Running
    );

    // A pool started with the filter runs its kind and leaves the other queued.
    let f = fixture(backend).await;
    let spin = f
        .queue
        .enqueue(NewJob::new("spin", json!({})))
        .await
        .unwrap();
    let record = f
        .queue
        .enqueue(NewJob::new("record", json!({ "n": 2 })))
        .await
        .unwrap();
    let shutdown = CancellationToken::new();
    let pool = WorkerPool::start_taking(f.queue.clone(), 2, only_record, shutdown.clone());
    wait_status(
        &f.queue,
        &record.id,
        JobStatus::Succeeded,
        Duration::from_secs(5),
    )
    .await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(
        f.queue.get(&spin.id).await.unwrap().status,
        JobStatus::Queued
    );
    shutdown.cancel();
    pool.join().await;
}

/// On PostgreSQL idle workers do not poll: a notification wakes a worker of another process
/// polling once a minute, so a job enqueued here starts within seconds, and a delayed job
/// starts when it falls due (the worker sleeps until then), not at the next poll.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_wakes_idle_workers_of_other_processes_by_notification() {
    let f = fixture(Backend::Postgres).await;
    let mut child = spawn_child_worker_polling(&f, 1, Duration::from_secs(60));
    // The child's worker has looked at the empty queue and gone idle.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let now = f
        .queue
        .enqueue(NewJob::new("record", json!({ "n": 1 })))
        .await
        .unwrap();
    wait_status(
        &f.queue,
        &now.id,
        JobStatus::Succeeded,
        Duration::from_secs(5),
    )
    .await;
    let mut delayed = NewJob::new("record", json!({ "n": 2 }));
    delayed.delay = Duration::from_millis(1500);
    let delayed = f.queue.enqueue(delayed).await.unwrap();
    wait_status(
        &f.queue,
        &delayed.id,
        JobStatus::Succeeded,
        Duration::from_secs(6),
    )
    .await;
    let job = f.queue.get(&delayed.id).await.unwrap();
    let waited_ms = job.started_at_ms.unwrap() - job.created_at_ms;
    assert!(
        waited_ms >= 1500,
        "started {waited_ms} ms after enqueue, before it was due"
    );
    std::fs::write(f.dir.join("stop"), b"").unwrap();
    assert!(child.wait().unwrap().success());
}

on_both_backends!(
    two_hundred_jobs_over_four_workers_in_two_processes_each_succeed_exactly_once,
    a_killed_worker_process_loses_its_job_which_runs_again_after_the_lease_expires,
    cancelling_a_queued_job_is_immediate_and_a_running_one_stops_its_handler,
    retries_back_off_exponentially_then_fail_with_the_last_error,
    shutdown_hands_a_running_job_back_without_counting_the_attempt,
    unknown_kinds_are_refused_and_a_pipeline_runs_its_stages_as_child_jobs_on_one_worker,
    listing_filters_and_pages_with_a_cursor,
    status_reads_stay_fast_while_cpu_bound_jobs_run,
    a_worker_whose_lease_expired_and_was_reclaimed_can_no_longer_touch_the_job,
    an_expired_job_on_its_last_attempt_fails_and_an_expired_cancel_is_honoured,
    spawned_children_run_on_other_workers_and_cancelling_a_parent_cancels_its_child,
    a_parent_claimed_again_cancels_the_children_of_its_dead_attempt,
    a_worker_taking_some_kinds_claims_only_those,
);

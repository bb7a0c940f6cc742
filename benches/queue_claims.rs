//! Queue claims per second on SQLite against PostgreSQL, with 1, 4 and 16 claiming workers:
//! `--jobs N` no-op jobs are enqueued (not timed), then the workers claim until the queue is
//! empty, and every job must have been claimed exactly once. A second pass times whole
//! cycles (claim, then finish as succeeded), what a worker's loop does per job. The workers
//! are tasks of one process (2 runtime threads): on SQLite they share its one writer
//! connection, on PostgreSQL a pool of 16. Each backend and worker count starts from a fresh
//! store (a SQLite file, or a throwaway PostgreSQL cluster, as the tests make).
//!
//!     cargo bench --bench queue_claims -- --jobs 2000 --workers 1,4,16

use std::collections::HashSet;
use std::time::{Duration, Instant};

use terrasense::store::jobs::{Finish, JobStore, KindFilter, NewJob};
use terrasense::store::{DatabaseUrl, Db};

#[path = "../tests/pg_support/mod.rs"]
mod pg_support;

const LEASE: Duration = Duration::from_secs(600);

#[derive(Clone, Copy, Debug)]
enum Pass {
    Claim,
    ClaimAndFinish,
}

/// Claims (and finishes, on the second pass) until the queue is empty; the ids claimed.
async fn drain(store: JobStore, owner: String, pass: Pass) -> anyhow::Result<Vec<String>> {
    let mut ids = Vec::new();
    while let Some(job) = store.claim_kinds(&owner, LEASE, &KindFilter::Any).await? {
        if let (Pass::ClaimAndFinish, Some(lease)) = (pass, job.lease()) {
            store
                .finish(&lease, Finish::Succeeded(serde_json::Value::Null))
                .await?;
        }
        ids.push(job.id);
    }
    Ok(ids)
}

/// Jobs per second of `workers` draining `jobs` jobs.
async fn rate(db: &Db, jobs: usize, workers: usize, pass: Pass) -> anyhow::Result<f64> {
    let store = JobStore::new(db.clone(), Duration::from_secs(5));
    for n in 0..jobs {
        store
            .enqueue(&NewJob::new("noop", serde_json::json!({ "n": n })))
            .await?;
    }
    let start = Instant::now();
    let tasks: Vec<_> = (0..workers)
        .map(|w| tokio::spawn(drain(store.clone(), format!("bench-{w}"), pass)))
        .collect();
    let mut claimed = HashSet::new();
    let mut total = 0;
    for task in tasks {
        let ids = task.await??;
        total += ids.len();
        claimed.extend(ids);
    }
    let seconds = start.elapsed().as_secs_f64();
    anyhow::ensure!(
        total == jobs && claimed.len() == jobs,
        "{pass:?} with {workers} workers: {total} claims of {} jobs out of {jobs}",
        claimed.len()
    );
    Ok(jobs as f64 / seconds)
}

fn main() -> anyhow::Result<()> {
    let mut jobs = 2000usize;
    let mut workers = vec![1usize, 4, 16];
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--jobs" => jobs = args.next().unwrap_or_default().parse()?,
            "--workers" => {
                workers = args
                    .next()
                    .unwrap_or_default()
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            _ => {} // cargo bench passes --bench
        }
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        println!("| workers | pass | SQLite jobs/s | PostgreSQL jobs/s | PostgreSQL / SQLite |");
        println!("| --- | --- | --- | --- | --- |");
        for &w in &workers {
            for pass in [Pass::Claim, Pass::ClaimAndFinish] {
                let dir = tempfile::tempdir()?;
                let sqlite = Db::open(&dir.path().join("bench.db")).await?;
                let on_sqlite = rate(&sqlite, jobs, w, pass).await?;
                let cluster = pg_support::PgCluster::start();
                let postgres =
                    Db::connect(&DatabaseUrl::parse(&cluster.url()).map_err(anyhow::Error::msg)?)
                        .await?;
                let on_postgres = rate(&postgres, jobs, w, pass).await?;
                postgres.writer.close().await;
                let pass_name = match pass {
                    Pass::Claim => "claim",
                    Pass::ClaimAndFinish => "claim + finish",
                };
                println!(
                    "| {w} | {pass_name} | {on_sqlite:.0} | {on_postgres:.0} | {:.2} |",
                    on_postgres / on_sqlite
                );
            }
        }
        anyhow::Ok(())
    })
}

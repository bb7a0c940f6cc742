//! `terrasense worker`: job workers in a process of their own, on the same data directory
//! (and so the same SQLite queue) as `serve`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use terrasense::device::DeviceChoice;
use terrasense::jobs::stages::StageEnv;
use terrasense::jobs::{standard_registry, JobRegistry, Queue, QueueConfig, WorkerPool};
use terrasense::service::shutdown_signal;
use terrasense::store::jobs::KindFilter;
use terrasense::store::DataDir;
use tokio_util::sync::CancellationToken;

use super::serve::{init_logging, LogFormat};

#[derive(Debug, clap::Args)]
pub struct WorkerArgs {
    /// Data directory: `terrasense.db` and `blobs/`, shared with `serve`.
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    pub data_dir: PathBuf,
    #[command(flatten)]
    pub database: super::DatabaseArg,
    /// Jobs run at the same time by this process.
    #[arg(long, default_value_t = 1, env = "TERRASENSE_WORKERS")]
    pub workers: usize,
    /// Torch device of the handlers: auto, cpu or cuda.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: DeviceChoice,
    /// Claim only jobs of these kinds (comma-separated, e.g. `train_audio,train_segmentation`
    /// on a GPU host); every kind when absent. Stages a claimed pipeline runs inline stay in
    /// its worker.
    #[arg(long, value_delimiter = ',', env = "TERRASENSE_WORKER_KINDS")]
    pub kinds: Vec<String>,
    #[command(flatten)]
    pub lease: LeaseArgs,
    /// Log lines as text or as JSON objects.
    #[arg(
        long,
        value_enum,
        default_value = "text",
        env = "TERRASENSE_LOG_FORMAT"
    )]
    pub log_format: LogFormat,
}

/// The job lease, shared by `worker` and `serve`'s in-process workers.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct LeaseArgs {
    /// How long a claimed job stays this worker's without a heartbeat (heartbeats come every
    /// third of it); after that another worker, or this service restarted after a crash, takes
    /// the job over.
    #[arg(long, default_value_t = 30, env = "TERRASENSE_LEASE_SECONDS",
          value_parser = clap::value_parser!(u64).range(1..))]
    pub lease_seconds: u64,
}

impl LeaseArgs {
    pub fn duration(self) -> Duration {
        Duration::from_secs(self.lease_seconds)
    }
}

/// Learning jobs need the ImageNet weights: a worker without them refuses to start instead of
/// failing its jobs one by one.
pub fn require_weights() -> anyhow::Result<()> {
    let path = terrasense::vision::efficientnet::weights_path();
    anyhow::ensure!(
        path.is_file(),
        "no EfficientNet-Lite0 ImageNet weights at {}: the learning jobs need them; run \
         `make setup` in the checkout or set TERRASENSE_WEIGHTS to the file",
        path.display()
    );
    Ok(())
}

pub fn run(args: WorkerArgs) -> anyhow::Result<()> {
    init_logging(args.log_format);
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    require_weights()?;
    let device = args.device.resolve()?;
    let config = QueueConfig {
        lease: args.lease.duration(),
        ..QueueConfig::default()
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let data_dir = DataDir::new(&args.data_dir);
        let (db, blobs) = data_dir
            .open_with(args.database.database.as_ref())
            .await
            .with_context(|| format!("opening the data directory {}", args.data_dir.display()))?;
        let env = StageEnv {
            device,
            data_dir,
            db: db.clone(),
            blobs,
        };
        let registry = standard_registry(env);
        let kinds = kind_filter(&registry, args.kinds)?;
        let queue = Queue::new(db, registry, config);
        let shutdown = CancellationToken::new();
        let pool = WorkerPool::start_taking(queue, args.workers, kinds.clone(), shutdown.clone());
        tracing::info!(workers = args.workers, ?device, ?kinds, "workers running");
        shutdown_signal().await;
        // Running jobs are handed back to the queue once their handlers stop.
        shutdown.cancel();
        pool.join().await;
        tracing::info!("all workers stopped");
        anyhow::Ok(())
    })
}

/// The kinds a `--kinds` list names, each checked against the kinds this build handles.
fn kind_filter(registry: &JobRegistry, kinds: Vec<String>) -> anyhow::Result<KindFilter> {
    let kinds: Vec<String> = kinds
        .into_iter()
        .map(|k| k.trim().to_string())
        .filter(|k| !k.is_empty())
        .collect();
    if let Some(unknown) = kinds.iter().find(|k| registry.get(k).is_none()) {
        let mut known: Vec<&str> = registry.names().collect();
        known.sort_unstable();
        anyhow::bail!(
            "--kinds: no job kind {unknown:?}; the kinds are {}",
            known.join(", ")
        );
    }
    Ok(KindFilter::only(kinds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_checked_against_the_registry() {
        let mut registry = JobRegistry::new();
        registry.register("train_audio", |_: &terrasense::jobs::JobContext| {
            Ok(serde_json::json!(null))
        });
        registry.register("pipeline", |_: &terrasense::jobs::JobContext| {
            Ok(serde_json::json!(null))
        });
        assert_eq!(kind_filter(&registry, vec![]).unwrap(), KindFilter::Any);
        assert_eq!(
            kind_filter(&registry, vec![" train_audio".into(), String::new()]).unwrap(),
            KindFilter::Only(vec!["train_audio".into()])
        );
        let refused = kind_filter(&registry, vec!["train_audoi".into()])
            .unwrap_err()
            .to_string();
        assert_eq!(
            refused,
            "--kinds: no job kind \"train_audoi\"; the kinds are pipeline, train_audio"
        );
    }
}

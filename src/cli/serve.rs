//! `terrasense serve`: the HTTP service with in-process workers.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use terrasense::device::DeviceChoice;
use terrasense::service::{shutdown_signal, AuthMode, BoundService, ServeConfig};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Data directory: `terrasense.db` and `blobs/`.
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    pub data_dir: PathBuf,
    #[command(flatten)]
    pub database: super::DatabaseArg,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080", env = "TERRASENSE_BIND")]
    pub bind: SocketAddr,
    /// In-process job workers.
    #[arg(long, default_value_t = 1, env = "TERRASENSE_WORKERS")]
    pub workers: usize,
    /// Largest accepted upload body, bytes.
    #[arg(long, default_value_t = 4 << 30, env = "TERRASENSE_MAX_UPLOAD_BYTES")]
    pub max_upload_bytes: u64,
    /// Seconds a resumable upload (`/v1/uploads`) may sit idle before it is swept.
    #[arg(long, default_value_t = 24 * 3600, env = "TERRASENSE_UPLOAD_EXPIRY_SECONDS")]
    pub upload_expiry_seconds: u64,
    /// Bearer-token auth; `off` only on a loopback bind address.
    #[arg(long, value_enum, default_value = "on", env = "TERRASENSE_AUTH")]
    pub auth: OnOff,
    /// Log lines as text or as JSON objects.
    #[arg(
        long,
        value_enum,
        default_value = "text",
        env = "TERRASENSE_LOG_FORMAT"
    )]
    pub log_format: LogFormat,
    /// Torch device of the in-process workers: auto, cpu or cuda.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: DeviceChoice,
    /// Requests that run the segmentation network at once (masks, `/v1/segment`); more wait
    /// their turn [default: the number of cores].
    #[arg(long, env = "TERRASENSE_MAX_INFERENCE_REQUESTS")]
    pub max_inference_requests: Option<usize>,
    /// Route requests planned at once; more wait their turn [default: twice the cores].
    #[arg(long, env = "TERRASENSE_MAX_ROUTE_REQUESTS")]
    pub max_route_requests: Option<usize>,
    /// Each token's sustained rate of masks, segment and route requests per second; past it
    /// and its burst, a 429 with Retry-After.
    #[arg(long, default_value_t = 20.0, env = "TERRASENSE_TOKEN_RATE")]
    pub token_rate: f64,
    /// How many such requests a token may send at once after a quiet spell.
    #[arg(long, default_value_t = 100, env = "TERRASENSE_TOKEN_BURST")]
    pub token_burst: u32,
    /// The largest map, in cells, that routes are planned on; a larger one is a 422
    /// `map-too-large` (the search holds about 18 bytes per cell).
    #[arg(long, default_value_t = terrasense::api::limits::DEFAULT_MAX_ROUTE_CELLS,
          env = "TERRASENSE_MAX_ROUTE_CELLS")]
    pub max_route_cells: usize,
    #[command(flatten)]
    pub lease: super::worker::LeaseArgs,
}

/// Installs the tracing subscriber; `RUST_LOG` filters (default `info`).
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter);
    // A second init (tests, or another subcommand first) is harmless; keep the first.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_logging(args.log_format);
    if args.workers > 0 {
        super::worker::require_weights()?;
    }
    let mut config = ServeConfig::new(args.data_dir, args.bind);
    config.database = args.database.database;
    config.workers = args.workers;
    config.queue.lease = args.lease.duration();
    config.device = args.device;
    config.ingest.max_upload_bytes = args.max_upload_bytes;
    config.ingest.upload_expiry = std::time::Duration::from_secs(args.upload_expiry_seconds.max(1));
    if let Some(n) = args.max_inference_requests {
        config.compute.inference_concurrency = n;
    }
    if let Some(n) = args.max_route_requests {
        config.compute.planning_concurrency = n;
    }
    config.compute.token_requests_per_second = args.token_rate;
    config.compute.token_burst = args.token_burst;
    config.compute.max_route_cells = args.max_route_cells;
    config.auth = match args.auth {
        OnOff::On => AuthMode::On,
        OnOff::Off => AuthMode::Off,
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let service = BoundService::bind(config).await?;
        service.run(shutdown_signal()).await?;
        anyhow::Ok(())
    })
}

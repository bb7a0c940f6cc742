//! The service process: its configuration, the state every handler shares, and serving with
//! graceful shutdown. The HTTP surface is in [`crate::api`]; this module wires it to a
//! socket, the store and the in-process workers.

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use crate::api::metrics::Metrics;
use crate::device::{DeviceChoice, DeviceError};
use crate::jobs::kinds::standard_registry;
use crate::jobs::stages::StageEnv;
use crate::jobs::worker::WorkerPool;
use crate::jobs::{Queue, QueueConfig};
use crate::store::maps::MapCache;
use crate::store::uploads::UploadFiles;
use crate::store::{BlobStore, DataDir, DatabaseUrl, Db, StoreError};

/// `--auth on|off`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuthMode {
    On,
    Off,
}

/// Caps on what one upload may unpack to, against archive bombs.
#[derive(Debug, Clone, Copy)]
pub struct IngestLimits {
    /// Largest request body, bytes (`--max-upload-bytes`).
    pub max_upload_bytes: u64,
    /// Largest total of unpacked file sizes, bytes.
    pub max_unpacked_bytes: u64,
    /// Most entries (files and folders) in one archive.
    pub max_entries: usize,
    /// Largest image side, pixels, before decoding.
    pub max_image_side: u32,
    /// The longest pause between two chunks of an upload's body (408 after it).
    pub upload_body_timeout: Duration,
    /// A resumable upload idle this long is swept with its partial body.
    pub upload_expiry: Duration,
}

impl Default for IngestLimits {
    fn default() -> Self {
        Self {
            max_upload_bytes: 4 << 30,
            max_unpacked_bytes: 16 << 30,
            max_entries: 200_000,
            max_image_side: 8192,
            upload_body_timeout: Duration::from_secs(60),
            upload_expiry: Duration::from_secs(24 * 3600),
        }
    }
}

/// Everything `serve` needs; built from the command line by the binary, or directly by tests.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub data_dir: PathBuf,
    /// The metadata database; the data directory's SQLite file when `None`.
    pub database: Option<DatabaseUrl>,
    pub bind: SocketAddr,
    /// In-process job workers.
    pub workers: usize,
    pub auth: AuthMode,
    pub device: DeviceChoice,
    pub queue: QueueConfig,
    pub ingest: IngestLimits,
    /// Whole-request timeout for every route but uploads (those have
    /// [`IngestLimits::upload_body_timeout`] between body chunks instead).
    pub request_timeout: Duration,
    /// Concurrency and per-token rate of the requests that run the network or the planner.
    pub compute: crate::api::ComputeLimits,
}

impl ServeConfig {
    pub fn new(data_dir: impl Into<PathBuf>, bind: SocketAddr) -> Self {
        Self {
            data_dir: data_dir.into(),
            database: None,
            bind,
            workers: 1,
            auth: AuthMode::On,
            device: DeviceChoice::Auto,
            queue: QueueConfig::default(),
            ingest: IngestLimits::default(),
            request_timeout: Duration::from_secs(30),
            compute: crate::api::ComputeLimits::default(),
        }
    }

    /// `--auth off` is only allowed on a loopback address: anyone who reaches the socket
    /// could otherwise upload and delete.
    pub fn check(&self) -> Result<(), ServiceError> {
        if self.auth == AuthMode::Off && !self.bind.ip().is_loopback() {
            return Err(ServiceError::AuthOffOnPublicAddress(self.bind));
        }
        if self.ingest.max_upload_bytes == 0 {
            return Err(ServiceError::Config(
                "--max-upload-bytes must be positive".into(),
            ));
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(
        "--auth off is refused on {0}: bind a loopback address (127.0.0.1, ::1) or keep auth on"
    )]
    AuthOffOnPublicAddress(SocketAddr),
    #[error("{0}")]
    Config(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("server error: {0}")]
    Serve(std::io::Error),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Device(#[from] DeviceError),
}

/// What every handler shares. Cheap to clone: handles and `Arc`s.
#[derive(Debug, Clone)]
pub struct AppState {
    pub db: Db,
    pub blobs: BlobStore,
    pub auth: AuthMode,
    pub ingest: IngestLimits,
    pub metrics: Arc<Metrics>,
    /// The job queue; its kinds run on the `--device` the configuration names.
    pub queue: Queue,
    /// Held while an ingest places blobs and commits, and while a delete removes them, so
    /// that a blob another recording is about to reference is never removed under it.
    pub blob_lock: Arc<tokio::sync::Mutex<()>>,
    /// Partial bodies of resumable uploads, and the uploads a PATCH is writing now.
    pub upload_files: UploadFiles,
    pub uploads_in_flight: Arc<crate::api::uploads::InFlight>,
    /// Where stage outputs, model versions and clusterings live.
    pub data_dir: DataDir,
    /// The torch device of the jobs and of inference.
    pub device: tch::Device,
    /// Decoded map rasters that route requests plan on.
    pub map_cache: Arc<MapCache>,
    /// Segmentation networks loaded for masks, shared across requests.
    pub seg_models: Arc<crate::api::segmentation::SegModelCache>,
    pub recording_gains: Arc<crate::api::segmentation::RecordingGainsCache>,
    /// The compute classes' concurrency limits and the per-token rate budget.
    pub compute_gates: Arc<crate::api::ComputeGates>,
}

impl AppState {
    /// Opens the data directory (database with migrations, blob store) and the job queue.
    pub async fn open(config: &ServeConfig) -> Result<Self, ServiceError> {
        let data_dir = DataDir::new(&config.data_dir);
        let (db, blobs) = data_dir.open_with(config.database.as_ref()).await?;
        spawn_garbage_collection(&data_dir, &db);
        let device = config.device.resolve()?;
        let env = StageEnv {
            device,
            data_dir: data_dir.clone(),
            db: db.clone(),
            blobs: blobs.clone(),
        };
        let queue = Queue::new(db.clone(), standard_registry(env), config.queue);
        let metrics = Arc::new(Metrics::default());
        let observer = Arc::clone(&metrics);
        queue.set_final_observer(move |job| {
            if let (Some(started), Some(finished)) = (job.started_at_ms, job.finished_at_ms) {
                observer.observe_job(&job.kind, (finished - started).max(0) as f64 / 1000.0);
            }
        });
        Ok(Self {
            db,
            blobs,
            auth: config.auth,
            ingest: config.ingest,
            metrics,
            queue,
            blob_lock: Arc::new(tokio::sync::Mutex::new(())),
            upload_files: UploadFiles::open(&data_dir.blobs_dir())?,
            uploads_in_flight: Arc::default(),
            data_dir,
            device,
            map_cache: Arc::new(MapCache::default()),
            seg_models: Arc::default(),
            recording_gains: Arc::default(),
            compute_gates: Arc::new(
                crate::api::ComputeGates::new(&config.compute)
                    .map_err(|e| ServiceError::Config(e.to_string()))?,
            ),
        })
    }
}

/// Collects, in the background, what earlier processes left behind: blobs and folders no row
/// references and unfinished writes, older than the grace period (`store::gc`).
fn spawn_garbage_collection(data_dir: &DataDir, db: &crate::store::Db) {
    let (data_dir, db) = (data_dir.clone(), db.clone());
    tokio::spawn(async move {
        use crate::store::gc::{collect_garbage, DEFAULT_MIN_AGE};
        match collect_garbage(&data_dir, &db, DEFAULT_MIN_AGE, false).await {
            Ok(r) if r.removed.is_empty() => {}
            Ok(r) => tracing::info!(
                blobs = r.blobs,
                folders = r.folders,
                temp = r.temp,
                bytes = r.bytes,
                "collected what no row references"
            ),
            Err(e) => tracing::warn!(error = %e, "garbage collection at start failed"),
        }
    });
}

/// A service bound to its socket, not yet serving; tests read the ephemeral port from it.
pub struct BoundService {
    listener: tokio::net::TcpListener,
    state: AppState,
    config: ServeConfig,
}

impl BoundService {
    /// Checks the configuration, opens the store and binds the socket.
    pub async fn bind(config: ServeConfig) -> Result<Self, ServiceError> {
        config.check()?;
        let state = AppState::open(&config).await?;
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .map_err(|source| ServiceError::Bind {
                addr: config.bind,
                source,
            })?;
        Ok(Self {
            listener,
            state,
            config,
        })
    }

    pub fn local_addr(&self) -> Result<SocketAddr, ServiceError> {
        self.listener.local_addr().map_err(ServiceError::Serve)
    }

    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serves until `shutdown` resolves, then lets in-flight requests finish.
    ///
    /// The in-process workers (`--workers`) run beside the server and stop after it: their
    /// shutdown hands running jobs back to the queue.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServiceError> {
        let app = crate::api::router(self.state.clone(), &self.config);
        let workers = WorkerPool::start(
            self.state.queue.clone(),
            self.config.workers,
            CancellationToken::new(),
        );
        let stop_sweeper = CancellationToken::new();
        tokio::spawn(crate::api::uploads::resume_interrupted(self.state.clone()));
        tokio::spawn(crate::api::uploads::sweep_periodically(
            self.state.clone(),
            stop_sweeper.clone(),
        ));
        tracing::info!(addr = %self.local_addr()?, workers = self.config.workers, "serving");
        let served = axum::serve(self.listener, app)
            .with_graceful_shutdown(shutdown)
            .await
            .map_err(ServiceError::Serve);
        stop_sweeper.cancel();
        tracing::info!("server stopped; in-flight requests finished; stopping workers");
        workers.shutdown();
        workers.join().await;
        served
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("SIGINT received; shutting down"),
        () = terminate => tracing::info!("SIGTERM received; shutting down"),
    }
}

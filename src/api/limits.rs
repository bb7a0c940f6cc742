//! Limits on the requests that compute (issue 16). Routes that run the segmentation network or
//! the planner belong to a [`Compute`] class; each class has a concurrency limit shared by its
//! routes (tower's global concurrency limit: requests beyond it wait their turn, within the
//! request timeout), and each bearer token has one rate budget over every such request
//! (`tower_governor`; past it, a 429 problem document with `Retry-After`). Light routes (reads
//! of stored rows and blobs) have neither.

use std::convert::Infallible;
use std::sync::{Arc, Weak};
use std::time::Duration;

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::MethodRouter;
use sha2::{Digest, Sha256};
use tokio::sync::Semaphore;
use tower::limit::GlobalConcurrencyLimitLayer;
use tower_governor::governor::{GovernorConfig, GovernorConfigBuilder};
use tower_governor::key_extractor::KeyExtractor;
use tower_governor::{GovernorError, GovernorLayer};

use super::ApiError;
use crate::service::AppState;

/// What a route costs beyond I/O.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compute {
    /// Reads and writes of rows and blobs, cheap views.
    Light,
    /// Runs the segmentation network (`/v1/segment`, model masks).
    Inference,
    /// Runs the planner (`/v1/routes`).
    Planning,
}

/// How much expensive work the service takes at once, and from one token.
#[derive(Debug, Clone, PartialEq)]
pub struct ComputeLimits {
    /// [`Compute::Inference`] requests running at once (the rest wait).
    pub inference_concurrency: usize,
    /// [`Compute::Planning`] requests running at once.
    pub planning_concurrency: usize,
    /// Each token's sustained rate of expensive requests per second...
    pub token_requests_per_second: f64,
    /// ...and how many it may send at once after a quiet spell.
    pub token_burst: u32,
    /// The largest map (cells) a route is planned on: the search holds about 18 bytes per
    /// cell, so this bounds each planning request's memory (about 0.4 GB at the default).
    pub max_route_cells: usize,
}

/// 25 million cells: a 250 m square at the default 5 cm map cells.
pub const DEFAULT_MAX_ROUTE_CELLS: usize = 25_000_000;

impl Default for ComputeLimits {
    /// One network pass per core; planning is lighter (one core, no large buffers). The rate
    /// is a guard against one runaway client, well above what a dashboard or a script that
    /// fetches a drive's masks one by one sends.
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self {
            inference_concurrency: cores,
            planning_concurrency: 2 * cores,
            token_requests_per_second: 20.0,
            token_burst: 100,
            max_route_cells: DEFAULT_MAX_ROUTE_CELLS,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LimitsError {
    #[error("{field} must be at least 1")]
    Zero { field: &'static str },
    #[error("token rate must be a positive number of requests per second, got {0}")]
    Rate(f64),
}

impl ComputeLimits {
    pub fn validate(&self) -> Result<(), LimitsError> {
        let positive = [
            ("--max-inference-requests", self.inference_concurrency),
            ("--max-route-requests", self.planning_concurrency),
            ("--token-burst", self.token_burst as usize),
            ("--max-route-cells", self.max_route_cells),
        ];
        if let Some((field, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(LimitsError::Zero { field });
        }
        if !(self.token_requests_per_second > 0.0 && self.token_requests_per_second.is_finite()) {
            return Err(LimitsError::Rate(self.token_requests_per_second));
        }
        Ok(())
    }
}

/// Rate buckets are per bearer token (a digest of the `Authorization` header; requests
/// without one share a bucket).
#[derive(Debug, Clone, Copy)]
pub struct TokenKey;

impl KeyExtractor for TokenKey {
    type Key = [u8; 16];

    fn extract<T>(&self, request: &axum::http::Request<T>) -> Result<Self::Key, GovernorError> {
        let authorization = request
            .headers()
            .get(header::AUTHORIZATION)
            .map_or(&[][..], |v| v.as_bytes());
        let digest = Sha256::digest(authorization);
        let mut key = [0u8; 16];
        key.copy_from_slice(&digest[..16]);
        Ok(key)
    }
}

type TokenRate = GovernorConfig<TokenKey, governor::middleware::NoOpMiddleware>;

/// The limiters the router's expensive routes share.
pub struct ComputeGates {
    limits: ComputeLimits,
    inference: Arc<Semaphore>,
    planning: Arc<Semaphore>,
    rate: Arc<TokenRate>,
}

impl std::fmt::Debug for ComputeGates {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ComputeGates")
            .field("limits", &self.limits)
            .finish_non_exhaustive()
    }
}

/// How often buckets of tokens that went quiet are dropped (they are full again by then).
const SWEEP_PERIOD: Duration = Duration::from_secs(60);

impl ComputeGates {
    pub fn limits(&self) -> &ComputeLimits {
        &self.limits
    }

    pub fn new(limits: &ComputeLimits) -> Result<Self, LimitsError> {
        limits.validate()?;
        let rate = GovernorConfigBuilder::default()
            .key_extractor(TokenKey)
            .period(Duration::from_secs_f64(
                1.0 / limits.token_requests_per_second,
            ))
            .burst_size(limits.token_burst)
            .finish()
            .ok_or(LimitsError::Rate(limits.token_requests_per_second))?;
        let gates = Self {
            limits: limits.clone(),
            inference: Arc::new(Semaphore::new(limits.inference_concurrency)),
            planning: Arc::new(Semaphore::new(limits.planning_concurrency)),
            rate: Arc::new(rate),
        };
        gates.start_sweeper();
        Ok(gates)
    }

    /// Drops idle tokens' buckets now and then so the map stays as small as the set of
    /// active tokens; the task ends with the router.
    fn start_sweeper(&self) {
        let Ok(runtime) = tokio::runtime::Handle::try_current() else {
            return;
        };
        let rate: Weak<TokenRate> = Arc::downgrade(&self.rate);
        runtime.spawn(async move {
            let mut tick = tokio::time::interval(SWEEP_PERIOD);
            tick.tick().await;
            loop {
                tick.tick().await;
                let Some(rate) = rate.upgrade() else { break };
                rate.limiter().retain_recent();
            }
        });
    }

    /// `route` with its class's limits; light routes unchanged.
    pub fn apply(&self, class: Compute, route: MethodRouter<AppState>) -> MethodRouter<AppState> {
        let semaphore = match class {
            Compute::Light => return route,
            Compute::Inference => &self.inference,
            Compute::Planning => &self.planning,
        };
        route
            .layer::<_, Infallible>(GlobalConcurrencyLimitLayer::with_semaphore(Arc::clone(
                semaphore,
            )))
            .layer::<_, Infallible>(
                GovernorLayer::new(Arc::clone(&self.rate)).error_handler(rate_limited),
            )
    }
}

fn rate_limited(error: GovernorError) -> axum::response::Response {
    match error {
        GovernorError::TooManyRequests { wait_time, .. } => ApiError::TooManyRequests {
            retry_after_s: wait_time.max(1),
        }
        .into_response(),
        other => ApiError::internal("rate-limit", other).into_response(),
    }
}

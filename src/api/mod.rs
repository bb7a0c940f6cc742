//! The HTTP API: a thin layer that extracts, authorises, calls the store or the library, and
//! maps the result. Every route is one entry of [`route_table`], which both builds the router
//! and is checked against `openapi.yaml` by a test, so the two cannot drift.
//!
//! Adding routes: a module exposes `pub const ROUTES: &[RouteSpec]` and is listed in
//! [`route_table`]; its paths and methods must also appear in `openapi.yaml`.

pub mod auth;
pub mod dashboard;
pub mod datasets;
pub mod error;
pub mod jobs;
pub mod json;
pub mod limits;
pub mod maps;
pub mod meta;
pub mod metrics;
pub mod models;
pub mod recordings;
pub mod routes;
pub mod scatter;
pub mod segmentation;
pub mod tokens;
pub mod uploads;
pub mod views;

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, Method};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodFilter, MethodRouter};
use axum::Router;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::compression::CompressionLayer;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::sensitive_headers::SetSensitiveRequestHeadersLayer;
use tower_http::timeout::RequestBodyTimeoutLayer;
use tower_http::trace::{DefaultOnResponse, TraceLayer};

pub use error::{ApiError, Location, Problem};
pub use json::{AppJson, AppQuery};
pub use limits::{Compute, ComputeGates, ComputeLimits};

use crate::service::{AppState, ServeConfig};

/// Body limit of every route but uploads.
pub const SMALL_BODY_LIMIT_BYTES: usize = 1 << 20;
/// Bodies of calls that take one camera image (`POST /v1/segment`).
pub const IMAGE_BODY_LIMIT_BYTES: usize = 16 << 20;

/// How a route's request body is limited.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// JSON or nothing: [`SMALL_BODY_LIMIT_BYTES`] and a whole-request timeout.
    Small,
    /// One image in a multipart form: [`IMAGE_BODY_LIMIT_BYTES`] and a whole-request timeout.
    Image,
    /// A streamed upload: `--max-upload-bytes` and a timeout between body chunks instead of
    /// one for the whole request (a 4 GiB upload over a slow link takes long, legitimately).
    Upload,
}

/// One route: method, path template (axum and OpenAPI share the `{id}` syntax) and handler.
#[derive(Debug, Clone)]
pub struct RouteSpec {
    pub method: Method,
    pub path: &'static str,
    pub body: BodyKind,
    /// Which compute limits apply ([`limits`]).
    pub compute: Compute,
    /// Builds the method router, e.g. `|f| axum::routing::on(f, recordings::create)`.
    pub handler: fn(MethodFilter) -> MethodRouter<AppState>,
}

/// Every route of the service.
pub fn route_table() -> Vec<RouteSpec> {
    let tables: &[&[RouteSpec]] = &[
        meta::ROUTES,
        dashboard::ROUTES,
        recordings::ROUTES,
        uploads::ROUTES,
        datasets::ROUTES,
        jobs::ROUTES,
        views::ROUTES,
        models::ROUTES,
        scatter::ROUTES,
        segmentation::ROUTES,
        maps::ROUTES,
        routes::ROUTES,
        tokens::ROUTES,
    ];
    tables.iter().flat_map(|t| t.iter().cloned()).collect()
}

fn method_filter(method: &Method) -> MethodFilter {
    match *method {
        Method::GET => MethodFilter::GET,
        Method::POST => MethodFilter::POST,
        Method::PUT => MethodFilter::PUT,
        Method::PATCH => MethodFilter::PATCH,
        Method::DELETE => MethodFilter::DELETE,
        Method::HEAD => MethodFilter::HEAD,
        Method::OPTIONS => MethodFilter::OPTIONS,
        // The table is ours; a route with another method is a programming error.
        _ => panic!("route table uses unsupported method {method}"),
    }
}

/// The whole application: routes, fallbacks and the tower-http layers.
pub fn router(state: AppState, config: &ServeConfig) -> Router {
    let mut router = Router::new();
    for spec in route_table() {
        let method_router = (spec.handler)(method_filter(&spec.method));
        // Inside the timeout: a request waiting for a compute slot is still timed.
        let method_router = state.compute_gates.apply(spec.compute, method_router);
        let method_router = match spec.body {
            BodyKind::Small => method_router
                .layer::<_, Infallible>(middleware::from_fn_with_state(
                    config.request_timeout,
                    request_timeout,
                ))
                .layer::<_, Infallible>(DefaultBodyLimit::max(SMALL_BODY_LIMIT_BYTES)),
            BodyKind::Image => method_router
                .layer::<_, Infallible>(middleware::from_fn_with_state(
                    config.request_timeout,
                    request_timeout,
                ))
                .layer::<_, Infallible>(DefaultBodyLimit::max(IMAGE_BODY_LIMIT_BYTES)),
            BodyKind::Upload => method_router
                .layer::<_, Infallible>(DefaultBodyLimit::disable())
                .layer::<_, Infallible>(RequestBodyLimitLayer::new(
                    usize::try_from(config.ingest.max_upload_bytes).unwrap_or(usize::MAX),
                ))
                .layer::<_, Infallible>(RequestBodyTimeoutLayer::new(
                    config.ingest.upload_body_timeout,
                )),
        };
        router = router.route(spec.path, method_router);
    }
    router
        .fallback(no_route)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(CatchPanicLayer::custom(error::panic_response))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            metrics::metrics_middleware,
        ))
        .layer(middleware::from_fn(error::problem_middleware))
        // tower-http's default predicate already skips images (PNG masks and maps), SSE and
        // bodies under 32 bytes.
        .layer(CompressionLayer::new())
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(request_span)
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO)),
        )
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        // Tokens never reach the logs, whatever the trace level.
        .layer(SetSensitiveRequestHeadersLayer::new([
            header::AUTHORIZATION,
        ]))
        .with_state(state)
}

/// One span per request, named by its id, so that every log line of a request carries it.
fn request_span(request: &Request) -> tracing::Span {
    let request_id = request
        .headers()
        .get(error::REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("-");
    tracing::info_span!(
        "request",
        method = %request.method(),
        path = %request.uri().path(),
        request_id,
    )
}

async fn request_timeout(State(limit): State<Duration>, request: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(request)).await {
        Ok(response) => response,
        Err(_) => ApiError::Timeout(limit).into_response(),
    }
}

async fn no_route(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::NoRoute {
        method: method.to_string(),
        path: uri.path().to_string(),
    }
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::MethodNotAllowed {
        method: method.to_string(),
        path: uri.path().to_string(),
    }
}

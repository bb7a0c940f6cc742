//! Routes about the service itself: liveness, readiness, metrics and the OpenAPI document.

use axum::extract::State;
use axum::http::{header, Method};
use axum::response::IntoResponse;
use axum::routing::on;

use super::{ApiError, AppJson, BodyKind, RouteSpec};
use crate::service::AppState;

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/healthz",
        body: BodyKind::Small,
        handler: |f| on(f, healthz),
    },
    RouteSpec {
        method: Method::GET,
        path: "/readyz",
        body: BodyKind::Small,
        handler: |f| on(f, readyz),
    },
    RouteSpec {
        method: Method::GET,
        path: "/metrics",
        body: BodyKind::Small,
        handler: |f| on(f, metrics),
    },
    RouteSpec {
        method: Method::GET,
        path: "/openapi.yaml",
        body: BodyKind::Small,
        handler: |f| on(f, openapi),
    },
];

/// The checked-in OpenAPI document, served as is.
pub const OPENAPI_YAML: &str = include_str!("../../openapi.yaml");

/// The queue's table, grouped by state, for `terrasense_jobs`. Before the queue's migration
/// exists the query fails and the gauge is simply absent.
const QUEUE_DEPTH_SQL: &str = "SELECT status, COUNT(*) FROM jobs GROUP BY status ORDER BY status";

#[derive(serde::Serialize)]
struct Health {
    status: &'static str,
}

/// The process is up.
async fn healthz() -> AppJson<Health> {
    AppJson(Health { status: "ok" })
}

/// The database answers.
async fn readyz(State(state): State<AppState>) -> Result<AppJson<Health>, ApiError> {
    sqlx::query("SELECT 1")
        .execute(&state.db.reader)
        .await
        .map_err(|e| ApiError::Unavailable(format!("the database does not answer: {e}")))?;
    Ok(AppJson(Health { status: "ready" }))
}

async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    let depth: Vec<(String, i64)> = sqlx::query_as(QUEUE_DEPTH_SQL)
        .fetch_all(&state.db.reader)
        .await
        .unwrap_or_else(|e| {
            tracing::debug!(error = %e, "queue depth unavailable");
            Vec::new()
        });
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(&depth),
    )
}

async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML)
}

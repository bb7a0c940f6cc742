//! Routes about the service itself: liveness, readiness, metrics and the OpenAPI document.

use axum::extract::State;
use axum::http::{header, Method};
use axum::response::IntoResponse;
use axum::routing::on;

use super::limits::Compute;
use super::{ApiError, AppJson, BodyKind, RouteSpec};
use crate::service::AppState;

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/healthz",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, healthz),
    },
    RouteSpec {
        method: Method::GET,
        path: "/readyz",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, readyz),
    },
    RouteSpec {
        method: Method::GET,
        path: "/metrics",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, metrics),
    },
    RouteSpec {
        method: Method::GET,
        path: "/openapi.yaml",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, openapi),
    },
];

/// The checked-in OpenAPI document, served as is.
pub const OPENAPI_YAML: &str = include_str!("../../openapi.yaml");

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
        .map_err(|e| {
            // The cause goes to the log only: /readyz is unauthenticated, and a database
            // error's text can name paths, hosts or users.
            tracing::warn!(error = %e, "readiness check: the database does not answer");
            ApiError::Unavailable("the database does not answer".into())
        })?;
    Ok(AppJson(Health { status: "ready" }))
}

async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    // Every state, zeros included, so dashboards see a queue drain to 0.
    let store = state.queue.store();
    let depth: Vec<(String, i64)> = match store.counts_by_status().await {
        Ok(counts) => counts
            .into_iter()
            .map(|(s, n)| (s.as_str().to_string(), n))
            .collect(),
        Err(e) => {
            tracing::warn!(error = %e, "queue depth unavailable");
            Vec::new()
        }
    };
    let by_kind: Vec<(String, String, i64)> = match store.counts_by_kind_and_status().await {
        Ok(counts) => counts
            .into_iter()
            .map(|(kind, s, n)| (kind, s.as_str().to_string(), n))
            .collect(),
        Err(e) => {
            tracing::warn!(error = %e, "queue depth by kind unavailable");
            Vec::new()
        }
    };
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(&depth, &by_kind),
    )
}

async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML)
}

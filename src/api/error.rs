//! The API's one error type and its rendering as RFC 9457 problem documents
//! (`application/problem+json`).
//!
//! Handlers return [`ApiError`]; its `IntoResponse` renders a problem document and also
//! stores the error in the response's extensions, where [`problem_middleware`] adds the
//! request id as `instance` and logs it (a 500's detail goes only to the log). Responses
//! that layers produce on their own (413 from the body limit, 408, ...) are turned into
//! problem documents there too, so every error a client sees has the same shape.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::store::tokens::Scope;
use crate::store::StoreError;

/// Media type of problem documents.
pub const PROBLEM_JSON: &str = "application/problem+json";
/// Problem `type` URIs are `urn:terrasense:problem:<slug>`; the slugs are listed in openapi.yaml.
pub const PROBLEM_TYPE_PREFIX: &str = "urn:terrasense:problem:";

/// Where in a request (or an uploaded bundle) an error lies.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Location {
    /// A path inside the uploaded bundle, e.g. `frames.csv`.
    pub file: Option<String>,
    /// 1-based line in `file`.
    pub line: Option<usize>,
    /// A JSON field (dotted path) or CSV column.
    pub field: Option<String>,
}

impl Location {
    pub fn field(field: impl Into<String>) -> Self {
        Self {
            field: Some(field.into()),
            ..Self::default()
        }
    }
}

/// Every way a request can fail.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Malformed syntax: JSON that does not parse, a bad query string, an unreadable archive.
    #[error("{detail}")]
    BadRequest {
        slug: &'static str,
        detail: String,
        location: Location,
    },
    #[error("a valid bearer token is required")]
    Unauthenticated,
    #[error("the token lacks the `{0}` scope")]
    MissingScope(Scope),
    #[error("no {kind} with id {id:?}")]
    NotFound { kind: &'static str, id: String },
    #[error("no route for {method} {path}")]
    NoRoute { method: String, path: String },
    #[error("{method} is not allowed on {path}")]
    MethodNotAllowed { method: String, path: String },
    #[error("{detail}")]
    Conflict { slug: &'static str, detail: String },
    #[error("the request body exceeds the limit of {limit_bytes} bytes")]
    PayloadTooLarge { limit_bytes: u64 },
    /// Too large once unpacked (archive bombs): the body was within the upload limit.
    #[error("{detail}")]
    UnpackedTooLarge { detail: String, location: Location },
    #[error("{detail}")]
    UnsupportedMediaType { detail: String },
    /// A tus request of another protocol version (or none).
    #[error("{detail}")]
    PreconditionFailed { detail: String },
    /// A tus PATCH whose body does not have its `Upload-Checksum`: nothing of it was kept.
    #[error("the body does not match its Upload-Checksum; nothing of it was kept")]
    ChecksumMismatch,
    /// Well-formed but invalid content: a bundle that breaks the contract, a dataset naming
    /// an unknown recording, a job of an unknown kind.
    #[error("{detail}")]
    Unprocessable {
        slug: &'static str,
        detail: String,
        location: Location,
    },
    #[error("the request did not complete within {0:?}")]
    Timeout(Duration),
    /// The token's budget of expensive requests is spent for now.
    #[error("too many expensive requests with this token: retry in {retry_after_s} s")]
    TooManyRequests { retry_after_s: u64 },
    #[error("{0}")]
    Unavailable(String),
    /// The disk of the data directory is full (or over quota): nothing was stored.
    #[error("the service's storage is full: nothing was stored; retry later")]
    InsufficientStorage,
    /// A fault of ours. `code` is stable and shown to the client; `detail` only goes to the log.
    #[error("internal error {code}: {detail}")]
    Internal { code: &'static str, detail: String },
}

impl ApiError {
    pub fn bad_request(slug: &'static str, detail: impl Into<String>) -> Self {
        Self::BadRequest {
            slug,
            detail: detail.into(),
            location: Location::default(),
        }
    }

    pub fn unprocessable(
        slug: &'static str,
        detail: impl Into<String>,
        location: Location,
    ) -> Self {
        Self::Unprocessable {
            slug,
            detail: detail.into(),
            location,
        }
    }

    pub fn internal(code: &'static str, detail: impl ToString) -> Self {
        Self::Internal {
            code,
            detail: detail.to_string(),
        }
    }

    /// An I/O failure on our side: a 507 when the disk is full, else an internal error with
    /// `code` (the full disk is logged here, since a 507 carries no detail).
    pub fn io(code: &'static str, error: &std::io::Error, detail: impl ToString) -> Self {
        if is_storage_full(error) {
            tracing::error!(code, detail = %detail.to_string(), "storage full");
            Self::InsufficientStorage
        } else {
            Self::internal(code, detail)
        }
    }

    /// Status, problem slug and title. Exhaustive on purpose: a new variant must choose.
    fn classify(&self) -> (StatusCode, &'static str, &'static str) {
        match self {
            Self::BadRequest { slug, .. } => (StatusCode::BAD_REQUEST, slug, "Bad request"),
            Self::Unauthenticated => (
                StatusCode::UNAUTHORIZED,
                "unauthenticated",
                "Authentication required",
            ),
            Self::MissingScope(_) => (StatusCode::FORBIDDEN, "missing-scope", "Missing scope"),
            Self::NotFound { .. } => (StatusCode::NOT_FOUND, "not-found", "Not found"),
            Self::NoRoute { .. } => (StatusCode::NOT_FOUND, "no-route", "No such route"),
            Self::MethodNotAllowed { .. } => (
                StatusCode::METHOD_NOT_ALLOWED,
                "method-not-allowed",
                "Method not allowed",
            ),
            Self::Conflict { slug, .. } => (StatusCode::CONFLICT, slug, "Conflict"),
            Self::PayloadTooLarge { .. } => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "payload-too-large",
                "Payload too large",
            ),
            Self::UnpackedTooLarge { .. } => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "unpacked-too-large",
                "Archive too large when unpacked",
            ),
            Self::UnsupportedMediaType { .. } => (
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
            ),
            Self::PreconditionFailed { .. } => (
                StatusCode::PRECONDITION_FAILED,
                "tus-version",
                "Precondition failed",
            ),
            Self::ChecksumMismatch => (CHECKSUM_MISMATCH, "checksum-mismatch", "Checksum mismatch"),
            Self::Unprocessable { slug, .. } => (
                StatusCode::UNPROCESSABLE_ENTITY,
                slug,
                "Unprocessable content",
            ),
            Self::Timeout(_) => (StatusCode::REQUEST_TIMEOUT, "timeout", "Request timed out"),
            Self::TooManyRequests { .. } => (
                StatusCode::TOO_MANY_REQUESTS,
                "rate-limited",
                "Too many requests",
            ),
            Self::Unavailable(_) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                "Service unavailable",
            ),
            Self::InsufficientStorage => (
                StatusCode::INSUFFICIENT_STORAGE,
                "storage-full",
                "Insufficient storage",
            ),
            Self::Internal { .. } => (
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "Internal server error",
            ),
        }
    }

    fn location(&self) -> Option<&Location> {
        match self {
            Self::BadRequest { location, .. }
            | Self::Unprocessable { location, .. }
            | Self::UnpackedTooLarge { location, .. } => Some(location),
            Self::Unauthenticated
            | Self::MissingScope(_)
            | Self::NotFound { .. }
            | Self::NoRoute { .. }
            | Self::MethodNotAllowed { .. }
            | Self::Conflict { .. }
            | Self::PayloadTooLarge { .. }
            | Self::UnsupportedMediaType { .. }
            | Self::PreconditionFailed { .. }
            | Self::ChecksumMismatch
            | Self::Timeout(_)
            | Self::TooManyRequests { .. }
            | Self::Unavailable(_)
            | Self::InsufficientStorage
            | Self::Internal { .. } => None,
        }
    }

    pub fn status(&self) -> StatusCode {
        self.classify().0
    }

    /// The problem document for this error; `instance` is filled in by the middleware.
    pub fn problem(&self) -> Problem {
        let (status, slug, title) = self.classify();
        let (detail, code) = match self {
            // Internals stay inside: the client gets a code to quote, the log gets the detail.
            Self::Internal { code, .. } => (
                format!("an internal error occurred (code {code}); it has been logged"),
                Some(code.to_string()),
            ),
            other => (other.to_string(), None),
        };
        let location = self.location().cloned().unwrap_or_default();
        Problem {
            problem_type: format!("{PROBLEM_TYPE_PREFIX}{slug}"),
            title: title.to_string(),
            status: status.as_u16(),
            detail,
            instance: None,
            file: location.file,
            line: location.line,
            field: location.field,
            code,
        }
    }
}

/// tus's status for a body that fails its `Upload-Checksum`.
pub const CHECKSUM_MISMATCH: StatusCode = match StatusCode::from_u16(460) {
    Ok(code) => code,
    Err(_) => panic!("460 is a valid status code"),
};

/// Whether an I/O error means the disk is full or over quota.
pub fn is_storage_full(error: &std::io::Error) -> bool {
    matches!(
        error.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

/// The database's code when it cannot grow: SQLite's SQLITE_FULL, PostgreSQL's disk_full.
const STORAGE_FULL_CODES: [&str; 2] = ["13", "53100"];

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        let full = match &e {
            StoreError::Io { source, .. } => is_storage_full(source),
            StoreError::Sqlx(sqlx::Error::Database(db)) => {
                matches!(db.code().as_deref(), Some(code) if STORAGE_FULL_CODES.contains(&code))
            }
            StoreError::Sqlx(sqlx::Error::Io(source)) => is_storage_full(source),
            _ => false,
        };
        if full {
            tracing::error!(error = %e, "storage full");
            return Self::InsufficientStorage;
        }
        let code = match &e {
            StoreError::Sqlx(_) => "store-db",
            StoreError::Migrate(_) => "store-migrate",
            StoreError::Io { .. } => "store-io",
            StoreError::Corrupt(_) => "store-corrupt",
            StoreError::Unsupported(..) => "store-unsupported",
            StoreError::WrongBackend { .. } => "store-wrong-backend",
        };
        Self::internal(code, e)
    }
}

/// An RFC 9457 problem document with this service's extension members.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Problem {
    #[serde(rename = "type")]
    pub problem_type: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    /// The request id (`x-request-id`) of the failed request.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub line: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// Stable code of an internal error.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
}

impl Problem {
    /// A problem for a status that a layer produced without an [`ApiError`].
    fn for_status(status: StatusCode) -> Self {
        let reason = status.canonical_reason().unwrap_or("Error");
        let slug = match status {
            StatusCode::PAYLOAD_TOO_LARGE => "payload-too-large",
            StatusCode::REQUEST_TIMEOUT => "timeout",
            StatusCode::INTERNAL_SERVER_ERROR => "internal",
            _ => "http-error",
        };
        Self {
            problem_type: format!("{PROBLEM_TYPE_PREFIX}{slug}"),
            title: reason.to_string(),
            status: status.as_u16(),
            detail: reason.to_string(),
            instance: None,
            file: None,
            line: None,
            field: None,
            code: None,
        }
    }

    pub fn into_response_with(self, status: StatusCode) -> Response {
        let body = serde_json::to_vec(&self).unwrap_or_default();
        let mut response = (status, body).into_response();
        response
            .headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        response
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let mut response = self.problem().into_response_with(status);
        if matches!(self, Self::Unauthenticated) {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"terrasense\""),
            );
        }
        if let Self::TooManyRequests { retry_after_s } = self {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
        }
        response.extensions_mut().insert(Arc::new(self));
        response
    }
}

/// The request id header, set by `SetRequestIdLayer` and echoed on the response.
pub const REQUEST_ID: &str = "x-request-id";

/// Adds `instance` (the request id) to problem documents, logs errors (inside the request's
/// span, which carries method, path and request id), and turns bare error responses from
/// layers into problem documents.
pub async fn problem_middleware(request: Request, next: Next) -> Response {
    let request_id = request
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let response = next.run(request).await;
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let error = response.extensions().get::<Arc<ApiError>>().cloned();
    let mut problem = match &error {
        Some(error) => error.problem(),
        None if is_problem(&response) => return response,
        None => Problem::for_status(status),
    };
    match &error {
        Some(e) if status.is_server_error() => {
            tracing::error!(error = %e, "request failed")
        }
        Some(e) => {
            tracing::info!(status = status.as_u16(), error = %e, "request rejected")
        }
        None => {
            tracing::info!(status = status.as_u16(), "request rejected by a layer")
        }
    }
    problem.instance = request_id.map(|id| format!("urn:terrasense:request:{id}"));
    let (mut parts, _) = response.into_parts();
    let mut rendered = problem.into_response_with(status);
    // Keep headers the error set (WWW-Authenticate, Allow, ...) but the new body's length.
    parts.headers.remove(header::CONTENT_LENGTH);
    parts
        .headers
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    std::mem::swap(rendered.headers_mut(), &mut parts.headers);
    rendered.headers_mut().remove(header::CONTENT_LENGTH);
    *rendered.extensions_mut() = parts.extensions;
    rendered
}

fn is_problem(response: &Response<Body>) -> bool {
    response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()))
}

/// The body of a 500 for a panicking handler (tower-http's `CatchPanicLayer`); the panic
/// message goes to the log only.
pub fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let message = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("non-string panic payload");
    ApiError::internal("panic", message).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_errors_show_a_code_and_hide_the_detail() {
        let problem = ApiError::internal("store-db", "disk I/O error at /secret/path").problem();
        assert_eq!(problem.status, 500);
        assert_eq!(problem.problem_type, "urn:terrasense:problem:internal");
        assert_eq!(problem.code.as_deref(), Some("store-db"));
        assert!(
            !problem.detail.contains("/secret/path"),
            "{}",
            problem.detail
        );
    }

    #[test]
    fn a_panic_becomes_a_500_problem_with_the_error_attached() {
        let response = panic_response(Box::new("index out of bounds".to_string()));
        assert_eq!(response.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(response.headers()[header::CONTENT_TYPE], PROBLEM_JSON);
        let error = response.extensions().get::<Arc<ApiError>>().unwrap();
        assert!(matches!(**error, ApiError::Internal { code: "panic", .. }));
    }

    #[test]
    fn locations_reach_the_problem_document() {
        let error = ApiError::unprocessable(
            "invalid-poses",
            "line 3: timestamp does not increase",
            Location {
                file: Some("poses.tum".into()),
                line: Some(3),
                field: Some("timestamp".into()),
            },
        );
        let json = serde_json::to_value(error.problem()).unwrap();
        assert_eq!(json["status"], 422);
        assert_eq!(json["file"], "poses.tum");
        assert_eq!(json["line"], 3);
        assert_eq!(json["field"], "timestamp");
        assert!(json.get("code").is_none());
    }
}

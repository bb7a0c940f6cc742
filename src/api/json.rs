//! Extractors whose rejections are [`ApiError`]s, so that malformed JSON or a bad query string
//! gets the same problem document as every other error (axum's own answer plain text).

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts};
use axum::response::{IntoResponse, Response};

use super::error::{ApiError, Location};

/// `axum::Json` with problem-document rejections; also the response type for JSON bodies.
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct AppJson<T>(pub T);

impl<T: serde::Serialize> IntoResponse for AppJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        match rejection {
            JsonRejection::MissingJsonContentType(_) => ApiError::UnsupportedMediaType {
                detail: "expected a request body with `Content-Type: application/json`".into(),
            },
            JsonRejection::JsonDataError(e) => ApiError::Unprocessable {
                slug: "invalid-json-body",
                detail: e.body_text(),
                location: field_of(&e.body_text()),
            },
            JsonRejection::JsonSyntaxError(e) => ApiError::BadRequest {
                slug: "malformed-json",
                detail: e.body_text(),
                location: Location::default(),
            },
            JsonRejection::BytesRejection(e) => ApiError::BadRequest {
                slug: "unreadable-body",
                detail: e.body_text(),
                location: Location::default(),
            },
            other => ApiError::BadRequest {
                slug: "malformed-json",
                detail: other.body_text(),
                location: Location::default(),
            },
        }
    }
}

/// serde_path_to_error's messages start with the field path: `name: invalid type ...`.
fn field_of(message: &str) -> Location {
    let rest = message
        .split_once(": ")
        .map(|(_, rest)| rest)
        .unwrap_or(message);
    match rest.split_once(": ") {
        Some((path, _)) if !path.contains(' ') && path != "." => Location::field(path),
        _ => Location::default(),
    }
}

/// `axum::extract::Query` with problem-document rejections.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct AppQuery<T>(pub T);

impl From<QueryRejection> for ApiError {
    fn from(rejection: QueryRejection) -> Self {
        ApiError::BadRequest {
            slug: "invalid-query",
            detail: rejection.body_text(),
            location: Location::default(),
        }
    }
}

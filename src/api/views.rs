//! Pictures of a stored recording for people: a frame's bird's-eye view (optionally with the
//! robot path colored by clip) and a clip's spectrogram, as PNG. The drawing is in
//! [`crate::preprocess::views`]; this module fetches the recording and maps errors.

use std::io::Cursor;

use axum::extract::{Path, State};
use axum::http::{header, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use image::RgbImage;
use serde::Deserialize;

use super::auth::{Authorized, Read};
use super::limits::Compute;
use super::{ApiError, AppQuery, BodyKind, Location, RouteSpec};
use crate::audio::StftParams;
use crate::preprocess::views::{self, ViewError};
use crate::preprocess::RecordingInput;
use crate::service::AppState;
use crate::store::recordings;

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/frames/{index}/bev.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, frame_bev),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/clips/{index}/spectrogram.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, clip_spectrogram),
    },
];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevQuery {
    /// `path`: tint the robot path's cells by the clip heard there.
    overlay: Option<String>,
    /// Clip length for the overlay's clips, seconds (0.5 by default, as datasets).
    clip_seconds: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpectrogramQuery {
    clip_seconds: Option<f64>,
}

fn clip_seconds(value: Option<f64>) -> Result<f64, ApiError> {
    let s = value.unwrap_or(0.5);
    if (0.05..=10.0).contains(&s) {
        Ok(s)
    } else {
        Err(ApiError::unprocessable(
            "invalid-parameter",
            "clip_seconds must be between 0.05 and 10",
            Location::field("clip_seconds"),
        ))
    }
}

async fn load(state: &AppState, id: &str) -> Result<RecordingInput, ApiError> {
    recordings::recording_input(&state.db, &state.blobs, id)
        .await?
        .ok_or_else(|| ApiError::NotFound {
            kind: "recording",
            id: id.to_string(),
        })
}

async fn frame_bev(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    AppQuery(query): AppQuery<BevQuery>,
) -> Result<Response, ApiError> {
    let overlay = match query.overlay.as_deref() {
        None => false,
        Some("path") => true,
        Some(other) => {
            return Err(ApiError::unprocessable(
                "invalid-parameter",
                format!("unknown overlay {other:?}; the only one is \"path\""),
                Location::field("overlay"),
            ))
        }
    };
    let clip_seconds = clip_seconds(query.clip_seconds)?;
    let input = load(&state, &id).await?;
    let image =
        tokio::task::spawn_blocking(move || views::frame_bev(&input, index, clip_seconds, overlay))
            .await
            .map_err(|e| ApiError::internal("view-join", e))?
            .map_err(view_error)?;
    png(&image)
}

async fn clip_spectrogram(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    AppQuery(query): AppQuery<SpectrogramQuery>,
) -> Result<Response, ApiError> {
    let clip_seconds = clip_seconds(query.clip_seconds)?;
    let input = load(&state, &id).await?;
    let image = tokio::task::spawn_blocking(move || {
        views::clip_spectrogram(&input, index, clip_seconds, &StftParams::default())
            .map(|s| views::spectrogram_image(&s))
    })
    .await
    .map_err(|e| ApiError::internal("view-join", e))?
    .map_err(view_error)?;
    png(&image)
}

fn view_error(e: ViewError) -> ApiError {
    match e {
        ViewError::NoSuchFrame { index, .. } => ApiError::NotFound {
            kind: "frame",
            id: index.to_string(),
        },
        ViewError::NoSuchClip { index, .. } => ApiError::NotFound {
            kind: "clip",
            id: index.to_string(),
        },
        ViewError::FrameSkipped(_) => {
            ApiError::unprocessable("frame-skipped", e.to_string(), Location::default())
        }
        // The recording was validated at upload; failing to read it now is ours.
        ViewError::Preprocess(inner) => ApiError::internal("view-read", inner),
    }
}

fn png(image: &RgbImage) -> Result<Response, ApiError> {
    let mut bytes = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| ApiError::internal("png-encode", e))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

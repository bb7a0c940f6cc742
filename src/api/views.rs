//! A stored recording for people: its frames' timestamps, a frame's camera image as uploaded
//! and its bird's-eye view (optionally with the robot path colored by clip), a clip's
//! spectrogram as PNG, its terrain patch and its sound as WAV. The drawing is in [`crate::preprocess::views`];
//! this module fetches the recording and maps errors.

use std::io::Cursor;

use axum::extract::{Path, State};
use axum::http::{header, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::auth::{Authorized, Read};
use super::limits::Compute;
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::audio::wav::encode_mono_pcm16;
use crate::audio::StftParams;
use crate::preprocess::views::{self, PatchFinder, ViewError};
use crate::preprocess::{PreprocessParams, RecordingInput};
use crate::service::AppState;
use crate::store::recordings;

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/frames",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, frame_list),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/trajectory",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, trajectory),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/frames/{index}/image",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, frame_image),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/clips/{index}/audio.wav",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, clip_wav),
    },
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
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}/clips/{index}/patch.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, clip_patch),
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
    let image = off_runtime(move || {
        views::frame_bev(&input, index, clip_seconds, overlay).map_err(view_error)
    })
    .await?;
    png(&image)
}

/// Runs a view's file reading and drawing on a blocking thread.
pub(super) async fn off_runtime<T: Send + 'static>(
    view: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(view)
        .await
        .map_err(|e| ApiError::internal("view-join", e))?
}

async fn clip_spectrogram(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    AppQuery(query): AppQuery<SpectrogramQuery>,
) -> Result<Response, ApiError> {
    clip_png(&state, &id, index, &query, |input, index, clip_seconds| {
        views::clip_spectrogram(input, index, clip_seconds, &StftParams::default())
            .map(|s| views::spectrogram_image(&s))
    })
    .await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchQuery {
    clip_seconds: Option<f64>,
    /// Side of the square, metres; preprocessing's default (1 m) when absent.
    patch_side_m: Option<f64>,
}

/// A patch side asked for: preprocessing's own bounds.
fn patch_side_m(value: Option<f64>) -> Result<f64, ApiError> {
    let params = PreprocessParams {
        patch_side_m: value.unwrap_or(PreprocessParams::default().patch_side_m),
        ..PreprocessParams::default()
    };
    params.validate().map_err(|e| {
        ApiError::unprocessable(
            "invalid-parameter",
            e.to_string(),
            Location::field("patch_side_m"),
        )
    })?;
    Ok(params.patch_side_m)
}

/// The clip's terrain patch: the square of ground under its contact point (`patch_side_m`, as
/// preprocessing cuts it) from the frame that saw it best before the wheel got there.
async fn clip_patch(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    AppQuery(query): AppQuery<PatchQuery>,
) -> Result<Response, ApiError> {
    let side_m = patch_side_m(query.patch_side_m)?;
    let clip = SpectrogramQuery {
        clip_seconds: query.clip_seconds,
    };
    clip_png(
        &state,
        &id,
        index,
        &clip,
        move |input, index, clip_seconds| {
            PatchFinder::new(input, clip_seconds)?.patch(input, index, side_m)
        },
    )
    .await
}

/// A picture of a clip, drawn by `draw(recording, clip index, clip length)` off the runtime.
async fn clip_png(
    state: &AppState,
    id: &str,
    index: usize,
    query: &SpectrogramQuery,
    draw: impl FnOnce(&RecordingInput, usize, f64) -> Result<RgbImage, ViewError> + Send + 'static,
) -> Result<Response, ApiError> {
    let (input, clip_seconds) = load_clip(state, id, query).await?;
    let image = off_runtime(move || draw(&input, index, clip_seconds).map_err(view_error)).await?;
    png(&image)
}

/// The recording of a clip's view and the clip length asked for.
async fn load_clip(
    state: &AppState,
    id: &str,
    query: &SpectrogramQuery,
) -> Result<(RecordingInput, f64), ApiError> {
    let clip_seconds = clip_seconds(query.clip_seconds)?;
    Ok((load(state, id).await?, clip_seconds))
}

/// One camera frame: its index (the frames index's row) and timestamp.
#[derive(Debug, Serialize)]
struct FrameView {
    index: usize,
    timestamp: f64,
}

#[derive(Debug, Serialize)]
struct FrameList {
    items: Vec<FrameView>,
}

/// Every frame of the recording in index order, those outside the trajectory's span too (a
/// time scrubber needs each frame's time; a drive has a few thousand).
async fn frame_list(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<FrameList>, ApiError> {
    let input = load(&state, &id).await?;
    let items = input
        .frames
        .iter()
        .map(|f| FrameView {
            index: f.index,
            timestamp: f.timestamp,
        })
        .collect();
    Ok(AppJson(FrameList { items }))
}

/// Poses of a trajectory answered at most: enough to draw an hour's drive on a map.
const MAX_TRAJECTORY_POINTS: usize = 2000;

#[derive(Debug, Serialize)]
struct PathPoint {
    t: f64,
    x: f64,
    y: f64,
}

#[derive(Debug, Serialize)]
struct PathList {
    items: Vec<PathPoint>,
}

/// The robot's path in `world` (`base_link`'s x, y), evenly thinned to at most
/// [`MAX_TRAJECTORY_POINTS`] poses with both ends kept.
async fn trajectory(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<PathList>, ApiError> {
    let input = load(&state, &id).await?;
    let path =
        off_runtime(move || views::robot_path(&input, MAX_TRAJECTORY_POINTS).map_err(view_error))
            .await?;
    let items = path
        .into_iter()
        .map(|[t, x, y]| PathPoint { t, x, y })
        .collect();
    Ok(AppJson(PathList { items }))
}

/// The camera image as uploaded (JPEG or PNG, by its magic bytes).
async fn frame_image(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
) -> Result<Response, ApiError> {
    let input = load(&state, &id).await?;
    let frame = input.frames.get(index).ok_or_else(|| ApiError::NotFound {
        kind: "frame",
        id: index.to_string(),
    })?;
    let bytes = tokio::fs::read(&frame.path).await.map_err(|source| {
        ApiError::from(crate::store::StoreError::Io {
            path: frame.path.display().to_string(),
            source,
        })
    })?;
    // Validation decoded every frame as JPEG or PNG at upload.
    let media_type = if bytes.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        "image/jpeg"
    };
    Ok(([(header::CONTENT_TYPE, media_type)], bytes).into_response())
}

/// The clip's sound, the mono mix the method hears, as 16-bit PCM WAV at the recording's rate.
async fn clip_wav(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    AppQuery(query): AppQuery<SpectrogramQuery>,
) -> Result<Response, ApiError> {
    let (input, clip_seconds) = load_clip(&state, &id, &query).await?;
    let bytes = off_runtime(move || {
        let clip = views::clip_audio(&input, index, clip_seconds).map_err(view_error)?;
        encode_mono_pcm16(clip.sample_rate, &clip.samples)
            .map_err(|e| ApiError::internal("wav-encode", e))
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "audio/wav")], bytes).into_response())
}

pub(super) fn view_error(e: ViewError) -> ApiError {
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
        ViewError::NoPatch(_) => {
            ApiError::unprocessable("no-patch", e.to_string(), Location::default())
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

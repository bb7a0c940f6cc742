//! `/v1/segmentation-models` and `/v1/segment`: the self-supervised segmentation network's
//! versions, the contract's masks of any stored recording's frames, and masks of an image a
//! client sends with its camera calibration. A model is loaded once and shared; inference
//! runs on the blocking pool, off the async runtime.

use std::sync::{Arc, Mutex};

use axum::extract::{Multipart, Path, State};
use axum::http::{header, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use serde::Deserialize;

use super::auth::{Authorized, Read};
use super::limits::Compute;
use super::models::{list_models, model_row, ListQuery, ModelView};
use super::recordings::Page;
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::cache::SharedLru;
use crate::geometry::BevGrid;
use crate::preprocess::views::{
    recording_ground_sample, warp_frame, ViewError, GROUND_COLOR_FRAMES,
};
use crate::recording::manifest::CameraSpec;
use crate::segmentation::{
    color_png, confidence_png, mask_png, Prediction, SegmentationError, SegmentationModel,
};
use crate::service::AppState;
use crate::store::models::{ModelKind, ModelRow};
use crate::store::recordings;
use crate::vision::{BevImage, BevWarp, ColorGains};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/v1/segmentation-models",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/segmentation-models/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/segmentation-models/{id}/masks",
        body: BodyKind::Small,
        compute: Compute::Inference,
        handler: |f| on(f, masks),
    },
    RouteSpec {
        method: Method::POST,
        path: "/v1/segment",
        body: BodyKind::Image,
        compute: Compute::Inference,
        handler: |f| on(f, segment),
    },
];

/// Models held in memory (loading one reads its weights from disk).
const CACHED_MODELS: usize = 3;

/// Loaded models by id; a few stay in memory.
#[derive(Debug)]
pub struct SegModelCache(SharedLru<Arc<Mutex<SegmentationModel>>>);

impl Default for SegModelCache {
    fn default() -> Self {
        Self(SharedLru::new(CACHED_MODELS))
    }
}

/// Gains (color constancy) held in memory: measuring one warps and predicts 64 frames.
const CACHED_RECORDING_GAINS: usize = 256;

/// The color-constancy gains of each (model, recording) pair a mask was asked for: measuring
/// them predicts the recording's ground sample. A stored model and recording never change,
/// so an entry never goes stale.
#[derive(Debug)]
pub struct RecordingGainsCache(SharedLru<ColorGains>);

impl Default for RecordingGainsCache {
    fn default() -> Self {
        Self(SharedLru::new(CACHED_RECORDING_GAINS))
    }
}

/// Why a mask's gains could not be measured.
#[derive(Debug, thiserror::Error)]
enum GainsError {
    #[error(transparent)]
    View(#[from] ViewError),
    #[error(transparent)]
    Model(SegmentationError),
}

/// The version's network, from the cache or loaded from its folder on the blocking pool.
async fn loaded_model(
    state: &AppState,
    row: &ModelRow,
) -> Result<Arc<Mutex<SegmentationModel>>, ApiError> {
    if let Some(model) = state.seg_models.0.get(&row.id) {
        return Ok(model);
    }
    let dir = state.data_dir.root().join(&row.path);
    let device = state.device;
    let model = tokio::task::spawn_blocking(move || {
        SegmentationModel::load(&dir, device).map(SegmentationModel::into_inference)
    })
    .await
    .map_err(|e| ApiError::internal("model-join", e))?
    .map_err(|e| ApiError::internal("model-load", e))?;
    let model = Arc::new(Mutex::new(model));
    state.seg_models.0.put(&row.id, Arc::clone(&model));
    Ok(model)
}

async fn list(
    _: Authorized<Read>,
    State(state): State<AppState>,
    AppQuery(query): AppQuery<ListQuery>,
) -> Result<AppJson<Page<ModelView>>, ApiError> {
    Ok(AppJson(
        list_models(&state, ModelKind::Segmentation, &query).await?,
    ))
}

async fn get(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<ModelView>, ApiError> {
    let row = model_row(&state, ModelKind::Segmentation, &id).await?;
    Ok(AppJson(ModelView::new(&state, row, true)))
}

/// What a mask call answers with.
#[derive(Debug, Clone, Copy, PartialEq)]
enum MaskFormat {
    /// The contract's 8-bit grey class mask.
    Classes,
    /// The classes' colors over the BEV image, for people.
    Color,
    /// Max softmax per pixel, 0–255.
    Confidence,
}

fn mask_format(value: Option<&str>) -> Result<MaskFormat, ApiError> {
    match value {
        None | Some("classes") => Ok(MaskFormat::Classes),
        Some("color") => Ok(MaskFormat::Color),
        Some("confidence") => Ok(MaskFormat::Confidence),
        Some(other) => Err(ApiError::unprocessable(
            "invalid-parameter",
            format!("format must be classes, color or confidence, found {other:?}"),
            Location::field("format"),
        )),
    }
}

/// Runs the model on a warped frame scaled by `gains` and encodes the answer (the color
/// overlay over the frame as recorded), on the blocking pool.
async fn predict_png(
    model: Arc<Mutex<SegmentationModel>>,
    bev: BevImage,
    gains: ColorGains,
    format: MaskFormat,
) -> Result<Response, ApiError> {
    let bytes = tokio::task::spawn_blocking(move || {
        let model = model.lock().unwrap_or_else(|p| p.into_inner());
        let prediction: Prediction = model.predict(&gains.applied(&bev.rgb), &bev.visible)?;
        match format {
            MaskFormat::Classes => mask_png(&prediction),
            MaskFormat::Color => color_png(&prediction, Some(&bev.rgb)),
            MaskFormat::Confidence => confidence_png(&prediction),
        }
    })
    .await
    .map_err(|e| ApiError::internal("segment-join", e))?
    .map_err(|e| ApiError::internal("segment", e))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MasksQuery {
    recording_id: String,
    frame_index: usize,
    format: Option<String>,
}

async fn masks(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    AppQuery(query): AppQuery<MasksQuery>,
) -> Result<Response, ApiError> {
    let format = mask_format(query.format.as_deref())?;
    let row = model_row(&state, ModelKind::Segmentation, &id).await?;
    let input = recordings::recording_input(&state.db, &state.blobs, &query.recording_id)
        .await?
        .ok_or_else(|| ApiError::NotFound {
            kind: "recording",
            id: query.recording_id.clone(),
        })?;
    let frame_index = query.frame_index;
    let model = loaded_model(&state, &row).await?;
    let cache = Arc::clone(&state.recording_gains);
    let key = format!("{}/{}", row.id, query.recording_id);
    let handle = Arc::clone(&model);
    let (bev, gains) = tokio::task::spawn_blocking(move || {
        let bev = warp_frame(&input, frame_index)?;
        let lock = || handle.lock().unwrap_or_else(|p| p.into_inner());
        if !lock().uses_color_constancy() {
            return Ok((bev, ColorGains::IDENTITY));
        }
        let gains = cache.0.get_or_try_load(&key, || {
            // Warped without the model's lock: other masks of this model need not wait.
            let sample = recording_ground_sample(&input, GROUND_COLOR_FRAMES)?;
            lock().recording_gains(&sample).map_err(GainsError::Model)
        })?;
        Ok((bev, gains))
    })
    .await
    .map_err(|e| ApiError::internal("warp-join", e))?
    .map_err(|e| match e {
        GainsError::View(ViewError::NoSuchFrame { index, .. }) => ApiError::NotFound {
            kind: "frame",
            id: index.to_string(),
        },
        GainsError::View(other) => ApiError::internal("frame-read", other),
        GainsError::Model(e) => ApiError::internal("color-gains", e),
    })?;
    predict_png(model, bev, gains, format).await
}

fn invalid_part(part: &str, detail: impl Into<String>) -> ApiError {
    ApiError::unprocessable("invalid-segment-request", detail, Location::field(part))
}

/// The parts of a `POST /v1/segment` form.
#[derive(Default)]
struct SegmentForm {
    model_id: Option<String>,
    image: Option<Vec<u8>>,
    camera: Option<Vec<u8>>,
    bev: Option<Vec<u8>>,
    format: Option<String>,
}

async fn read_form(mut multipart: Multipart) -> Result<SegmentForm, ApiError> {
    let bad = |e: axum::extract::multipart::MultipartError| ApiError::BadRequest {
        slug: "invalid-multipart",
        detail: e.body_text(),
        location: Location::default(),
    };
    let mut form = SegmentForm::default();
    while let Some(field) = multipart.next_field().await.map_err(bad)? {
        let name = field.name().unwrap_or_default().to_string();
        let bytes = field.bytes().await.map_err(bad)?.to_vec();
        let text = || String::from_utf8_lossy(&bytes).trim().to_string();
        match name.as_str() {
            "model_id" => form.model_id = Some(text()),
            "format" => form.format = Some(text()),
            "image" => form.image = Some(bytes),
            "camera" => form.camera = Some(bytes),
            "bev" => form.bev = Some(bytes),
            other => return Err(invalid_part(other, format!("unknown form part {other:?}"))),
        }
    }
    Ok(form)
}

/// Largest camera image `POST /v1/segment` decodes (a 16-megapixel frame; decoding and warping
/// cost grow with it).
pub const MAX_SEGMENT_IMAGE_PIXELS: u64 = 4096 * 4096;
/// Largest BEV grid it predicts on (the network's cost grows with it; the bundles' grids are
/// a few hundred cells a side).
pub const MAX_SEGMENT_BEV_CELLS: usize = 1024 * 1024;

/// The camera block (the manifest's `camera`), validated; errors name the field.
fn parse_camera(bytes: &[u8]) -> Result<CameraSpec, ApiError> {
    let camera: CameraSpec = serde_json::from_slice(bytes)
        .map_err(|e| invalid_part("camera", format!("camera: {e}")))?;
    camera
        .validate()
        .map_err(|e| invalid_part("camera", e.to_string()))?;
    let pixels = camera.width as u64 * camera.height as u64;
    if pixels > MAX_SEGMENT_IMAGE_PIXELS {
        return Err(invalid_part(
            "camera.width",
            format!(
                "camera: {}×{} is {pixels} pixels; /v1/segment takes at most \
                 {MAX_SEGMENT_IMAGE_PIXELS}",
                camera.width, camera.height
            ),
        ));
    }
    Ok(camera)
}

/// Refuses BEV grids past [`MAX_SEGMENT_BEV_CELLS`].
fn check_bev_size(grid: BevGrid) -> Result<BevGrid, ApiError> {
    let (w, h) = (grid.width(), grid.height());
    if w.saturating_mul(h) > MAX_SEGMENT_BEV_CELLS {
        return Err(invalid_part(
            "bev",
            format!(
                "bev: the grid is {w}×{h} cells; /v1/segment takes at most \
                 {MAX_SEGMENT_BEV_CELLS} (coarser resolution_m or a smaller extent)"
            ),
        ));
    }
    Ok(grid)
}

fn parse_bev(
    bytes: Option<&[u8]>,
    camera: &crate::geometry::CameraModel,
) -> Result<BevGrid, ApiError> {
    match bytes {
        Some(bytes) => {
            let grid: BevGrid = serde_json::from_slice(bytes)
                .map_err(|e| invalid_part("bev", format!("bev: {e}")))?;
            grid.validate()
                .map_err(|e| invalid_part("bev", format!("bev: {e}")))?;
            Ok(grid)
        }
        None => BevGrid::derive_from_camera(camera).ok_or_else(|| {
            invalid_part(
                "camera",
                "the camera does not see the ground: give a bev block",
            )
        }),
    }
}

/// Decodes the image under the camera's size limits; a wrong size or corrupt data is a 422.
fn decode_image(bytes: &[u8], camera: &CameraSpec) -> Result<image::RgbImage, ApiError> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| invalid_part("image", format!("image: {e}")))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(camera.width);
    limits.max_image_height = Some(camera.height);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| invalid_part("image", format!("image: cannot decode: {e}")))?
        .into_rgb8();
    if image.dimensions() != (camera.width, camera.height) {
        return Err(invalid_part(
            "image",
            format!(
                "image is {}×{}, the camera's is {}×{}",
                image.width(),
                image.height(),
                camera.width,
                camera.height
            ),
        ));
    }
    Ok(image)
}

async fn segment(
    _: Authorized<Read>,
    State(state): State<AppState>,
    multipart: Multipart,
) -> Result<Response, ApiError> {
    let form = read_form(multipart).await?;
    let format = mask_format(form.format.as_deref())?;
    let model_id = form
        .model_id
        .ok_or_else(|| invalid_part("model_id", "the form needs a model_id part"))?;
    let image = form
        .image
        .ok_or_else(|| invalid_part("image", "the form needs an image part (PNG or JPEG)"))?;
    let camera = parse_camera(
        form.camera
            .as_deref()
            .ok_or_else(|| invalid_part("camera", "the form needs a camera part (JSON)"))?,
    )?;
    let camera_model = camera.model();
    let grid = check_bev_size(parse_bev(form.bev.as_deref(), &camera_model)?)?;
    let row = model_row(&state, ModelKind::Segmentation, &model_id).await?;
    let bev = tokio::task::spawn_blocking(move || {
        let image = decode_image(&image, &camera)?;
        BevWarp::new(&grid, &camera_model)
            .warp(&image)
            .map_err(|e| invalid_part("image", e.to_string()))
    })
    .await
    .map_err(|e| ApiError::internal("warp-join", e))??;
    let model = loaded_model(&state, &row).await?;
    // A lone frame is predicted as sent: color constancy needs a drive's worth of ground.
    predict_png(model, bev, ColorGains::IDENTITY, format).await
}

//! `/v1/datasets`: a named set of recordings with the clustering's number of classes and the
//! clip length. Creating one validates every field and that each recording exists.

use axum::extract::{Path, State};
use axum::http::{Method, StatusCode};
use axum::routing::on;
use serde::{Deserialize, Serialize};

use super::auth::{Admin, Authorized, Read};
use super::limits::Compute;
use super::recordings::{Page, PageQuery};
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::service::AppState;
use crate::store::datasets::{self as store, CreateOutcome, Dataset, NewDataset};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::POST,
        path: "/v1/datasets",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, create),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/datasets",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/datasets/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get),
    },
];

/// Defaults of the contract.
pub const DEFAULT_NUM_CLASSES: u32 = 5;
pub const DEFAULT_CLIP_SECONDS: f64 = 0.5;
/// K of the clustering.
pub const NUM_CLASSES_RANGE: std::ops::RangeInclusive<u32> = 2..=64;
/// Shorter clips hold too little of the wheel's sound for an STFT; longer ones blur terrain changes.
pub const CLIP_SECONDS_RANGE: std::ops::RangeInclusive<f64> = 0.05..=10.0;
const MAX_NAME_CHARS: usize = 200;
const MAX_RECORDINGS: usize = 10_000;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateDataset {
    pub name: String,
    pub recording_ids: Vec<String>,
    pub num_classes: Option<u32>,
    pub clip_seconds: Option<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct DatasetView {
    pub id: String,
    pub name: String,
    pub recording_ids: Vec<String>,
    pub num_classes: i64,
    pub clip_seconds: f64,
    pub created_at: String,
}

impl From<Dataset> for DatasetView {
    fn from(d: Dataset) -> Self {
        Self {
            id: d.row.id,
            name: d.row.name,
            recording_ids: d.recording_ids,
            num_classes: d.row.num_classes,
            clip_seconds: d.row.clip_seconds,
            created_at: d.row.created_at,
        }
    }
}

fn invalid(field: impl Into<String>, detail: impl Into<String>) -> ApiError {
    ApiError::unprocessable("invalid-dataset", detail, Location::field(field))
}

/// One error per bad field, first in field order.
fn check(request: CreateDataset) -> Result<NewDataset, ApiError> {
    let name = request.name.trim().to_string();
    if name.is_empty() || name.chars().count() > MAX_NAME_CHARS {
        return Err(invalid(
            "name",
            format!("name must be 1 to {MAX_NAME_CHARS} characters"),
        ));
    }
    if request.recording_ids.is_empty() || request.recording_ids.len() > MAX_RECORDINGS {
        return Err(invalid(
            "recording_ids",
            format!("recording_ids must list 1 to {MAX_RECORDINGS} recordings"),
        ));
    }
    for (i, id) in request.recording_ids.iter().enumerate() {
        if request.recording_ids[..i].contains(id) {
            return Err(invalid(
                format!("recording_ids[{i}]"),
                format!("recording {id} is listed twice"),
            ));
        }
    }
    let num_classes = request.num_classes.unwrap_or(DEFAULT_NUM_CLASSES);
    if !NUM_CLASSES_RANGE.contains(&num_classes) {
        return Err(invalid(
            "num_classes",
            format!(
                "num_classes must be in {}..={}, found {num_classes}",
                NUM_CLASSES_RANGE.start(),
                NUM_CLASSES_RANGE.end()
            ),
        ));
    }
    let clip_seconds = request.clip_seconds.unwrap_or(DEFAULT_CLIP_SECONDS);
    if !CLIP_SECONDS_RANGE.contains(&clip_seconds) {
        return Err(invalid(
            "clip_seconds",
            format!(
                "clip_seconds must be in [{}, {}] s, found {clip_seconds}",
                CLIP_SECONDS_RANGE.start(),
                CLIP_SECONDS_RANGE.end()
            ),
        ));
    }
    Ok(NewDataset {
        name,
        recording_ids: request.recording_ids,
        num_classes,
        clip_seconds,
    })
}

#[derive(Debug, Serialize)]
struct Created {
    id: String,
}

async fn create(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    AppJson(request): AppJson<CreateDataset>,
) -> Result<(StatusCode, AppJson<Created>), ApiError> {
    let new = check(request)?;
    match store::create(&state.db, &new).await? {
        CreateOutcome::Created(dataset) => {
            Ok((StatusCode::CREATED, AppJson(Created { id: dataset.row.id })))
        }
        CreateOutcome::UnknownRecording { index, id } => Err(ApiError::unprocessable(
            "unknown-recording",
            format!("no recording with id {id:?}"),
            Location::field(format!("recording_ids[{index}]")),
        )),
    }
}

async fn list(
    _: Authorized<Read>,
    State(state): State<AppState>,
    AppQuery(query): AppQuery<PageQuery>,
) -> Result<AppJson<Page<DatasetView>>, ApiError> {
    let (after, limit) = query.bounds()?;
    let page = store::list(&state.db, after, limit).await?;
    Ok(AppJson(Page::from_store(page.map(DatasetView::from))))
}

async fn get(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<DatasetView>, ApiError> {
    let dataset = store::get(&state.db, &id)
        .await?
        .ok_or(ApiError::NotFound {
            kind: "dataset",
            id,
        })?;
    Ok(AppJson(dataset.into()))
}

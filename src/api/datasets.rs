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
use crate::clustering::k_choice::KCriterion;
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
    RouteSpec {
        method: Method::PATCH,
        path: "/v1/datasets/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, patch),
    },
];

/// `PATCH /v1/datasets/{id}`: the settings a dataset may change after creation (its
/// recordings and K stay what its trainings were made with).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchDataset {
    pub auto_adapt: bool,
}

/// Defaults of the contract.
pub const DEFAULT_NUM_CLASSES: u32 = 5;
pub const DEFAULT_CLIP_SECONDS: f64 = 0.5;
/// K of the clustering.
pub const NUM_CLASSES_RANGE: std::ops::RangeInclusive<u32> = 2..=64;
/// Shorter clips hold too little of the wheel's sound for an STFT; longer ones blur terrain changes.
pub const CLIP_SECONDS_RANGE: std::ops::RangeInclusive<f64> = 0.05..=10.0;
const MAX_NAME_CHARS: usize = 200;
const MAX_RECORDINGS: usize = 10_000;

/// The word that leaves K to the data.
const AUTO: &str = "auto";

/// `num_classes`: a K, or `"auto"` (chosen from the audio embeddings, issue 17).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum NumClasses {
    Count(i64),
    Word(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateDataset {
    pub name: String,
    pub recording_ids: Vec<String>,
    pub num_classes: Option<NumClasses>,
    /// With `"num_classes": "auto"`: `silhouette` (the default) or `prediction_strength`.
    pub k_criterion: Option<String>,
    pub clip_seconds: Option<f64>,
    /// Whether recordings uploaded with `?dataset_id=` start an `adapt` job (default true).
    pub auto_adapt: Option<bool>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct DatasetView {
    pub id: String,
    pub name: String,
    pub recording_ids: Vec<String>,
    pub num_classes: NumClasses,
    /// How K is chosen when `num_classes` is `"auto"`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub k_criterion: Option<String>,
    pub clip_seconds: f64,
    pub auto_adapt: bool,
    pub created_at: String,
}

impl From<Dataset> for DatasetView {
    fn from(d: Dataset) -> Self {
        let num_classes = match d.row.k_criterion {
            None => NumClasses::Count(d.row.num_classes),
            Some(_) => NumClasses::Word(AUTO.into()),
        };
        Self {
            id: d.row.id,
            name: d.row.name,
            recording_ids: d.recording_ids,
            num_classes,
            k_criterion: d.row.k_criterion,
            clip_seconds: d.row.clip_seconds,
            auto_adapt: d.row.auto_adapt,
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
    let (num_classes, k_criterion) = classes(request.num_classes, request.k_criterion)?;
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
        k_criterion,
        auto_adapt: request.auto_adapt.unwrap_or(true),
    })
}

/// The stored K and criterion of `num_classes` and `k_criterion`: a K in range, or `"auto"`
/// with a known criterion (the visual clusters that form triplets then keep the default K).
fn classes(
    num_classes: Option<NumClasses>,
    k_criterion: Option<String>,
) -> Result<(u32, Option<KCriterion>), ApiError> {
    let range_error = |found: &dyn std::fmt::Display| {
        invalid(
            "num_classes",
            format!(
                "num_classes must be in {}..={} or \"{AUTO}\", found {found}",
                NUM_CLASSES_RANGE.start(),
                NUM_CLASSES_RANGE.end()
            ),
        )
    };
    match num_classes {
        Some(NumClasses::Word(word)) if word == AUTO => {
            let criterion = match k_criterion {
                None => KCriterion::Silhouette,
                Some(name) => name
                    .parse()
                    .map_err(|e: String| invalid("k_criterion", e))?,
            };
            Ok((DEFAULT_NUM_CLASSES, Some(criterion)))
        }
        Some(NumClasses::Word(word)) => Err(range_error(&format!("{word:?}"))),
        given => {
            if k_criterion.is_some() {
                return Err(invalid(
                    "k_criterion",
                    format!("k_criterion goes with \"num_classes\": \"{AUTO}\""),
                ));
            }
            let k = match given {
                Some(NumClasses::Count(k)) => k,
                _ => i64::from(DEFAULT_NUM_CLASSES),
            };
            match u32::try_from(k) {
                Ok(k) if NUM_CLASSES_RANGE.contains(&k) => Ok((k, None)),
                _ => Err(range_error(&k)),
            }
        }
    }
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

async fn patch(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    AppJson(body): AppJson<PatchDataset>,
) -> Result<AppJson<DatasetView>, ApiError> {
    let dataset = store::set_auto_adapt(&state.db, &id, body.auto_adapt).await?;
    found(dataset, id)
}

/// The dataset as served, or the 404 naming `id`.
fn found(dataset: Option<Dataset>, id: String) -> Result<AppJson<DatasetView>, ApiError> {
    let dataset = dataset.ok_or(ApiError::NotFound {
        kind: "dataset",
        id,
    })?;
    Ok(AppJson(dataset.into()))
}

async fn get(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<DatasetView>, ApiError> {
    let dataset = store::get(&state.db, &id).await?;
    found(dataset, id)
}

//! `GET /v1/clusterings/{id}/points`: the embedding scatter as data, for an interactive plot.
//! Each clip's audio embedding on the first two principal components of the clustering's
//! embeddings (the projection `scatter.png` draws, [`pca_2d`]), with its recording, clip and
//! cluster, and whether a terrain patch of it can be shown (`.../clips/{index}/patch.png`).

use std::collections::HashMap;

use axum::extract::{Path, State};
use axum::http::Method;
use axum::routing::on;
use serde::{Deserialize, Serialize};

use super::auth::{Authorized, Read};
use super::limits::Compute;
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::clustering::scatter::pca_2d;
use crate::preprocess::views::PatchFinder;
use crate::preprocess::{PreprocessParams, RecordingInput};
use crate::service::AppState;
use crate::store::models::{
    self as store, AssignmentRow, ClusteringRow, ModelKind, EMBEDDINGS_FILE,
};
use crate::store::{datasets, recordings};

pub const ROUTES: &[RouteSpec] = &[RouteSpec {
    method: Method::GET,
    path: "/v1/clusterings/{id}/points",
    body: BodyKind::Small,
    compute: Compute::Light,
    handler: |f| on(f, points),
}];

/// Points answered when `limit` is absent, and at most: a plot of more is a blur, and each
/// costs a patch lookup.
const DEFAULT_POINTS: usize = 5000;
const MAX_POINTS: usize = 20_000;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PointsQuery {
    limit: Option<usize>,
}

impl PointsQuery {
    fn limit(&self) -> Result<usize, ApiError> {
        let limit = self.limit.unwrap_or(DEFAULT_POINTS);
        if (1..=MAX_POINTS).contains(&limit) {
            Ok(limit)
        } else {
            Err(ApiError::BadRequest {
                slug: "invalid-query",
                detail: format!("limit must be in 1..={MAX_POINTS}"),
                location: Location::field("limit"),
            })
        }
    }
}

#[derive(Debug, Serialize)]
struct Point {
    recording_id: String,
    clip_index: i64,
    cluster: i64,
    x: f64,
    y: f64,
    /// Whether a frame saw the clip's ground whole before the wheel reached it.
    patch: bool,
}

#[derive(Debug, Serialize)]
struct Points {
    clustering_id: String,
    /// Clips in the clustering; `items` holds every one, or an even thinning to `limit`.
    total: usize,
    /// The clip length of the clustering's dataset: the `clip_seconds` of its clips' views.
    clip_seconds: f64,
    /// The side of the patches its audio model's triplets were drawn from: the
    /// `patch_side_m` of `patch.png`.
    patch_side_m: f64,
    items: Vec<Point>,
}

async fn points(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    AppQuery(query): AppQuery<PointsQuery>,
) -> Result<AppJson<Points>, ApiError> {
    let limit = query.limit()?;
    Ok(AppJson(clustering_points(&state, id, limit).await?))
}

/// The points of clustering `id`, at most `limit` of them.
async fn clustering_points(state: &AppState, id: String, limit: usize) -> Result<Points, ApiError> {
    let row = store::get_clustering(&state.db, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound {
            kind: "clustering",
            id: id.clone(),
        })?;
    let rows = store::assignments(&state.db, &id, None).await?;
    let clip_seconds = clip_seconds(state, &row).await?;
    let patch_side_m = patch_side_m(state, &row).await?;
    let total = rows.len();
    let chosen = thin(total, limit);
    let inputs = recording_inputs(state, chosen.iter().map(|&i| &rows[i])).await?;
    let path = state.data_dir.root().join(&row.path).join(EMBEDDINGS_FILE);
    let items = super::views::off_runtime(move || {
        let xy = project(&path, rows.len())?;
        let mut patches = PatchLookup::new(&inputs, clip_seconds, patch_side_m);
        chosen
            .into_iter()
            .map(|i| point(&rows[i], xy[i], &mut patches))
            .collect::<Result<Vec<_>, ApiError>>()
    })
    .await?;
    Ok(Points {
        clustering_id: id,
        total,
        clip_seconds,
        patch_side_m,
        items,
    })
}

fn point(
    a: &AssignmentRow,
    [x, y]: [f64; 2],
    patches: &mut PatchLookup<'_>,
) -> Result<Point, ApiError> {
    Ok(Point {
        patch: patches.has_patch(a)?,
        recording_id: a.recording_id.clone(),
        clip_index: a.clip_index,
        cluster: a.cluster,
        x,
        y,
    })
}

/// The `rows` stored embeddings on their first two principal components, one per row.
fn project(path: &std::path::Path, rows: usize) -> Result<Vec<[f64; 2]>, ApiError> {
    if rows == 0 {
        return Ok(Vec::new());
    }
    let xy = pca_2d(&store::read_embeddings(path, rows)?);
    // pca_2d drops what it cannot project: a point short would shift every later one.
    if xy.len() != rows {
        return Err(ApiError::internal(
            "points-projection",
            format!("{}: {} of {rows} rows projected", path.display(), xy.len()),
        ));
    }
    Ok(xy)
}

/// Indices of `limit` of `total` rows spread evenly (all of them when they fit).
fn thin(total: usize, limit: usize) -> Vec<usize> {
    let step = total.div_ceil(limit.max(1)).max(1);
    (0..total).step_by(step).collect()
}

/// The dataset's clip length, which its clusterings' clips were cut with; 0.5 s (the
/// contract's default) when the clustering names no dataset.
async fn clip_seconds(state: &AppState, row: &ClusteringRow) -> Result<f64, ApiError> {
    let Some(dataset_id) = &row.dataset_id else {
        return Ok(0.5);
    };
    Ok(datasets::get(&state.db, dataset_id)
        .await?
        .map_or(0.5, |d| d.row.clip_seconds))
}

/// The patch side the clustering's audio model was prepared with (its `config_json`'s
/// preprocessing); preprocessing's default when the clustering names no audio model.
async fn patch_side_m(state: &AppState, row: &ClusteringRow) -> Result<f64, ApiError> {
    let default = PreprocessParams::default().patch_side_m;
    let Some(model_id) = &row.audio_model_id else {
        return Ok(default);
    };
    let Some(model) = store::get_model(&state.db, ModelKind::Audio, model_id).await? else {
        return Ok(default);
    };
    let config: serde_json::Value = serde_json::from_str(&model.config_json)
        .map_err(|e| ApiError::internal("audio-model-config", e))?;
    Ok(config
        .pointer("/preprocess/patch_side_m")
        .and_then(serde_json::Value::as_f64)
        .unwrap_or(default))
}

/// The stored files of each recording the rows name (once each); a recording gone since has
/// none, and so no patches.
async fn recording_inputs<'a>(
    state: &AppState,
    rows: impl Iterator<Item = &'a AssignmentRow>,
) -> Result<HashMap<String, Option<RecordingInput>>, ApiError> {
    let mut inputs = HashMap::new();
    for a in rows {
        if !inputs.contains_key(&a.recording_id) {
            let input =
                recordings::recording_input(&state.db, &state.blobs, &a.recording_id).await?;
            inputs.insert(a.recording_id.clone(), input);
        }
    }
    Ok(inputs)
}

/// Patch lookups over several recordings, each recording's [`PatchFinder`] built once.
struct PatchLookup<'a> {
    inputs: &'a HashMap<String, Option<RecordingInput>>,
    clip_seconds: f64,
    side_m: f64,
    finders: HashMap<String, PatchFinder>,
}

impl<'a> PatchLookup<'a> {
    fn new(
        inputs: &'a HashMap<String, Option<RecordingInput>>,
        clip_seconds: f64,
        side_m: f64,
    ) -> Self {
        Self {
            inputs,
            clip_seconds,
            side_m,
            finders: HashMap::new(),
        }
    }

    fn has_patch(&mut self, a: &AssignmentRow) -> Result<bool, ApiError> {
        let Some(Some(input)) = self.inputs.get(&a.recording_id) else {
            return Ok(false);
        };
        if !self.finders.contains_key(&a.recording_id) {
            let finder =
                PatchFinder::new(input, self.clip_seconds).map_err(super::views::view_error)?;
            self.finders.insert(a.recording_id.clone(), finder);
        }
        let finder = &self.finders[&a.recording_id];
        let Ok(index) = usize::try_from(a.clip_index) else {
            return Ok(false);
        };
        if index >= finder.clip_count() {
            return Ok(false);
        }
        Ok(finder
            .window(input, index, self.side_m)
            .map_err(super::views::view_error)?
            .is_some())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_spreads_evenly_and_keeps_small_sets_whole() {
        assert_eq!(thin(5, 10), vec![0, 1, 2, 3, 4]);
        assert_eq!(thin(10, 5), vec![0, 2, 4, 6, 8]);
        assert_eq!(thin(10, 3), vec![0, 4, 8]);
        assert!(thin(0, 5).is_empty());
    }
}

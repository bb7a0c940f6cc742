//! `/v1/maps`: the fused terrain maps. The contract's metadata and grey class raster, and for
//! people and robots a color picture and a nav2 `map_server` pair (YAML + PGM) of the cost
//! raster for costs given in the query. The drawing is in [`crate::mapping::export`].

use std::io::Cursor;
use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::{header, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::auth::{Authorized, Read};
use super::limits::Compute;
use super::recordings::{Page, PageQuery};
use super::routes::{class_names, cost_table, map_clustering};
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::mapping::export::{class_color, color_image, nav2_pgm, nav2_yaml, UNKNOWN_COLOR};
use crate::mapping::Nav2Mode;
use crate::planning::{ClassGrid, CostTable};
use crate::service::AppState;
use crate::store::maps::{self as store, MapRow, CLASSES_PNG, CONFIDENCE_PNG, OBSERVATIONS_PNG};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/classes.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, classes_png),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/confidence.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, confidence_png),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/observations.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, observations_png),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/color.png",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, color_png),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/nav2.yaml",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, nav2_yaml_file),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/maps/{id}/nav2.pgm",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, nav2_pgm_file),
    },
];

/// A map's metadata: the contract's fields, then lineage and figures.
#[derive(Debug, Serialize, Deserialize)]
pub struct MapView {
    pub id: String,
    pub resolution: f64,
    pub origin: [f64; 2],
    pub width: i64,
    pub height: i64,
    pub num_classes: i64,
    pub fusion: String,
    pub dataset_id: Option<String>,
    pub segmentation_model_id: Option<String>,
    pub job_id: Option<String>,
    pub metrics: serde_json::Value,
    pub created_at: String,
}

impl From<MapRow> for MapView {
    fn from(row: MapRow) -> Self {
        let metrics = row.metrics();
        Self {
            id: row.id,
            resolution: row.resolution,
            origin: [row.origin_x, row.origin_y],
            width: row.width,
            height: row.height,
            num_classes: row.num_classes,
            fusion: row.fusion,
            dataset_id: row.dataset_id,
            segmentation_model_id: row.segmentation_model_id,
            job_id: row.job_id,
            metrics,
            created_at: row.created_at,
        }
    }
}

/// `GET /v1/maps/{id}`: the metadata and the legend of `color.png` (the classes' colors and
/// names), so that a picture of the map can be read without knowing the palette.
#[derive(Debug, Serialize)]
pub struct MapDetail {
    #[serde(flatten)]
    pub map: MapView,
    pub classes: Vec<ClassLegend>,
    /// `#rrggbb` of cells with no class.
    pub unknown_color: String,
    /// The clustering whose classes these are, and the traversal costs a person set for them.
    pub clustering_id: Option<String>,
    pub costs: Option<crate::store::models::ClusterCosts>,
}

#[derive(Debug, Serialize)]
pub struct ClassLegend {
    pub index: u8,
    /// The clustering's name for the class, when a person gave one.
    pub name: Option<String>,
    /// `#rrggbb` in `color.png`.
    pub color: String,
}

fn hex_color([r, g, b]: [u8; 3]) -> String {
    format!("#{r:02x}{g:02x}{b:02x}")
}

/// Class indices 0..K: the class raster is 8-bit with 255 for unknown, so at most 255.
fn class_indices(num_classes: i64) -> std::ops::Range<u8> {
    0..num_classes.clamp(0, 255) as u8
}

fn legend(num_classes: i64, names: &[Option<String>]) -> Vec<ClassLegend> {
    class_indices(num_classes)
        .map(|index| ClassLegend {
            index,
            name: names.get(usize::from(index)).cloned().flatten(),
            color: hex_color(class_color(index)),
        })
        .collect()
}

/// `#rrggbb` of classes 0..K in `color.png`, so that every picture of a clustering's classes
/// (maps, the dashboard's strips and masks) gives a class one color.
pub(super) fn class_colors(num_classes: i64) -> Vec<String> {
    class_indices(num_classes)
        .map(|c| hex_color(class_color(c)))
        .collect()
}

/// `?mode=&image=` of `nav2.yaml`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct YamlQuery {
    mode: Option<String>,
    /// The PGM's file name written into the YAML (`nav2.pgm` unless given).
    image: Option<String>,
}

/// `?costs=&mode=` of `nav2.pgm`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PgmQuery {
    /// `KEY:COST,...`, keys as in `POST /v1/routes`, `null` for impassable.
    costs: Option<String>,
    mode: Option<String>,
}

/// The map's row, or a 404.
pub(super) async fn load_row(state: &AppState, id: &str) -> Result<MapRow, ApiError> {
    store::get(&state.db, id)
        .await?
        .ok_or_else(|| ApiError::NotFound {
            kind: "map",
            id: id.to_string(),
        })
}

/// The map's raster through the cache, decoded on a blocking thread on a miss.
pub(super) async fn load_grid(state: &AppState, row: &MapRow) -> Result<Arc<ClassGrid>, ApiError> {
    let (cache, root, row) = (
        Arc::clone(&state.map_cache),
        state.data_dir.root().to_path_buf(),
        row.clone(),
    );
    let grid = tokio::task::spawn_blocking(move || cache.get_or_load(&root, &row))
        .await
        .map_err(|e| ApiError::internal("map-load-join", e))??;
    Ok(grid)
}

/// Encodes a picture as PNG on a blocking thread.
pub(super) async fn png_response(image: RgbImage) -> Result<Response, ApiError> {
    let bytes = tokio::task::spawn_blocking(move || {
        let mut bytes = Vec::new();
        image
            .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
            .map(|_| bytes)
    })
    .await
    .map_err(|e| ApiError::internal("png-join", e))?
    .map_err(|e| ApiError::internal("png-encode", e))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

async fn list(
    _: Authorized<Read>,
    State(state): State<AppState>,
    AppQuery(query): AppQuery<PageQuery>,
) -> Result<AppJson<Page<MapView>>, ApiError> {
    let (after, limit) = query.bounds()?;
    let page = store::list(&state.db, after, limit).await?;
    Ok(AppJson(Page::from_store(page.map(MapView::from))))
}

async fn get(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<MapDetail>, ApiError> {
    let row = load_row(&state, &id).await?;
    let clustering = map_clustering(&state, &row).await?;
    let names = clustering.as_ref().map(|c| c.names()).unwrap_or_default();
    Ok(AppJson(MapDetail {
        classes: legend(row.num_classes, &names),
        unknown_color: hex_color(UNKNOWN_COLOR),
        costs: clustering.as_ref().and_then(|c| c.costs()),
        clustering_id: clustering.map(|c| c.id),
        map: row.into(),
    }))
}

/// The stored PNG as it is: it is the contract's raster already.
async fn classes_png(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    stored_png(&state, &id, CLASSES_PNG).await
}

/// Per-cell confidence, 8-bit grey (value / 255), 0 where unknown.
async fn confidence_png(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    stored_png(&state, &id, CONFIDENCE_PNG).await
}

/// Per-cell counts of the BEV pixels that voted, 16-bit grey.
async fn observations_png(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    stored_png(&state, &id, OBSERVATIONS_PNG).await
}

/// One of the map folder's PNG layers as stored; a map stored before the evidence layers
/// existed has none of them (404 naming the rebuild).
async fn stored_png(state: &AppState, id: &str, name: &'static str) -> Result<Response, ApiError> {
    let row = load_row(state, id).await?;
    let path = state.data_dir.root().join(&row.path).join(name);
    let bytes = match tokio::fs::read(&path).await {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && name != CLASSES_PNG => {
            return Err(ApiError::NotFound {
                kind: "layer of this map (built before maps kept it; build the map again)",
                id: format!("{id}/{name}"),
            })
        }
        Err(source) => {
            return Err(ApiError::from(crate::store::StoreError::Io {
                path: path.display().to_string(),
                source,
            }))
        }
    };
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

async fn color_png(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let row = load_row(&state, &id).await?;
    let grid = load_grid(&state, &row).await?;
    let image = tokio::task::spawn_blocking(move || color_image(&grid))
        .await
        .map_err(|e| ApiError::internal("render-join", e))?;
    png_response(image).await
}

fn invalid_query(field: &'static str, detail: String) -> ApiError {
    ApiError::unprocessable("invalid-parameter", detail, Location::field(field))
}

fn nav2_mode(value: Option<&str>) -> Result<Nav2Mode, ApiError> {
    match value {
        None | Some("scale") => Ok(Nav2Mode::Scale),
        Some("trinary") => Ok(Nav2Mode::Trinary),
        Some(other) => Err(invalid_query(
            "mode",
            format!("unknown mode {other:?}; use \"scale\" or \"trinary\""),
        )),
    }
}

/// A plain file name, safe to write into YAML unquoted.
fn image_name(value: Option<&str>) -> Result<String, ApiError> {
    let name = value.unwrap_or("nav2.pgm");
    let plain = !name.is_empty()
        && name.len() <= 200
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if plain {
        Ok(name.to_string())
    } else {
        Err(invalid_query(
            "image",
            format!("image {name:?} must be a file name of letters, digits, '.', '_' and '-'"),
        ))
    }
}

/// Parses `KEY:COST,KEY:COST` (`null` for impassable) into (key, cost) pairs.
fn parse_costs(text: &str) -> Result<Vec<(String, Option<f64>)>, ApiError> {
    let mut entries = Vec::new();
    for item in text.split(',').filter(|s| !s.trim().is_empty()) {
        let (key, value) = item
            .rsplit_once(':')
            .ok_or_else(|| invalid_query("costs", format!("{item:?} is not KEY:COST")))?;
        let cost = match value.trim() {
            "null" => None,
            number => Some(number.parse::<f64>().map_err(|_| {
                ApiError::unprocessable(
                    "invalid-cost",
                    format!("costs.{key}: {number:?} is not a number or null"),
                    Location::field(format!("costs.{}", key.trim())),
                )
            })?),
        };
        entries.push((key.trim().to_string(), cost));
    }
    Ok(entries)
}

async fn nav2_yaml_file(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    AppQuery(query): AppQuery<YamlQuery>,
) -> Result<Response, ApiError> {
    let mode = nav2_mode(query.mode.as_deref())?;
    let image = image_name(query.image.as_deref())?;
    let row = load_row(&state, &id).await?;
    let yaml = nav2_yaml(&row.georef(), &image, mode);
    Ok(([(header::CONTENT_TYPE, "application/yaml")], yaml).into_response())
}

async fn nav2_pgm_file(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    AppQuery(query): AppQuery<PgmQuery>,
) -> Result<Response, ApiError> {
    let mode = nav2_mode(query.mode.as_deref())?;
    let entries = parse_costs(query.costs.as_deref().unwrap_or(""))?;
    let row = load_row(&state, &id).await?;
    let names = class_names(&state, &row).await?;
    let num_classes = usize::try_from(row.num_classes).unwrap_or(0);
    let costs: CostTable = cost_table(
        entries.iter().map(|(k, v)| (k.as_str(), *v)),
        num_classes,
        &names,
    )?;
    let grid = load_grid(&state, &row).await?;
    let pgm = tokio::task::spawn_blocking(move || nav2_pgm(&grid, &costs, num_classes, mode))
        .await
        .map_err(|e| ApiError::internal("render-join", e))?;
    Ok(([(header::CONTENT_TYPE, "image/x-portable-graymap")], pgm).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cost_queries_parse_keys_numbers_and_null() {
        let entries = parse_costs("0:1,1:5.5, unknown:10 ,2:null").unwrap();
        assert_eq!(
            entries,
            vec![
                ("0".to_string(), Some(1.0)),
                ("1".to_string(), Some(5.5)),
                ("unknown".to_string(), Some(10.0)),
                ("2".to_string(), None),
            ]
        );
        assert!(parse_costs("").unwrap().is_empty());
        assert_eq!(parse_costs("0").unwrap_err().status(), 422);
        assert_eq!(parse_costs("0:cheap").unwrap_err().status(), 422);
    }

    #[test]
    fn the_legend_names_each_class_in_its_palette_color() {
        let names = vec![Some("grass".to_string()), None];
        let classes = legend(3, &names);
        assert_eq!(classes.len(), 3);
        assert_eq!(classes[0].name.as_deref(), Some("grass"));
        assert_eq!(classes[1].name, None);
        assert_eq!(classes[2].name, None);
        assert_eq!(classes[0].color, "#1f77b4");
        assert_eq!(hex_color(UNKNOWN_COLOR), "#808080");
    }

    #[test]
    fn image_names_stay_plain() {
        assert_eq!(image_name(None).unwrap(), "nav2.pgm");
        assert_eq!(image_name(Some("site_a-1.pgm")).unwrap(), "site_a-1.pgm");
        for bad in ["../x.pgm", "a b", "x\nmode: trinary", "", ".hidden"] {
            assert!(image_name(Some(bad)).is_err(), "{bad:?}");
        }
    }
}

//! Fused maps: a folder under the data directory (`maps/<id>/classes.png` + `map.json`) and a
//! row that makes it findable with its lineage (dataset, segmentation model, job).
//!
//! [`save_map`] is what the `build_map` job calls; the API reads rows with [`get`] / [`list`]
//! and the raster with [`load_grid`], through a small [`MapCache`] so that route requests
//! do not decode the PNG each time.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::blobs::io_err as io_error;
use super::db::{Db, StoreError};
use super::{page_fetch_limit, DataDir, SeqPage, Sequenced};
use crate::cache::SharedLru;
use crate::mapping::export::classes_image;
use crate::mapping::{CellEvidence, FusedMap, MapParams, VoteStats};
use crate::planning::{ClassGrid, GridGeoref};

/// Format tag of `map.json`.
pub const MAP_FORMAT: &str = "terrasense-map/1";
pub const CLASSES_PNG: &str = "classes.png";
/// Per-cell confidence, 8-bit grey: round(255 × confidence), 0 where unknown.
pub const CONFIDENCE_PNG: &str = "confidence.png";
/// Per-cell observation counts, 16-bit grey (saturating at 65535).
pub const OBSERVATIONS_PNG: &str = "observations.png";
pub const MAP_JSON: &str = "map.json";
/// Maps the [`MapCache`] of the service keeps decoded.
pub const DEFAULT_CACHE_MAPS: usize = 4;

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct MapRow {
    pub seq: i64,
    pub id: String,
    pub dataset_id: Option<String>,
    pub segmentation_model_id: Option<String>,
    pub job_id: Option<String>,
    pub resolution: f64,
    pub origin_x: f64,
    pub origin_y: f64,
    pub width: i64,
    pub height: i64,
    pub num_classes: i64,
    pub fusion: String,
    pub path: String,
    pub metrics_json: String,
    pub created_at: String,
}

impl Sequenced for MapRow {
    fn seq(&self) -> i64 {
        self.seq
    }
}

impl MapRow {
    /// The raster's georeference as stored.
    pub fn georef(&self) -> GridGeoref {
        GridGeoref {
            resolution: self.resolution,
            origin: [self.origin_x, self.origin_y],
            width: usize::try_from(self.width).unwrap_or(0),
            height: usize::try_from(self.height).unwrap_or(0),
        }
    }

    /// `metrics_json` parsed; `{}` when it is not JSON (it is ours, so it always is).
    pub fn metrics(&self) -> Value {
        serde_json::from_str(&self.metrics_json).unwrap_or_else(|_| json!({}))
    }
}

/// Where a map came from; every field may be absent (a map built outside a pipeline).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapLineage {
    pub dataset_id: Option<String>,
    pub segmentation_model_id: Option<String>,
    pub job_id: Option<String>,
    /// Extra figures to keep with the map (e.g. its accuracy against a ground truth), a JSON
    /// object merged into `metrics_json` beside the vote statistics.
    pub metrics: Value,
}

/// `map.json`: what the folder holds, readable without the database.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapFile {
    pub format: String,
    pub id: String,
    pub georef: GridGeoref,
    pub num_classes: usize,
    pub params: MapParams,
    pub vote_stats: VoteStats,
}

/// `SELECT <every column> FROM maps <rest>`, as one literal (sqlx wants static SQL).
macro_rules! select_map {
    ($rest:literal) => {
        concat!(
            "SELECT seq, id, dataset_id, segmentation_model_id, job_id, resolution, origin_x, ",
            "origin_y, width, height, num_classes, fusion, path, metrics_json, created_at ",
            "FROM maps ",
            $rest
        )
    };
}

/// `maps/` under the data directory (`maps/tmp/` held folders being written before they moved
/// into each process's own temp folder; `gc` still clears it).
pub fn maps_dir(data_dir: &DataDir) -> PathBuf {
    data_dir.root().join("maps")
}

/// Writes the map's folder (into `tmp_root`, renamed into place when complete) and its row.
/// `tmp_root` is this process's temp folder of the blob store ([`super::BlobStore::tmp_dir`]):
/// on the data directory's file system, and swept once the process is gone however it died.
/// A failed insert removes the folder again.
pub async fn save_map(
    data_dir: &DataDir,
    db: &Db,
    tmp_root: &Path,
    map: &FusedMap,
    lineage: MapLineage,
) -> Result<MapRow, StoreError> {
    let id = uuid::Uuid::new_v4().to_string();
    let relative = format!("maps/{id}");
    let folder = data_dir.root().join(&relative);
    let file = MapFile {
        format: MAP_FORMAT.to_string(),
        id: id.clone(),
        georef: *map.grid.georef(),
        num_classes: map.num_classes,
        params: map.params,
        vote_stats: map.stats,
    };
    let (grid, evidence) = (map.grid.clone(), map.evidence.clone());
    let (tmp_root, target) = (tmp_root.to_path_buf(), folder.clone());
    tokio::task::spawn_blocking(move || write_folder(&grid, &evidence, &file, &tmp_root, &target))
        .await
        .map_err(|e| StoreError::Corrupt(format!("map writer panicked: {e}")))??;
    let metrics = metrics_json(map, &lineage.metrics);
    let inserted = insert(db, &id, &relative, map, &lineage, &metrics).await;
    if let Err(e) = inserted {
        let _ = std::fs::remove_dir_all(&folder);
        return Err(e);
    }
    get(db, &id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("map {id} vanished after insert")))
}

fn metrics_json(map: &FusedMap, extra: &Value) -> String {
    let mut metrics = match extra {
        Value::Object(m) => m.clone(),
        _ => serde_json::Map::new(),
    };
    metrics.insert("vote_stats".into(), json!(map.stats));
    metrics.insert("margin_m".into(), json!(map.params.margin_m));
    Value::Object(metrics).to_string()
}

async fn insert(
    db: &Db,
    id: &str,
    relative: &str,
    map: &FusedMap,
    lineage: &MapLineage,
    metrics: &str,
) -> Result<(), StoreError> {
    let g = map.grid.georef();
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO maps (id, dataset_id, segmentation_model_id, job_id, resolution, origin_x, \
         origin_y, width, height, num_classes, fusion, path, metrics_json) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13)",
    )
    .bind(id)
    .bind(&lineage.dataset_id)
    .bind(&lineage.segmentation_model_id)
    .bind(&lineage.job_id)
    .bind(g.resolution)
    .bind(g.origin[0])
    .bind(g.origin[1])
    .bind(g.width as i64)
    .bind(g.height as i64)
    .bind(map.num_classes as i64)
    .bind(map.params.fusion.as_str())
    .bind(relative)
    .bind(metrics)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Encodes an image as PNG bytes.
fn png_bytes(image: image::DynamicImage, what: &str) -> Result<Vec<u8>, StoreError> {
    let mut png = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| StoreError::Corrupt(format!("cannot encode {what}: {e}")))?;
    Ok(png)
}

/// A 16-bit grey image (observation counts).
type Gray16Image = image::ImageBuffer<image::Luma<u16>, Vec<u16>>;

/// The evidence layers as images the size of the raster.
fn evidence_images(
    grid: &ClassGrid,
    evidence: &CellEvidence,
) -> Result<(image::GrayImage, Gray16Image), StoreError> {
    let g = grid.georef();
    let (w, h) = (g.width as u32, g.height as u32);
    let bad = || StoreError::Corrupt("the map's evidence layers do not match its raster".into());
    let confidence = evidence
        .confidence
        .iter()
        .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    let observations = evidence
        .observations
        .iter()
        .map(|&n| u16::try_from(n).unwrap_or(u16::MAX))
        .collect();
    Ok((
        image::GrayImage::from_raw(w, h, confidence).ok_or_else(bad)?,
        image::ImageBuffer::from_raw(w, h, observations).ok_or_else(bad)?,
    ))
}

/// Writes `classes.png`, the evidence layers and `map.json` into a temp folder, then renames
/// it to `target`.
fn write_folder(
    grid: &ClassGrid,
    evidence: &CellEvidence,
    file: &MapFile,
    tmp_root: &Path,
    target: &Path,
) -> Result<(), StoreError> {
    let tmp = tmp_root.join(&file.id);
    std::fs::create_dir_all(&tmp).map_err(io_error(&tmp))?;
    let written = (|| {
        let (confidence, observations) = evidence_images(grid, evidence)?;
        let layers = [
            (CLASSES_PNG, classes_image(grid).into()),
            (CONFIDENCE_PNG, confidence.into()),
            (OBSERVATIONS_PNG, observations.into()),
        ];
        for (name, image) in layers {
            let png_path = tmp.join(name);
            let png = png_bytes(image, name)?;
            std::fs::write(&png_path, png).map_err(io_error(&png_path))?;
        }
        let json_path = tmp.join(MAP_JSON);
        let text = serde_json::to_vec_pretty(file)
            .map_err(|e| StoreError::Corrupt(format!("cannot encode map.json: {e}")))?;
        std::fs::write(&json_path, text).map_err(io_error(&json_path))?;
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent).map_err(io_error(parent))?;
        }
        std::fs::rename(&tmp, target).map_err(io_error(target))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}

pub async fn get(db: &Db, id: &str) -> Result<Option<MapRow>, StoreError> {
    Ok(sqlx::query_as::<_, MapRow>(select_map!("WHERE id = $1"))
        .bind(id)
        .fetch_optional(&db.reader)
        .await?)
}

/// A page of maps in creation order after `after_seq`.
pub async fn list(db: &Db, after_seq: i64, limit: u32) -> Result<SeqPage<MapRow>, StoreError> {
    let rows = sqlx::query_as::<_, MapRow>(select_map!("WHERE seq > $1 ORDER BY seq LIMIT $2"))
        .bind(after_seq)
        .bind(page_fetch_limit(limit))
        .fetch_all(&db.reader)
        .await?;
    Ok(SeqPage::from_overfetch(rows, limit))
}

/// Reads a stored map's raster and checks it against its row (blocking: file I/O and PNG
/// decoding; call it off the async runtime).
pub fn load_grid(data_root: &Path, row: &MapRow) -> Result<ClassGrid, StoreError> {
    let georef = row.georef();
    let path = data_root.join(&row.path).join(CLASSES_PNG);
    let corrupt = |what: String| StoreError::Corrupt(format!("{}: {what}", path.display()));
    let mut reader = image::ImageReader::open(&path)
        .map_err(io_error(&path))?
        .with_guessed_format()
        .map_err(io_error(&path))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = u32::try_from(georef.width).ok();
    limits.max_image_height = u32::try_from(georef.height).ok();
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| corrupt(e.to_string()))?
        .into_luma8();
    if (image.width() as usize, image.height() as usize) != (georef.width, georef.height) {
        return Err(corrupt(format!(
            "is {}x{}, the row says {}x{}",
            image.width(),
            image.height(),
            georef.width,
            georef.height
        )));
    }
    ClassGrid::new(georef, image.into_raw()).map_err(|e| corrupt(e.to_string()))
}

/// A stored map's per-cell confidence in [0, 1] (blocking); `None` for a map stored before
/// maps kept it.
pub fn load_confidence(data_root: &Path, row: &MapRow) -> Result<Option<Vec<f32>>, StoreError> {
    let georef = row.georef();
    let path = data_root.join(&row.path).join(CONFIDENCE_PNG);
    if !path.is_file() {
        return Ok(None);
    }
    let corrupt = |what: String| StoreError::Corrupt(format!("{}: {what}", path.display()));
    let image = image::open(&path)
        .map_err(|e| corrupt(e.to_string()))?
        .into_luma8();
    if (image.width() as usize, image.height() as usize) != (georef.width, georef.height) {
        return Err(corrupt("is not the size of the map".into()));
    }
    Ok(Some(
        image
            .into_raw()
            .into_iter()
            .map(|v| f32::from(v) / 255.0)
            .collect(),
    ))
}

/// The few most recently used decoded maps, by id. Maps never change once stored, so an
/// entry never goes stale.
#[derive(Debug)]
pub struct MapCache(SharedLru<Arc<ClassGrid>>);

impl Default for MapCache {
    fn default() -> Self {
        Self::new(DEFAULT_CACHE_MAPS)
    }
}

impl MapCache {
    pub fn new(capacity: usize) -> Self {
        Self(SharedLru::new(capacity))
    }

    /// The map's grid, decoded from its folder if it is not cached (blocking on a miss).
    pub fn get_or_load(
        &self,
        data_root: &Path,
        row: &MapRow,
    ) -> Result<Arc<ClassGrid>, StoreError> {
        self.0
            .get_or_try_load(&row.id, || load_grid(data_root, row).map(Arc::new))
    }

    /// Cached map ids, most recent first.
    pub fn cached_ids(&self) -> Vec<String> {
        self.0.keys()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::Fusion;

    fn fused() -> FusedMap {
        let georef = GridGeoref {
            resolution: 0.1,
            origin: [-1.0, 3.0],
            width: 3,
            height: 2,
        };
        let grid = ClassGrid::new(georef, vec![0, 1, 255, 2, 2, 0]).unwrap();
        FusedMap {
            evidence: crate::mapping::CellEvidence::certain(&grid),
            grid,
            num_classes: 3,
            params: MapParams {
                fusion: Fusion::Bayes,
                ..MapParams::default()
            },
            stats: VoteStats::default(),
        }
    }

    #[tokio::test]
    async fn saved_maps_read_back_with_their_lineage_and_raster() {
        let dir = tempfile::tempdir().unwrap();
        let data_dir = DataDir::new(dir.path());
        let (db, blobs) = data_dir.open().await.unwrap();
        let tmp = blobs.tmp_dir();
        let lineage = MapLineage {
            job_id: Some("job-1".into()),
            metrics: json!({"accuracy": 0.9}),
            ..MapLineage::default()
        };
        let row = save_map(&data_dir, &db, &tmp, &fused(), lineage)
            .await
            .unwrap();
        assert_eq!(row.fusion, "bayes");
        assert_eq!(row.job_id.as_deref(), Some("job-1"));
        assert_eq!(row.georef(), *fused().grid.georef());
        assert_eq!(row.metrics()["accuracy"], 0.9);
        assert_eq!(row.metrics()["vote_stats"]["frames"], 0);
        assert_eq!(load_grid(dir.path(), &row).unwrap(), fused().grid);
        let file: MapFile = serde_json::from_slice(
            &std::fs::read(dir.path().join(&row.path).join(MAP_JSON)).unwrap(),
        )
        .unwrap();
        assert_eq!(file.num_classes, 3);
        // Nothing is left in the temp folder.
        assert_eq!(std::fs::read_dir(&tmp).unwrap().count(), 0);

        let second = save_map(&data_dir, &db, &tmp, &fused(), MapLineage::default())
            .await
            .unwrap();
        let page = list(&db, 0, 1).await.unwrap();
        assert_eq!(page.rows[0].id, row.id);
        assert_eq!(page.next_seq, Some(page.rows[0].seq), "more follow");
        let page = list(&db, page.rows[0].seq, 10).await.unwrap();
        assert_eq!(page.rows[0].id, second.id);
        assert_eq!(page.next_seq, None, "the last page");
        assert!(get(&db, "nope").await.unwrap().is_none());
    }

    #[tokio::test]
    async fn the_cache_keeps_the_most_recent_maps() {
        let dir = tempfile::tempdir().unwrap();
        let data_dir = DataDir::new(dir.path());
        let (db, blobs) = data_dir.open().await.unwrap();
        let mut rows = Vec::new();
        for _ in 0..3 {
            rows.push(
                save_map(
                    &data_dir,
                    &db,
                    &blobs.tmp_dir(),
                    &fused(),
                    MapLineage::default(),
                )
                .await
                .unwrap(),
            );
        }
        let cache = MapCache::new(2);
        for row in &rows {
            cache.get_or_load(dir.path(), row).unwrap();
        }
        assert_eq!(
            cache.cached_ids(),
            vec![rows[2].id.clone(), rows[1].id.clone()]
        );
        cache.get_or_load(dir.path(), &rows[1]).unwrap();
        assert_eq!(cache.cached_ids()[0], rows[1].id);
        // A cached map is served without its files.
        std::fs::remove_dir_all(dir.path().join(&rows[1].path)).unwrap();
        assert!(cache.get_or_load(dir.path(), &rows[1]).is_ok());
        assert!(load_grid(dir.path(), &rows[1]).is_err());
    }
}

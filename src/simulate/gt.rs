//! The ground-truth folder `gt/` (format `terrasense-gt/1`) that the simulator writes beside
//! the bundle and `evaluate` reads; the service never sees it. It holds the world class raster
//! (nav2 georeference), the majority class and purity of every clip under the audio contact
//! point, and optionally the dense class mask of every frame in the bundle's BEV grid.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::drive::Drive;
use super::world::WorldMap;
use super::TerrainClass;
use crate::geometry::bev::{BevCell, BevGrid};
use crate::recording::clips::ClipSpan;

pub const GT_FORMAT: &str = "terrasense-gt/1";
/// Mask value of cells the frame does not see.
pub const UNSEEN: u8 = 255;
/// The contract example's BEV grid, which the simulator's manifests use.
pub const CONTRACT_BEV: BevGrid = BevGrid {
    x_min_m: 1.0,
    x_max_m: 5.0,
    y_min_m: -2.0,
    y_max_m: 2.0,
    resolution_m: 0.02,
};
/// Time samples per clip for its majority class and purity.
const CLIP_SUBSAMPLES: usize = 100;

/// `gt/meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtMeta {
    pub format: String,
    pub seed: u64,
    pub minutes: f64,
    pub condition: String,
    pub snr_db: f64,
    /// The campus drawn ([`super::campus::Campus::new`]); files written before campuses
    /// existed are of the home campus.
    #[serde(default)]
    pub campus: u64,
    /// Terrain classes in the world ([`super::SimParams::terrains`]); 5 in files written
    /// before the count could change.
    #[serde(default = "five_terrains")]
    pub terrains: usize,
    pub classes: Vec<String>,
    pub clip_seconds: f64,
    pub bev: BevGrid,
    pub dense_gt: bool,
}

fn five_terrains() -> usize {
    TerrainClass::COUNT
}

/// `gt/world.json`: the raster's georeference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtWorld {
    pub resolution: f64,
    pub origin: [f64; 2],
    pub width: usize,
    pub height: usize,
}

/// One row of `gt/clips.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtClip {
    pub clip_index: usize,
    pub t_start: f64,
    pub t_end: f64,
    pub class: u8,
    pub purity: f64,
}

/// One row of `gt/frames.csv`; `mask` is empty without `--dense-gt`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtFrame {
    pub frame_index: usize,
    pub timestamp: f64,
    pub mask: String,
}

#[derive(Debug, thiserror::Error)]
pub enum GtError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}: expected format {GT_FORMAT:?}, found {found:?}")]
    Format { path: PathBuf, found: String },
    #[error("{path}: image is {found_w} x {found_h}, expected {expected_w} x {expected_h}")]
    Size {
        path: PathBuf,
        found_w: u32,
        found_h: u32,
        expected_w: usize,
        expected_h: usize,
    },
}

/// The loaded ground truth; frame masks are read on demand with [`GroundTruth::mask`].
#[derive(Debug, Clone)]
pub struct GroundTruth {
    pub dir: PathBuf,
    pub meta: GtMeta,
    pub world: WorldMap,
    pub clips: Vec<GtClip>,
    pub frames: Vec<GtFrame>,
}

impl GroundTruth {
    pub fn load(dir: &Path) -> Result<Self, GtError> {
        let meta: GtMeta = read_json(&dir.join("meta.json"))?;
        if meta.format != GT_FORMAT {
            return Err(GtError::Format {
                path: dir.join("meta.json"),
                found: meta.format,
            });
        }
        let geo: GtWorld = read_json(&dir.join("world.json"))?;
        let png = dir.join("world.png");
        let cells = read_grey(&png, geo.width, geo.height)?;
        let world = WorldMap {
            resolution: geo.resolution,
            origin: geo.origin,
            width: geo.width,
            height: geo.height,
            cells,
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            clips: read_csv(&dir.join("clips.csv"))?,
            frames: read_csv(&dir.join("frames.csv"))?,
            meta,
            world,
        })
    }

    /// The dense mask of a frame (row-major, the BEV grid's W x H), if written.
    pub fn mask(&self, frame_index: usize) -> Result<Option<Vec<u8>>, GtError> {
        let Some(frame) = self.frames.get(frame_index).filter(|f| !f.mask.is_empty()) else {
            return Ok(None);
        };
        let bev = &self.meta.bev;
        read_grey(&self.dir.join(&frame.mask), bev.width(), bev.height()).map(Some)
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> GtError + '_ {
    move |source| GtError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, GtError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    serde_json::from_slice(&bytes).map_err(|source| GtError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn read_csv<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>, GtError> {
    let csv_err = |source| GtError::Csv {
        path: path.to_path_buf(),
        source,
    };
    let mut reader = csv::Reader::from_path(path).map_err(csv_err)?;
    reader
        .deserialize()
        .collect::<Result<Vec<T>, _>>()
        .map_err(|source| GtError::Csv {
            path: path.to_path_buf(),
            source,
        })
}

fn read_grey(path: &Path, width: usize, height: usize) -> Result<Vec<u8>, GtError> {
    let img = image::open(path)
        .map_err(|source| GtError::Image {
            path: path.to_path_buf(),
            source,
        })?
        .into_luma8();
    if img.width() as usize != width || img.height() as usize != height {
        return Err(GtError::Size {
            path: path.to_path_buf(),
            found_w: img.width(),
            found_h: img.height(),
            expected_w: width,
            expected_h: height,
        });
    }
    Ok(img.into_raw())
}

/// PNG bytes of an 8-bit grey raster.
pub fn grey_png(width: usize, height: usize, cells: &[u8]) -> Result<Vec<u8>, image::ImageError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    image::GrayImage::from_raw(width as u32, height as u32, cells.to_vec())
        .ok_or_else(|| {
            image::ImageError::Parameter(image::error::ParameterError::from_kind(
                image::error::ParameterErrorKind::DimensionMismatch,
            ))
        })?
        .write_to(&mut buf, image::ImageFormat::Png)?;
    Ok(buf.into_inner())
}

/// The majority class under the contact point over a clip, and its share of the clip's time.
pub fn clip_truth(
    world: &WorldMap,
    drive: &Drive,
    contact_point: [f64; 2],
    span: &ClipSpan,
) -> GtClip {
    let mut counts = [0usize; TerrainClass::COUNT];
    for k in 0..CLIP_SUBSAMPLES {
        let t =
            span.t_start + (k as f64 + 0.5) / CLIP_SUBSAMPLES as f64 * (span.t_end - span.t_start);
        let (x, y) = drive
            .state_at(t)
            .base_to_world(contact_point[0], contact_point[1]);
        counts[world.class_at(x, y) as usize] += 1;
    }
    // Ties go to the lower class index, so the choice is deterministic.
    let (class, &count) = counts
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0)))
        .unwrap_or((0, &0));
    GtClip {
        clip_index: span.index,
        t_start: span.t_start,
        t_end: span.t_end,
        class: class as u8,
        purity: count as f64 / CLIP_SUBSAMPLES as f64,
    }
}

/// The dense mask of a frame: for each BEV cell the class at its centre in the world, by the
/// true pose at the frame's time; [`UNSEEN`] where the frame does not see the cell.
/// `visible` is [`BevGrid::pixel_lookup`] of the camera (the same for every frame).
pub fn dense_mask(
    world: &WorldMap,
    bev: &BevGrid,
    visible: &[Option<(f64, f64)>],
    state: &super::drive::PlanarState,
) -> Vec<u8> {
    let (w, h) = (bev.width(), bev.height());
    let mut mask = vec![UNSEEN; w * h];
    for row in 0..h {
        for col in 0..w {
            if visible[row * w + col].is_none() {
                continue;
            }
            let (bx, by) = bev.cell_centre(BevCell { row, col });
            let (x, y) = state.base_to_world(bx, by);
            mask[row * w + col] = world.class_at(x, y);
        }
    }
    mask
}

/// The CSV text of rows with a header, by serde.
pub fn to_csv<T: Serialize>(rows: &[T]) -> Result<Vec<u8>, csv::Error> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    for row in rows {
        writer.serialize(row)?;
    }
    writer
        .into_inner()
        .map_err(|e| csv::Error::from(std::io::Error::other(e.to_string())))
}

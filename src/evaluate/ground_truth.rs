//! The ground truth as evaluation needs it: the simulator's `gt/` folder (read by
//! [`crate::simulate::gt::GroundTruth`]) with its world raster as a [`ClassGrid`], and 8-bit grey
//! PNG decoding for the service's masks and maps.
//!
//! The service never sees the ground truth; only `terrasense evaluate` reads it.

use std::path::{Path, PathBuf};

use crate::planning::{ClassGrid, GridGeoref, RasterError};
use crate::simulate::gt::{GroundTruth, GtError, GtFrame};

/// Largest PNG side decoded (the contract's BEV grids are at most 4000 cells a side; a campus
/// map at 5 cm stays well below this).
pub const MAX_PNG_SIDE: u32 = 20_000;

/// Why the ground truth or a predicted image could not be used; each names the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    #[error(transparent)]
    Gt(#[from] GtError),
    #[error("{path}: world raster: {source}")]
    World { path: PathBuf, source: RasterError },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Png { path: PathBuf, message: String },
}

/// An 8-bit grey image as rows of bytes, row 0 at the top.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// The loaded ground-truth folder with its world raster ready for scoring.
#[derive(Debug, Clone)]
pub struct Truth {
    pub gt: GroundTruth,
    pub world: ClassGrid,
}

impl Truth {
    /// Reads the folder (masks stay on disk until asked for).
    pub fn load(dir: &Path) -> Result<Self, TruthError> {
        let gt = GroundTruth::load(dir)?;
        let w = &gt.world;
        let georef = GridGeoref {
            resolution: w.resolution,
            origin: w.origin,
            width: w.width,
            height: w.height,
        };
        let world =
            ClassGrid::new(georef, w.cells.clone()).map_err(|source| TruthError::World {
                path: dir.join("world.json"),
                source,
            })?;
        Ok(Self { gt, world })
    }

    /// The class names, index = class.
    pub fn classes(&self) -> &[String] {
        &self.gt.meta.classes
    }

    /// The frames, in the bundle's order.
    pub fn frames(&self) -> &[GtFrame] {
        &self.gt.frames
    }

    /// The dense GT mask of the `position`-th frame, `None` when the folder has none for it.
    pub fn mask(&self, position: usize) -> Result<Option<GreyImage>, TruthError> {
        let bev = &self.gt.meta.bev;
        Ok(self.gt.mask(position)?.map(|pixels| GreyImage {
            width: bev.width(),
            height: bev.height(),
            pixels,
        }))
    }
}

/// Reads an 8-bit grey PNG file (masks, class rasters).
pub fn read_grey_png(path: &Path) -> Result<GreyImage, TruthError> {
    let bytes = std::fs::read(path).map_err(|source| TruthError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_grey_png(&bytes).map_err(|message| TruthError::Png {
        path: path.to_path_buf(),
        message,
    })
}

/// Decodes an 8-bit grey PNG; other color types are refused, since converting them would
/// change the class indices the pixels hold.
pub fn decode_grey_png(bytes: &[u8]) -> Result<GreyImage, String> {
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_PNG_SIDE);
    limits.max_image_height = Some(MAX_PNG_SIDE);
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| e.to_string())?;
    let image::DynamicImage::ImageLuma8(grey) = decoded else {
        return Err(format!(
            "expected an 8-bit grey PNG, got {:?}",
            decoded.color()
        ));
    };
    Ok(GreyImage {
        width: grey.width() as usize,
        height: grey.height() as usize,
        pixels: grey.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn color_pngs_are_refused() {
        let mut bytes = Vec::new();
        image::RgbImage::new(2, 2)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        assert!(decode_grey_png(&bytes).unwrap_err().contains("8-bit grey"));
    }

    #[test]
    fn grey_pngs_keep_their_values() {
        let img = image::GrayImage::from_raw(3, 1, vec![0, 4, 255]).unwrap();
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        let back = decode_grey_png(&bytes).unwrap();
        assert_eq!(
            (back.width, back.height, back.pixels),
            (3, 1, vec![0, 4, 255])
        );
    }
}

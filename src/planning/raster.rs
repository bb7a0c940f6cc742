//! A class raster of the world, nav2 style: the fused terrain map (or the ground truth) that
//! routes are planned on.
//!
//! `origin` is the world position of the lower-left corner of the lower-left cell; row 0 is the
//! top (largest y). The centre of cell (row i, column j) is x = origin_x + (j + ½)·r,
//! y = origin_y + (H − i − ½)·r (public contract, `GET /v1/maps/{id}/classes.png`).

use serde::{Deserialize, Serialize};

/// The class index of a cell with no class.
pub const UNKNOWN_CLASS: u8 = 255;

/// Where a raster lies in the world and how many cells it has.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridGeoref {
    /// Cell side in metres.
    pub resolution: f64,
    /// World position of the lower-left corner of the lower-left cell.
    pub origin: [f64; 2],
    pub width: usize,
    pub height: usize,
}

/// A cell of a raster, by row (0 at the top) and column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct GridCell {
    pub row: usize,
    pub col: usize,
}

/// Why a raster is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RasterError {
    #[error("resolution must be a positive finite number, got {0}")]
    BadResolution(f64),
    #[error("origin must be finite, got {0:?}")]
    BadOrigin([f64; 2]),
    #[error("the raster must have at least one cell, got {width} x {height}")]
    Empty { width: usize, height: usize },
    #[error("the raster is {width} x {height} but {cells} cells were given")]
    SizeMismatch {
        width: usize,
        height: usize,
        cells: usize,
    },
}

impl GridGeoref {
    /// Checks that the georeference describes a non-empty raster.
    pub fn validate(&self) -> Result<(), RasterError> {
        if !(self.resolution.is_finite() && self.resolution > 0.0) {
            return Err(RasterError::BadResolution(self.resolution));
        }
        if !(self.origin[0].is_finite() && self.origin[1].is_finite()) {
            return Err(RasterError::BadOrigin(self.origin));
        }
        if self.width == 0 || self.height == 0 {
            return Err(RasterError::Empty {
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }

    /// The number of cells.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Whether the raster has no cells (never true for a validated one).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The world position of a cell's centre.
    pub fn cell_centre(&self, cell: GridCell) -> [f64; 2] {
        let r = self.resolution;
        [
            self.origin[0] + (cell.col as f64 + 0.5) * r,
            self.origin[1] + ((self.height - cell.row) as f64 - 0.5) * r,
        ]
    }

    /// The cell holding a world point, or `None` off the raster. A point on a cell edge belongs
    /// to the cell to its right / above it, as with floor.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<GridCell> {
        let r = self.resolution;
        let col = ((x - self.origin[0]) / r).floor();
        let row_from_bottom = ((y - self.origin[1]) / r).floor();
        if !(col >= 0.0 && row_from_bottom >= 0.0) {
            return None;
        }
        let (col, row_from_bottom) = (col as usize, row_from_bottom as usize);
        if col >= self.width || row_from_bottom >= self.height {
            return None;
        }
        Some(GridCell {
            row: self.height - 1 - row_from_bottom,
            col,
        })
    }

    /// Row-major index of a cell.
    pub fn index(&self, cell: GridCell) -> usize {
        cell.row * self.width + cell.col
    }
}

/// A raster of class indices (255 = unknown), row-major from the top row.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassGrid {
    georef: GridGeoref,
    cells: Vec<u8>,
}

impl ClassGrid {
    /// Wraps row-major cells (row 0 at the top) with their georeference.
    pub fn new(georef: GridGeoref, cells: Vec<u8>) -> Result<Self, RasterError> {
        georef.validate()?;
        if cells.len() != georef.len() {
            return Err(RasterError::SizeMismatch {
                width: georef.width,
                height: georef.height,
                cells: cells.len(),
            });
        }
        Ok(Self { georef, cells })
    }

    pub fn georef(&self) -> &GridGeoref {
        &self.georef
    }

    pub fn cells(&self) -> &[u8] {
        &self.cells
    }

    /// The class of a cell.
    pub fn class(&self, cell: GridCell) -> u8 {
        self.cells[self.georef.index(cell)]
    }

    /// The class at a world point, or `None` off the raster.
    pub fn class_at(&self, x: f64, y: f64) -> Option<u8> {
        self.georef.cell_at(x, y).map(|cell| self.class(cell))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn georef() -> GridGeoref {
        GridGeoref {
            resolution: 0.5,
            origin: [10.0, -2.0],
            width: 4,
            height: 3,
        }
    }

    #[test]
    fn cell_centres_follow_the_nav2_convention() {
        let g = georef();
        // Top-left cell: x = 10 + 0.25, y = -2 + (3 - 0.5)·0.5.
        assert_eq!(g.cell_centre(GridCell { row: 0, col: 0 }), [10.25, -0.75]);
        // Bottom-right cell.
        assert_eq!(g.cell_centre(GridCell { row: 2, col: 3 }), [11.75, -1.75]);
    }

    #[test]
    fn cell_at_inverts_cell_centre() {
        let g = georef();
        for row in 0..g.height {
            for col in 0..g.width {
                let cell = GridCell { row, col };
                let [x, y] = g.cell_centre(cell);
                assert_eq!(g.cell_at(x, y), Some(cell));
            }
        }
    }

    #[test]
    fn points_off_the_raster_have_no_cell() {
        let g = georef();
        assert_eq!(g.cell_at(9.99, -1.0), None);
        assert_eq!(g.cell_at(12.0, -1.0), None);
        assert_eq!(g.cell_at(10.1, -2.01), None);
        assert_eq!(g.cell_at(10.1, -0.5), None);
        assert_eq!(g.cell_at(f64::NAN, 0.0), None);
    }

    #[test]
    fn cell_count_must_match() {
        let err = ClassGrid::new(georef(), vec![0; 11]).unwrap_err();
        assert!(matches!(err, RasterError::SizeMismatch { cells: 11, .. }));
        assert!(ClassGrid::new(georef(), vec![0; 12]).is_ok());
    }
}

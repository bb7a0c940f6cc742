//! The bird's-eye-view grid: a raster of the ground plane of `base_link` at a frame's time.
//!
//! Row 0 is the far edge (largest x), column 0 the robot's left (largest y); the centre of
//! cell (i, j) is x = x_max − (i + ½)·r, y = y_max − (j + ½)·r (public contract, §2).

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::camera::CameraModel;

/// A BEV grid's extent in `base_link` and its square cell size, in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BevGrid {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub resolution_m: f64,
}

/// A cell of a BEV grid, by row and column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BevCell {
    pub row: usize,
    pub col: usize,
}

/// Why a BEV block is unusable; `field` is the manifest field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BevError {
    #[error("{field} must be a finite number")]
    NotFinite { field: &'static str },
    #[error("resolution_m must be positive")]
    NonPositiveResolution,
    #[error("{min_field} must be less than {max_field}")]
    EmptyRange {
        min_field: &'static str,
        max_field: &'static str,
    },
    #[error("the grid would be {width} x {height} cells; at most {max} per side")]
    TooLarge {
        width: usize,
        height: usize,
        max: usize,
    },
}

/// Largest grid side accepted; 4000 cells is 80 m at 2 cm.
pub const MAX_BEV_SIDE: usize = 4000;

impl BevGrid {
    /// Checks that the grid is finite, non-empty and of a sane size.
    pub fn validate(&self) -> Result<(), BevError> {
        let fields = [
            ("x_min_m", self.x_min_m),
            ("x_max_m", self.x_max_m),
            ("y_min_m", self.y_min_m),
            ("y_max_m", self.y_max_m),
            ("resolution_m", self.resolution_m),
        ];
        if let Some((field, _)) = fields.iter().find(|(_, v)| !v.is_finite()) {
            return Err(BevError::NotFinite { field });
        }
        if self.resolution_m <= 0.0 {
            return Err(BevError::NonPositiveResolution);
        }
        if self.x_min_m >= self.x_max_m {
            return Err(BevError::EmptyRange {
                min_field: "x_min_m",
                max_field: "x_max_m",
            });
        }
        if self.y_min_m >= self.y_max_m {
            return Err(BevError::EmptyRange {
                min_field: "y_min_m",
                max_field: "y_max_m",
            });
        }
        let (width, height) = (self.width(), self.height());
        if width == 0 || height == 0 || width > MAX_BEV_SIDE || height > MAX_BEV_SIDE {
            return Err(BevError::TooLarge {
                width,
                height,
                max: MAX_BEV_SIDE,
            });
        }
        Ok(())
    }

    /// W = round((y_max − y_min) / r).
    pub fn width(&self) -> usize {
        ((self.y_max_m - self.y_min_m) / self.resolution_m).round() as usize
    }

    /// H = round((x_max − x_min) / r).
    pub fn height(&self) -> usize {
        ((self.x_max_m - self.x_min_m) / self.resolution_m).round() as usize
    }

    /// The centre of a cell on the ground plane of `base_link`, (x, y).
    pub fn cell_centre(&self, cell: BevCell) -> (f64, f64) {
        (
            self.x_max_m - (cell.row as f64 + 0.5) * self.resolution_m,
            self.y_max_m - (cell.col as f64 + 0.5) * self.resolution_m,
        )
    }

    /// The cell holding a ground point of `base_link`, if inside the grid.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<BevCell> {
        let row = ((self.x_max_m - x) / self.resolution_m).floor();
        let col = ((self.y_max_m - y) / self.resolution_m).floor();
        if row < 0.0 || col < 0.0 || row >= self.height() as f64 || col >= self.width() as f64 {
            return None;
        }
        Some(BevCell {
            row: row as usize,
            col: col as usize,
        })
    }

    /// Where each cell centre projects in the image, row-major; `None` for cells the frame
    /// does not see (behind the camera or outside the image, by the contract's rule).
    pub fn pixel_lookup(&self, camera: &CameraModel) -> Vec<Option<(f64, f64)>> {
        let (w, h) = (self.width(), self.height());
        let mut out = Vec::with_capacity(w * h);
        for row in 0..h {
            for col in 0..w {
                let (x, y) = self.cell_centre(BevCell { row, col });
                let pixel = camera
                    .project_base(&Point3::new(x, y, 0.0))
                    .filter(|&(u, v)| camera.in_image(u, v));
                out.push(pixel);
            }
        }
        out
    }

    /// The inverse of [`BevGrid::pixel_lookup`] for an image of `width` × `height` pixels
    /// resampled from the camera's: for each pixel, row-major, the index (row-major) of the
    /// cell holding the ground point its centre sees; `None` at or above the horizon or off
    /// the grid. Labels drawn in the grid reach the camera's own view through it.
    pub fn cell_lookup(
        &self,
        camera: &CameraModel,
        (width, height): (u32, u32),
    ) -> Vec<Option<usize>> {
        let scale_u = camera.width as f64 / width as f64;
        let scale_v = camera.height as f64 / height as f64;
        let mut out = Vec::with_capacity(width as usize * height as usize);
        for row in 0..height {
            for col in 0..width {
                let u = (col as f64 + 0.5) * scale_u - 0.5;
                let v = (row as f64 + 0.5) * scale_v - 0.5;
                let cell = camera
                    .pixel_to_ground(u, v)
                    .and_then(|p| self.cell_at(p.x, p.y))
                    .map(|c| c.row * self.width() + c.col);
                out.push(cell);
            }
        }
        out
    }

    /// Derives a grid for a manifest without a `bev` block: the ground the camera sees, from
    /// the nearest visible ground to 4 m beyond it (the contract example's depth), as wide as the
    /// image's bottom corners reach there, at 2 cm cells. Bounds are snapped to the cell size.
    pub fn derive_from_camera(camera: &CameraModel) -> Option<BevGrid> {
        const RESOLUTION_M: f64 = 0.02;
        // Far ground is seen at a grazing angle and blurs; 4 m is the contract example's depth.
        const DEPTH_M: f64 = 4.0;
        let (w, h) = (camera.width as f64, camera.height as f64);
        let mut ground = Vec::new();
        let steps = 64;
        for k in 0..=steps {
            let s = k as f64 / steps as f64;
            let border = [
                (s * (w - 1.0), h - 1.0),
                (0.0, s * (h - 1.0)),
                (w - 1.0, s * (h - 1.0)),
                (s * (w - 1.0), 0.0),
            ];
            ground.extend(
                border
                    .iter()
                    .filter_map(|&(u, v)| camera.pixel_to_ground(u, v)),
            );
        }
        if ground.is_empty() {
            return None;
        }
        let x_min = ground.iter().map(|p| p.x).fold(f64::INFINITY, f64::min);
        let x_far = ground.iter().map(|p| p.x).fold(f64::NEG_INFINITY, f64::max);
        let x_max = x_far.min(x_min + DEPTH_M);
        if x_max <= x_min {
            return None;
        }
        // Half-width: the widest lateral reach of visible ground within the kept range.
        let half_width = ground
            .iter()
            .filter(|p| p.x <= x_max)
            .map(|p| p.y.abs())
            .fold(0.0, f64::max);
        let snap_down = |v: f64| (v / RESOLUTION_M).floor() * RESOLUTION_M;
        let snap_up = |v: f64| (v / RESOLUTION_M).ceil() * RESOLUTION_M;
        let grid = BevGrid {
            x_min_m: snap_down(x_min),
            x_max_m: snap_up(x_max),
            y_min_m: -snap_up(half_width),
            y_max_m: snap_up(half_width),
            resolution_m: RESOLUTION_M,
        };
        grid.validate().ok().map(|_| grid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::tests::example_camera;

    fn example_grid() -> BevGrid {
        BevGrid {
            x_min_m: 1.0,
            x_max_m: 5.0,
            y_min_m: -2.0,
            y_max_m: 2.0,
            resolution_m: 0.02,
        }
    }

    #[test]
    fn cell_lookup_inverts_pixel_lookup() {
        let (grid, camera) = (example_grid(), example_camera());
        let size = (camera.width / 2, camera.height / 2);
        let cells = grid.cell_lookup(&camera, size);
        assert_eq!(cells.len(), (size.0 * size.1) as usize);
        // The top row sees the ground about 10 m ahead (4.4° below the horizon), beyond the
        // grid's 5 m.
        assert!(cells[..size.0 as usize].iter().all(Option::is_none));
        let w = grid.width();
        let mut seen = 0;
        for (index, pixel) in grid.pixel_lookup(&camera).into_iter().enumerate() {
            let Some((u, v)) = pixel else { continue };
            // The pixel of the halved image holding (u, v), and the cell that pixel sees: the
            // same cell or a neighbour (a pixel spans up to about a cell at the far edge).
            let col = (((u + 0.5) / 2.0) as u32).min(size.0 - 1);
            let row = (((v + 0.5) / 2.0) as u32).min(size.1 - 1);
            let Some(back) = cells[(row * size.0 + col) as usize] else {
                continue;
            };
            let (dr, dc) = (
                (back / w).abs_diff(index / w),
                (back % w).abs_diff(index % w),
            );
            assert!(dr <= 2 && dc <= 2, "cell {index} came back as {back}");
            seen += 1;
        }
        assert!(seen > 10_000, "only {seen} cells seen");
    }

    #[test]
    fn contract_example_grid_size_and_centres() {
        let g = example_grid();
        assert_eq!((g.width(), g.height()), (200, 200));
        // Worked by hand: row 0 col 0 is the far-left corner, 1 cm inside each edge.
        let (x, y) = g.cell_centre(BevCell { row: 0, col: 0 });
        assert!((x - 4.99).abs() < 1e-12 && (y - 1.99).abs() < 1e-12);
        let (x, y) = g.cell_centre(BevCell { row: 199, col: 199 });
        assert!((x - 1.01).abs() < 1e-12 && (y + 1.99).abs() < 1e-12);
        // Row 50, column 150: x = 5 − 50.5·0.02 = 3.99, y = 2 − 150.5·0.02 = −1.01.
        let (x, y) = g.cell_centre(BevCell { row: 50, col: 150 });
        assert!((x - 3.99).abs() < 1e-12 && (y + 1.01).abs() < 1e-12);
        assert_eq!(g.cell_at(3.99, -1.01), Some(BevCell { row: 50, col: 150 }));
        assert_eq!(g.cell_at(5.01, 0.0), None);
    }

    #[test]
    fn visibility_of_the_example_camera() {
        let g = example_grid();
        let lookup = g.pixel_lookup(&example_camera());
        // The near corners (x = 1 m, |y| = 2 m) are outside the 640-wide image; the centre line is seen.
        assert!(lookup[199 * 200].is_none() && lookup[199 * 200 + 199].is_none());
        assert!(lookup[100 * 200 + 100].is_some());
    }

    #[test]
    fn derived_grid_covers_the_visible_ground() {
        let g = BevGrid::derive_from_camera(&example_camera()).unwrap();
        g.validate().unwrap();
        // The bottom image row meets the ground 0.85 m ahead of base_link.
        assert!(g.x_min_m > 0.7 && g.x_min_m < 1.0, "{g:?}");
        assert!(g.x_max_m <= g.x_min_m + 4.02 + 1e-9, "{g:?}");
        assert!((g.y_max_m + g.y_min_m).abs() < 1e-12);
    }

    #[test]
    fn invalid_grids_are_rejected() {
        let mut g = example_grid();
        g.resolution_m = 0.0;
        assert_eq!(g.validate(), Err(BevError::NonPositiveResolution));
        let mut g = example_grid();
        g.x_max_m = 0.5;
        assert!(matches!(
            g.validate(),
            Err(BevError::EmptyRange {
                min_field: "x_min_m",
                ..
            })
        ));
    }
}

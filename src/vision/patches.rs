//! Terrain patches: for each audio clip, the square of ground under its ground point, cut
//! from the BEV of the frame that saw that ground best before the wheel reached it — the
//! patch must be fully visible, and of the frames that see it whole, the one nearest to the
//! camera wins (sharpest, least foreshortened).

use nalgebra::Point3;

use crate::geometry::{BevCell, BevGrid, Pose};

/// Where a clip's patch is cut: a frame and the top-left cell of a square of cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatchWindow {
    pub frame: usize,
    pub row0: usize,
    pub col0: usize,
    pub side_cells: usize,
}

/// Summed-area table of unseen cells, to test whole windows for visibility in O(1).
pub struct VisibilityIndex {
    width: usize,
    /// (height + 1) × (width + 1) prefix sums of unseen cells.
    unseen: Vec<u32>,
}

impl VisibilityIndex {
    pub fn new(visible: &[bool], width: usize, height: usize) -> Self {
        let stride = width + 1;
        let mut unseen = vec![0u32; stride * (height + 1)];
        for row in 0..height {
            for col in 0..width {
                let here = (!visible[row * width + col]) as u32;
                unseen[(row + 1) * stride + col + 1] =
                    here + unseen[row * stride + col + 1] + unseen[(row + 1) * stride + col]
                        - unseen[row * stride + col];
            }
        }
        Self { width, unseen }
    }

    /// Whether every cell of the window is seen; the window must lie inside the grid.
    pub fn all_seen(&self, row0: usize, col0: usize, side: usize) -> bool {
        let s = self.width + 1;
        let (r1, c1) = (row0 + side, col0 + side);
        let count = self.unseen[r1 * s + c1] + self.unseen[row0 * s + col0]
            - self.unseen[row0 * s + c1]
            - self.unseen[r1 * s + col0];
        count == 0
    }
}

/// Chooses the frame and window for a clip's patch. `frames` are (timestamp, pose of
/// `base_link` in `world`) in any order; only frames before `clip_t` count. `camera_xy` is the
/// camera centre in `base_link`. Returns `None` when no frame saw the whole patch.
pub fn choose_patch(
    grid: &BevGrid,
    visibility: &VisibilityIndex,
    camera_xy: (f64, f64),
    frames: &[(f64, Pose)],
    ground_world: (f64, f64),
    clip_t: f64,
    side_m: f64,
) -> Option<PatchWindow> {
    let side_cells = ((side_m / grid.resolution_m).round() as usize).max(1);
    let (width, height) = (grid.width(), grid.height());
    if side_cells > width || side_cells > height {
        return None;
    }
    let mut best: Option<(f64, PatchWindow)> = None;
    for (frame, (t, pose)) in frames.iter().enumerate() {
        if *t >= clip_t {
            continue;
        }
        let g = pose.inverse_transform_point(&Point3::new(ground_world.0, ground_world.1, 0.0));
        let Some(centre) = grid.cell_at(g.x, g.y) else {
            continue;
        };
        let Some((row0, col0)) = window_origin(centre, side_cells, width, height) else {
            continue;
        };
        if !visibility.all_seen(row0, col0, side_cells) {
            continue;
        }
        let distance = (g.x - camera_xy.0).hypot(g.y - camera_xy.1);
        if best.is_none_or(|(d, _)| distance < d) {
            best = Some((
                distance,
                PatchWindow {
                    frame,
                    row0,
                    col0,
                    side_cells,
                },
            ));
        }
    }
    best.map(|(_, w)| w)
}

/// The top-left cell of a `side`-square centred on `centre`, if it fits in the grid.
fn window_origin(
    centre: BevCell,
    side: usize,
    width: usize,
    height: usize,
) -> Option<(usize, usize)> {
    let half = side / 2;
    let row0 = centre.row.checked_sub(half)?;
    let col0 = centre.col.checked_sub(half)?;
    (row0 + side <= height && col0 + side <= width).then_some((row0, col0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3};

    fn grid() -> BevGrid {
        BevGrid {
            x_min_m: 1.0,
            x_max_m: 5.0,
            y_min_m: -2.0,
            y_max_m: 2.0,
            resolution_m: 0.02,
        }
    }

    fn at_x(x: f64) -> Pose {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), Default::default())
    }

    #[test]
    fn the_nearest_earlier_frame_that_sees_the_whole_patch_wins() {
        let g = grid();
        let visible = vec![true; g.width() * g.height()];
        let index = VisibilityIndex::new(&visible, g.width(), g.height());
        // Robot drives along x at 1 m/s with a frame per second; the clip's ground is x = 10.
        let frames: Vec<(f64, Pose)> = (0..12).map(|k| (k as f64, at_x(k as f64))).collect();
        let w = choose_patch(&g, &index, (0.3, 0.0), &frames, (10.0, 0.0), 10.0, 1.0).unwrap();
        // Frame 8 sees x = 10 at 2 m ahead, but its 1 m patch spans x in [1.5, 2.5]: inside.
        // Frame 9 sees it 1 m ahead: the patch would reach x = 0.5, outside the grid.
        assert_eq!(w.frame, 8);
        assert_eq!(w.side_cells, 50);
        let (x, y) = g.cell_centre(BevCell {
            row: w.row0 + 25,
            col: w.col0 + 25,
        });
        assert!((x - 1.99).abs() < 0.03 && y.abs() < 0.03, "{x} {y}");
    }

    #[test]
    fn unseen_cells_and_later_frames_do_not_count() {
        let g = grid();
        let mut visible = vec![true; g.width() * g.height()];
        // Blind spot at x in [1.8, 2.2] near the centre line: frame 8's window is not whole.
        for row in 140..160 {
            visible[row * 200 + 100] = false;
        }
        let index = VisibilityIndex::new(&visible, g.width(), g.height());
        let frames: Vec<(f64, Pose)> = (0..12).map(|k| (k as f64, at_x(k as f64))).collect();
        assert_eq!(
            choose_patch(&g, &index, (0.3, 0.0), &frames, (10.0, 0.0), 10.0, 1.0)
                .unwrap()
                .frame,
            7
        );
        assert!(
            choose_patch(&g, &index, (0.3, 0.0), &frames, (10.0, 0.0), 3.0, 1.0).is_none(),
            "x = 10 not in view before t = 3"
        );
    }
}

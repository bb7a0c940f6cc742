//! The robot path in a frame's bird's-eye view: the ground the audio contact point will
//! roll over (or has rolled over), widened by the footprint radius. Each path cell carries
//! the audio clip whose ground covers it — the weak label map of paper §III-D.

use nalgebra::Point3;

use super::bev::{BevCell, BevGrid};
use super::pose::Pose;

/// One sample of the contact point's trajectory in `world`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactSample {
    pub t: f64,
    pub x: f64,
    pub y: f64,
}

/// Which clip is heard at a time: clip k spans [start + k·L, start + (k + 1)·L) (the
/// contract's rule); clips that were skipped (outside the trajectory) have no label.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipTimeline {
    pub start_time: f64,
    pub clip_seconds: f64,
    /// Per clip index, whether the clip was kept.
    pub kept: Vec<bool>,
}

impl ClipTimeline {
    pub fn clip_at(&self, t: f64) -> Option<u32> {
        let k = ((t - self.start_time) / self.clip_seconds).floor();
        (k >= 0.0 && (k as usize) < self.kept.len() && self.kept[k as usize]).then_some(k as u32)
    }
}

/// No clip covers this cell (not on the path, or on it outside every kept clip, or unseen).
pub const NO_CLIP: u32 = u32::MAX;

/// A frame's weak-label map: per BEV cell (row-major), the clip index, or [`NO_CLIP`].
#[derive(Debug, Clone, PartialEq)]
pub struct PathLabels {
    pub width: usize,
    pub height: usize,
    pub clip: Vec<u32>,
}

impl PathLabels {
    pub fn at(&self, cell: BevCell) -> u32 {
        self.clip[cell.row * self.width + cell.col]
    }

    pub fn labelled_cells(&self) -> usize {
        self.clip.iter().filter(|&&c| c != NO_CLIP).count()
    }
}

/// Rasterises the contact trajectory into the BEV grid of a frame taken at `frame_t` with
/// `frame_pose` (`base_link` in `world`). Consecutive samples are joined by segments, and a
/// cell is on the path when its centre lies within `footprint_radius_m` of a segment.
///
/// A cell's clip is the one heard where the trajectory passes closest to the cell. When the
/// robot passes a cell several times (separate runs of covering segments), the pass nearest
/// in time to the frame wins. Cells where `visible` is false get no label.
pub fn rasterise_path(
    grid: &BevGrid,
    frame_t: f64,
    frame_pose: &Pose,
    samples: &[ContactSample],
    clips: &ClipTimeline,
    footprint_radius_m: f64,
    visible: &[bool],
) -> PathLabels {
    let (width, height) = (grid.width(), grid.height());
    let mut cells = vec![CellPasses::default(); width * height];
    let to_base = frame_pose.inverse();
    let local: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| {
            let p = to_base.transform_point(&Point3::new(s.x, s.y, 0.0));
            (p.x, p.y)
        })
        .collect();
    let r = footprint_radius_m;
    let in_reach = |(x, y): (f64, f64)| {
        x >= grid.x_min_m - r
            && x <= grid.x_max_m + r
            && y >= grid.y_min_m - r
            && y <= grid.y_max_m + r
    };
    for k in 0..samples.len().saturating_sub(1) {
        let (a, b) = (local[k], local[k + 1]);
        if !in_reach(a) && !in_reach(b) {
            continue;
        }
        let rows = cell_range(
            grid.x_max_m,
            a.0.max(b.0) + r,
            a.0.min(b.0) - r,
            grid.resolution_m,
            height,
        );
        let cols = cell_range(
            grid.y_max_m,
            a.1.max(b.1) + r,
            a.1.min(b.1) - r,
            grid.resolution_m,
            width,
        );
        for row in rows {
            for col in cols.clone() {
                let index = row * width + col;
                if !visible[index] {
                    continue;
                }
                let (x, y) = grid.cell_centre(BevCell { row, col });
                let (dist_sq, s) = segment_distance_sq((x, y), a, b);
                if dist_sq <= r * r {
                    let t = samples[k].t + s * (samples[k + 1].t - samples[k].t);
                    cells[index].cover(k, dist_sq, t, clips.clip_at(t), frame_t);
                }
            }
        }
    }
    let clip = cells.iter().map(|c| c.finish(frame_t)).collect();
    PathLabels {
        width,
        height,
        clip,
    }
}

/// Per cell: the best finished pass and the pass in progress (segments in time order).
#[derive(Debug, Clone, Copy)]
struct CellPasses {
    last_segment: usize,
    current: Option<Approach>,
    best: Option<Approach>,
}

/// The closest approach of one pass: squared distance, time, clip heard there.
#[derive(Debug, Clone, Copy)]
struct Approach {
    dist_sq: f64,
    t: f64,
    clip: Option<u32>,
}

impl Default for CellPasses {
    fn default() -> Self {
        Self {
            last_segment: usize::MAX,
            current: None,
            best: None,
        }
    }
}

impl CellPasses {
    fn cover(&mut self, segment: usize, dist_sq: f64, t: f64, clip: Option<u32>, frame_t: f64) {
        let continues = self.last_segment != usize::MAX && segment == self.last_segment + 1;
        if !continues {
            self.end_pass(frame_t);
        }
        self.last_segment = segment;
        let approach = Approach { dist_sq, t, clip };
        match &mut self.current {
            Some(c) if c.dist_sq <= dist_sq => {}
            slot => *slot = Some(approach),
        }
    }

    fn end_pass(&mut self, frame_t: f64) {
        if let Some(c) = self.current.take() {
            let better = self
                .best
                .is_none_or(|b| (c.t - frame_t).abs() < (b.t - frame_t).abs());
            if better {
                self.best = Some(c);
            }
        }
    }

    fn finish(mut self, frame_t: f64) -> u32 {
        self.end_pass(frame_t);
        self.best.and_then(|b| b.clip).unwrap_or(NO_CLIP)
    }
}

/// Grid indices whose centres may lie between `hi` and `lo` along an axis that starts at
/// `max_m` and decreases with the index.
fn cell_range(
    max_m: f64,
    hi: f64,
    lo: f64,
    resolution_m: f64,
    len: usize,
) -> std::ops::Range<usize> {
    let first = ((max_m - hi) / resolution_m).floor().max(0.0) as usize;
    let last = (((max_m - lo) / resolution_m).ceil().max(0.0) as usize).min(len);
    first.min(len)..last
}

/// Squared distance from `p` to segment ab, and the parameter in [0, 1] of the nearest point.
fn segment_distance_sq(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let s = if len2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (qx, qy) = (a.0 + s * dx - p.0, a.1 + s * dy - p.1);
    (qx * qx + qy * qy, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn grid() -> BevGrid {
        BevGrid {
            x_min_m: 1.0,
            x_max_m: 5.0,
            y_min_m: -2.0,
            y_max_m: 2.0,
            resolution_m: 0.02,
        }
    }

    /// A straight drive along world x at 1 m/s, one clip per second.
    fn straight_drive() -> Vec<ContactSample> {
        (0..=200)
            .map(|i| {
                let t = i as f64 * 0.05;
                ContactSample { t, x: t, y: 0.0 }
            })
            .collect()
    }

    /// One-second clips from t = 0, all kept.
    fn timeline() -> ClipTimeline {
        ClipTimeline {
            start_time: 0.0,
            clip_seconds: 1.0,
            kept: vec![true; 10],
        }
    }

    #[test]
    fn a_straight_drive_gives_a_straight_band_of_twice_the_radius() {
        let g = grid();
        let visible = vec![true; g.width() * g.height()];
        let pose = Isometry3::identity();
        let labels = rasterise_path(
            &g,
            0.0,
            &pose,
            &straight_drive(),
            &timeline(),
            0.4,
            &visible,
        );
        for row in 0..g.height() {
            let cols: Vec<usize> = (0..g.width())
                .filter(|&col| labels.at(BevCell { row, col }) != NO_CLIP)
                .collect();
            // Centres at y = ±0.01, ±0.03, … ±0.39 are within 0.4 m: 40 cells = 0.8 m = 2r.
            assert_eq!(cols.len(), 40, "row {row}");
            assert_eq!((cols[0], cols[39]), (80, 119));
        }
        // The frame at x = 0: the path passes x = 3.99 during clip 3, x = 4.01 during clip 4.
        assert_eq!(labels.at(BevCell { row: 50, col: 100 }), 3);
        assert_eq!(labels.at(BevCell { row: 49, col: 100 }), 4);
    }

    #[test]
    fn the_band_follows_the_frame_pose_and_visibility() {
        let g = grid();
        let mut visible = vec![true; g.width() * g.height()];
        visible[150 * 200 + 100] = false;
        // The robot at (0, 0.5) turned 90° left: world +x is its −y.
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.5, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let labels = rasterise_path(
            &g,
            0.0,
            &pose,
            &straight_drive(),
            &timeline(),
            0.4,
            &visible,
        );
        // The drive line y_world = 0 is x_base = 0.5 — behind the grid's x ≥ 1 m: nothing.
        assert_eq!(labels.labelled_cells(), 0);
        let pose = Isometry3::from_parts(
            Translation3::new(3.0, -2.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let labels = rasterise_path(
            &g,
            0.0,
            &pose,
            &straight_drive(),
            &timeline(),
            0.4,
            &visible,
        );
        // Now the line is x_base = 2 m across the grid: rows of x in [1.6, 2.4].
        // Cell (150, 50): x = 1.99, y = 0.99 in base, world (2.01, -0.01): heard during clip 2.
        assert_eq!(labels.at(BevCell { row: 150, col: 50 }), 2);
        assert_eq!(
            labels.at(BevCell { row: 150, col: 100 }),
            NO_CLIP,
            "not visible"
        );
        assert_eq!(
            labels.at(BevCell { row: 100, col: 50 }),
            NO_CLIP,
            "x = 2.99 is off the path"
        );
    }

    #[test]
    fn overlapping_clips_take_the_one_nearest_in_time() {
        let g = grid();
        let visible = vec![true; g.width() * g.height()];
        // Drive out and back along the same line: t in [0, 5] out, [5, 10] back.
        let samples: Vec<ContactSample> = (0..=200)
            .map(|i| {
                let t = i as f64 * 0.05;
                let x = if t <= 5.0 { t } else { 10.0 - t };
                ContactSample { t, x, y: 0.0 }
            })
            .collect();
        let at_zero = rasterise_path(
            &g,
            0.0,
            &Isometry3::identity(),
            &samples,
            &timeline(),
            0.4,
            &visible,
        );
        let at_ten = rasterise_path(
            &g,
            10.0,
            &Isometry3::identity(),
            &samples,
            &timeline(),
            0.4,
            &visible,
        );
        let cell = BevCell { row: 125, col: 100 }; // x = 2.49
        assert_eq!((at_zero.at(cell), at_ten.at(cell)), (2, 7));
    }
}

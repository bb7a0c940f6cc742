//! Fusing per-frame BEV class masks into one world raster by each frame's pose.
//!
//! Every seen BEV pixel centre (x, y, 0) of `base_link` is carried to `world` by the frame's
//! pose and votes into the map cell that holds it. The BEV grid (0.02 m) is finer than the
//! map (0.05 m by default), so every map cell under a frame's view receives votes and the map
//! has no holes (a BEV coarser than the map would leave unknown cells between pixel centres;
//! pixels are not splatted over the cells they overlap).
//!
//! Votes are kept in sparse square tiles of world cells anchored at the world origin, so a
//! builder holds only the area seen so far and never the masks: frames arrive one at a time
//! and the raster's extent (the bounding box of the voted cells plus a margin) is fixed at
//! [`MapBuilder::finish`]. Anchoring cells at the world origin snaps the extent to the
//! resolution.

use std::collections::HashMap;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::geometry::{BevCell, BevGrid, Pose, Trajectory};
use crate::planning::{ClassGrid, GridGeoref, RasterError, UNKNOWN_CLASS};

/// Default map cell side, metres (issue 7).
pub const DEFAULT_RESOLUTION_M: f64 = 0.05;
/// Default margin of unknown cells around the seen area, metres.
pub const DEFAULT_MARGIN_M: f64 = 0.5;
/// A distance at which a vote weighs half a near one, metres (about the middle of the
/// contract's default BEV, which reaches 4 m ahead), for `range_weight_half_m`.
pub const RANGE_WEIGHT_HALF_M: f64 = 1.5;
/// The largest raster [`MapBuilder::finish`] builds (10 000 × 10 000 cells).
pub const MAX_MAP_CELLS: usize = 100_000_000;
/// The most classes a map holds; 255 marks unknown cells.
pub const MAX_CLASSES: usize = 254;
/// Probabilities are clamped to this before the log, so one confident zero cannot veto a class.
const MIN_PROBABILITY: f32 = 1e-6;
/// Tile side in cells, as a power of two (32 × 32 cells).
const TILE_SHIFT: u32 = 5;
const TILE_SIDE: usize = 1 << TILE_SHIFT;
const TILE_CELLS: usize = TILE_SIDE * TILE_SIDE;

/// How the votes of the frames are combined per map cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// Count each class's votes; the most voted class wins, ties to the lowest index.
    Majority,
    /// Sum the log of each class's softmax probability over the votes; the largest sum wins
    /// (naive Bayes with a uniform prior, each pixel an independent observation).
    Bayes,
    /// Majority where each vote weighs the pixel's max softmax probability: a cell's doubtful
    /// views (far, at the frame's sides, off the driven terrain) count less than its sure ones.
    /// The default: at least as accurate as majority on every ladder rung measured
    /// (docs/mapping.md), at no extra cost (the confidence comes with every mask).
    #[default]
    Confidence,
}

impl Fusion {
    pub fn as_str(&self) -> &'static str {
        match self {
            Fusion::Majority => "majority",
            Fusion::Bayes => "bayes",
            Fusion::Confidence => "confidence",
        }
    }
}

/// Parameters of map building, checked by [`MapParams::validate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapParams {
    /// Map cell side, metres.
    pub resolution_m: f64,
    pub fusion: Fusion,
    /// Unknown cells added around the seen area on every side, metres (rounded up to cells).
    pub margin_m: f64,
    /// Votes weigh 1 / (1 + (d / this)²), d the pixel's ground distance from `base_link`, so
    /// a cell seen both near and far is decided by the near views, whose BEV pixels come
    /// from many camera pixels where far ones are stretched from few (`None`: equal votes).
    pub range_weight_half_m: Option<f64>,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            resolution_m: DEFAULT_RESOLUTION_M,
            fusion: Fusion::default(),
            margin_m: DEFAULT_MARGIN_M,
            // Off: on the ladder's seed 205 the same masks fused with votes weighted at 1.5 m
            // gave 73.7 % map accuracy against 74.0 % with equal votes (87.4 against 88.8 %
            // for masks trained on true clip classes; docs/mapping.md).
            range_weight_half_m: None,
        }
    }
}

/// Why map building failed; parameter errors name the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    #[error("resolution_m must be a finite number in [0.005, 10] m, got {0}")]
    BadResolution(f64),
    #[error("margin_m must be a finite number in [0, 100] m, got {0}")]
    BadMargin(f64),
    #[error("range_weight_half_m must be a finite number in [0.05, 100] m or null, got {0}")]
    BadRangeWeight(f64),
    #[error("num_classes must be in 1..={MAX_CLASSES}, got {0}")]
    BadNumClasses(usize),
    #[error("bev: {0}")]
    BadBev(String),
    #[error("the confidence layer has {got} cells, the map {expected}")]
    BadEvidence { expected: usize, got: usize },
    #[error("frame {frame}: the mask has {got} pixels, the BEV grid {expected}")]
    MaskSize {
        frame: usize,
        expected: usize,
        got: usize,
    },
    #[error("frame {frame}: pixel {pixel} has class {class}, not in [0, {num_classes}) or 255")]
    ClassOutOfRange {
        frame: usize,
        pixel: usize,
        class: u8,
        num_classes: usize,
    },
    #[error("frame {frame}: Bayes fusion needs class probabilities ({expected} values, K x H x W), got {got}")]
    ProbabilitiesSize {
        frame: usize,
        expected: usize,
        got: usize,
    },
    #[error("frame {frame}: confidence fusion needs each pixel's confidence ({expected} values, H x W), got {got}")]
    ConfidenceSize {
        frame: usize,
        expected: usize,
        got: usize,
    },
    #[error("frame {frame}: the pose is not finite")]
    BadPose { frame: usize },
    #[error("no frame saw any ground: the map would be empty")]
    NothingSeen,
    #[error("the map would be {width} x {height} cells; at most {MAX_MAP_CELLS} cells")]
    TooLarge { width: usize, height: usize },
    #[error(transparent)]
    Raster(#[from] RasterError),
}

impl MapParams {
    pub fn validate(&self) -> Result<(), MapError> {
        if !(self.resolution_m.is_finite() && (0.005..=10.0).contains(&self.resolution_m)) {
            return Err(MapError::BadResolution(self.resolution_m));
        }
        if !(self.margin_m.is_finite() && (0.0..=100.0).contains(&self.margin_m)) {
            return Err(MapError::BadMargin(self.margin_m));
        }
        if let Some(h) = self.range_weight_half_m {
            if !(h.is_finite() && (0.05..=100.0).contains(&h)) {
                return Err(MapError::BadRangeWeight(h));
            }
        }
        Ok(())
    }
}

/// One frame's segmentation: its class mask (BEV grid, row-major, 255 = unseen) and, for
/// Bayes fusion, its class probabilities (K × H × W, class-major, each pixel's softmax); for
/// confidence fusion, each pixel's max softmax (H × W).
#[derive(Debug, Clone, Copy)]
pub struct FrameLabels<'a> {
    pub mask: &'a [u8],
    pub probabilities: Option<&'a [f32]>,
    pub confidence: Option<&'a [f32]>,
}

/// How many votes the known cells received.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VoteStats {
    /// Frames fused.
    pub frames: usize,
    /// Frames passed to [`MapBuilder::add_frame_at`] outside the trajectory's time span.
    pub frames_skipped: usize,
    /// BEV pixels that voted, over all frames.
    pub votes: u64,
    /// Map cells with at least one vote.
    pub known_cells: usize,
    pub min_votes_per_cell: u32,
    pub mean_votes_per_cell: f64,
    pub max_votes_per_cell: u32,
}

/// The fused map: the class raster, how sure it is of each cell, and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedMap {
    pub grid: ClassGrid,
    pub evidence: CellEvidence,
    pub num_classes: usize,
    pub params: MapParams,
    pub stats: VoteStats,
}

/// How sure the map is of each cell, row-major like its raster.
#[derive(Debug, Clone, PartialEq)]
pub struct CellEvidence {
    /// The winning class's share of the cell's weighted votes (its posterior under Bayes
    /// fusion), in (0, 1]; 0 where the cell is unknown. Low where frames disagree: class
    /// boundaries that pose noise blurs, and terrain the net is unsure of.
    pub confidence: Vec<f32>,
    /// BEV pixels that voted for the cell, over all frames.
    pub observations: Vec<u32>,
}

impl CellEvidence {
    /// Full confidence and one observation in every known cell of `grid` (a map given, not
    /// fused: the ground truth, a test's).
    pub fn certain(grid: &ClassGrid) -> Self {
        let known = |c: &u8| u32::from(*c != UNKNOWN_CLASS);
        Self {
            confidence: grid.cells().iter().map(|c| known(c) as f32).collect(),
            observations: grid.cells().iter().map(known).collect(),
        }
    }
}

/// `grid` with every known cell whose confidence is below `min_confidence` made unknown, so
/// that a planner prices doubtful ground as ground never seen; `confidence` is per cell,
/// row-major (a [`CellEvidence`]'s, or one read back from a stored map).
pub fn doubtful_as_unknown(
    grid: &ClassGrid,
    confidence: &[f32],
    min_confidence: f32,
) -> Result<ClassGrid, MapError> {
    if confidence.len() != grid.cells().len() {
        return Err(MapError::BadEvidence {
            expected: grid.cells().len(),
            got: confidence.len(),
        });
    }
    let cells = grid
        .cells()
        .iter()
        .zip(confidence)
        .map(|(&class, &c)| {
            if c < min_confidence {
                UNKNOWN_CLASS
            } else {
                class
            }
        })
        .collect();
    Ok(ClassGrid::new(*grid.georef(), cells)?)
}

/// Per-cell accumulators of one tile: K values per cell (counts or log-probability sums),
/// class-minor, and the number of votes per cell.
#[derive(Debug, Clone)]
struct Tile {
    scores: Vec<f32>,
    counts: Vec<u32>,
}

/// Fuses frames one at a time into a world raster.
#[derive(Debug)]
pub struct MapBuilder {
    params: MapParams,
    num_classes: usize,
    /// `base_link` ground position of every BEV pixel centre, row-major.
    pixel_ground: Vec<(f64, f64)>,
    /// Weight of each BEV pixel's vote (see [`MapParams::range_weight_half_m`]).
    pixel_weight: Vec<f32>,
    tiles: HashMap<(i64, i64), Tile>,
    frames: usize,
    frames_skipped: usize,
    votes: u64,
}

/// The `base_link` ground position of every BEV pixel centre, row-major.
pub(crate) fn bev_pixel_ground(bev: &BevGrid) -> Vec<(f64, f64)> {
    let (w, h) = (bev.width(), bev.height());
    (0..h)
        .flat_map(|row| (0..w).map(move |col| BevCell { row, col }))
        .map(|cell| bev.cell_centre(cell))
        .collect()
}

impl MapBuilder {
    /// A builder for masks on `bev` with `num_classes` classes.
    pub fn new(params: MapParams, bev: &BevGrid, num_classes: usize) -> Result<Self, MapError> {
        params.validate()?;
        if !(1..=MAX_CLASSES).contains(&num_classes) {
            return Err(MapError::BadNumClasses(num_classes));
        }
        bev.validate()
            .map_err(|e| MapError::BadBev(e.to_string()))?;
        let pixel_ground = bev_pixel_ground(bev);
        let pixel_weight = pixel_ground
            .iter()
            .map(|&(x, y)| range_weight(x.hypot(y), params.range_weight_half_m))
            .collect();
        Ok(Self {
            params,
            num_classes,
            pixel_ground,
            pixel_weight,
            tiles: HashMap::new(),
            frames: 0,
            frames_skipped: 0,
            votes: 0,
        })
    }

    /// Votes one frame's seen pixels into the map; `pose` is `base_link` in `world` at the
    /// frame's timestamp. The frame is checked whole before any of it is counted.
    pub fn add_frame(&mut self, pose: &Pose, labels: FrameLabels<'_>) -> Result<(), MapError> {
        let frame = self.frames;
        self.check_frame(frame, pose, &labels)?;
        let probabilities = match self.params.fusion {
            Fusion::Bayes => labels.probabilities,
            Fusion::Majority | Fusion::Confidence => None,
        };
        let confidence = match self.params.fusion {
            Fusion::Confidence => labels.confidence,
            Fusion::Majority | Fusion::Bayes => None,
        };
        let pixels = self.pixel_ground.len();
        let k = self.num_classes;
        let r = self.params.resolution_m;
        for (pixel, &class) in labels.mask.iter().enumerate() {
            if class == UNKNOWN_CLASS {
                continue;
            }
            let (x, y) = self.pixel_ground[pixel];
            let world = pose * Point3::new(x, y, 0.0);
            let ix = (world.x / r).floor() as i64;
            let iy = (world.y / r).floor() as i64;
            let tile = self
                .tiles
                .entry((ix >> TILE_SHIFT, iy >> TILE_SHIFT))
                .or_insert_with(|| Tile {
                    scores: vec![0.0; TILE_CELLS * k],
                    counts: vec![0; TILE_CELLS],
                });
            let local = tile_local(ix, iy);
            tile.counts[local] += 1;
            let scores = &mut tile.scores[local * k..(local + 1) * k];
            let weight = self.pixel_weight[pixel] * confidence.map_or(1.0, |c| c[pixel]);
            match probabilities {
                None => scores[class as usize] += weight,
                Some(probs) => {
                    for (c, score) in scores.iter_mut().enumerate() {
                        *score += weight * probs[c * pixels + pixel].max(MIN_PROBABILITY).ln();
                    }
                }
            }
            self.votes += 1;
        }
        self.frames += 1;
        Ok(())
    }

    /// Votes a frame taken at time `t` by the trajectory's pose then; a frame outside the
    /// trajectory's span is skipped and counted (contract §2), and `false` returned.
    pub fn add_frame_at(
        &mut self,
        trajectory: &Trajectory,
        t: f64,
        labels: FrameLabels<'_>,
    ) -> Result<bool, MapError> {
        match trajectory.pose_at(t) {
            Some(pose) => self.add_frame(&pose, labels).map(|()| true),
            None => {
                self.frames_skipped += 1;
                Ok(false)
            }
        }
    }

    fn check_frame(&self, frame: usize, pose: &Pose, labels: &FrameLabels) -> Result<(), MapError> {
        let pixels = self.pixel_ground.len();
        if labels.mask.len() != pixels {
            return Err(MapError::MaskSize {
                frame,
                expected: pixels,
                got: labels.mask.len(),
            });
        }
        let finite = pose.translation.vector.iter().all(|v| v.is_finite())
            && pose.rotation.coords.iter().all(|v| v.is_finite());
        if !finite {
            return Err(MapError::BadPose { frame });
        }
        if let Some((pixel, &class)) = labels
            .mask
            .iter()
            .enumerate()
            .find(|(_, &c)| c != UNKNOWN_CLASS && c as usize >= self.num_classes)
        {
            return Err(MapError::ClassOutOfRange {
                frame,
                pixel,
                class,
                num_classes: self.num_classes,
            });
        }
        match self.params.fusion {
            Fusion::Majority => {}
            Fusion::Bayes => {
                let expected = pixels * self.num_classes;
                let got = labels.probabilities.map_or(0, <[f32]>::len);
                if got != expected {
                    return Err(MapError::ProbabilitiesSize {
                        frame,
                        expected,
                        got,
                    });
                }
            }
            Fusion::Confidence => {
                let got = labels.confidence.map_or(0, <[f32]>::len);
                if got != pixels {
                    return Err(MapError::ConfidenceSize {
                        frame,
                        expected: pixels,
                        got,
                    });
                }
            }
        }
        Ok(())
    }

    /// Frames fused so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The fused raster: the voted cells' bounding box plus the margin, each cell its winning
    /// class, 255 where no pixel voted.
    pub fn finish(self) -> Result<FusedMap, MapError> {
        let (georef, min_ix, max_iy) = self.extent()?;
        let k = self.num_classes;
        let mut cells = vec![UNKNOWN_CLASS; georef.len()];
        let mut confidence = vec![0.0f32; georef.len()];
        let mut observations = vec![0u32; georef.len()];
        let mut known = Vec::new();
        for (&(tx, ty), tile) in &self.tiles {
            for local in 0..TILE_CELLS {
                let count = tile.counts[local];
                if count == 0 {
                    continue;
                }
                let ix = (tx << TILE_SHIFT) + (local % TILE_SIDE) as i64;
                let iy = (ty << TILE_SHIFT) + (local / TILE_SIDE) as i64;
                let col = (ix - min_ix) as usize;
                let row = (max_iy - iy) as usize;
                let scores = &tile.scores[local * k..(local + 1) * k];
                let cell = row * georef.width + col;
                cells[cell] = winner(scores);
                confidence[cell] = winner_share(scores, self.params.fusion);
                observations[cell] = count;
                known.push(count);
            }
        }
        let mut stats = vote_stats(self.frames, self.votes, &known);
        stats.frames_skipped = self.frames_skipped;
        Ok(FusedMap {
            grid: ClassGrid::new(georef, cells)?,
            evidence: CellEvidence {
                confidence,
                observations,
            },
            num_classes: k,
            params: self.params,
            stats,
        })
    }

    /// The georeference of the finished raster, and the world cell indices of its left column
    /// and top row (margin included).
    fn extent(&self) -> Result<(GridGeoref, i64, i64), MapError> {
        let mut bounds: Option<[i64; 4]> = None;
        for (&(tx, ty), tile) in &self.tiles {
            for (local, _) in tile.counts.iter().enumerate().filter(|(_, &n)| n > 0) {
                let ix = (tx << TILE_SHIFT) + (local % TILE_SIDE) as i64;
                let iy = (ty << TILE_SHIFT) + (local / TILE_SIDE) as i64;
                let b = bounds.get_or_insert([ix, iy, ix, iy]);
                *b = [b[0].min(ix), b[1].min(iy), b[2].max(ix), b[3].max(iy)];
            }
        }
        let [min_ix, min_iy, max_ix, max_iy] = bounds.ok_or(MapError::NothingSeen)?;
        let r = self.params.resolution_m;
        // A hair under a whole number of cells stays that number (0.5 / 0.05 is 10.000000000000002).
        let margin = ((self.params.margin_m / r) - 1e-9).ceil().max(0.0) as i64;
        let (min_ix, min_iy) = (min_ix - margin, min_iy - margin);
        let (max_ix, max_iy) = (max_ix + margin, max_iy + margin);
        let width = (max_ix - min_ix + 1) as usize;
        let height = (max_iy - min_iy + 1) as usize;
        if width.saturating_mul(height) > MAX_MAP_CELLS {
            return Err(MapError::TooLarge { width, height });
        }
        let georef = GridGeoref {
            resolution: r,
            origin: [min_ix as f64 * r, min_iy as f64 * r],
            width,
            height,
        };
        Ok((georef, min_ix, max_iy))
    }
}

/// A vote's weight at ground distance `d_m` from `base_link`.
fn range_weight(d_m: f64, half_m: Option<f64>) -> f32 {
    match half_m {
        Some(h) => (1.0 / (1.0 + (d_m / h).powi(2))) as f32,
        None => 1.0,
    }
}

/// Index of a world cell inside its tile (row-major by y then x).
fn tile_local(ix: i64, iy: i64) -> usize {
    let mask = TILE_SIDE as i64 - 1;
    ((iy & mask) as usize) * TILE_SIDE + (ix & mask) as usize
}

/// The class with the largest score; the first (lowest index) on ties.
fn winner(scores: &[f32]) -> u8 {
    let mut best = 0;
    for (c, &s) in scores.iter().enumerate().skip(1) {
        if s > scores[best] {
            best = c;
        }
    }
    best as u8
}

/// The winner's share of a cell's scores: of the (weighted) vote counts, or, for Bayes'
/// log-probability sums, its posterior 1 / Σ exp(s_c − s_winner).
fn winner_share(scores: &[f32], fusion: Fusion) -> f32 {
    let best = scores[usize::from(winner(scores))];
    match fusion {
        Fusion::Bayes => 1.0 / scores.iter().map(|&s| (s - best).exp()).sum::<f32>(),
        Fusion::Majority | Fusion::Confidence => {
            let total: f32 = scores.iter().sum();
            if total > 0.0 {
                best / total
            } else {
                // Every vote weighed 0 (confidence 0 everywhere): seen, but no evidence.
                0.0
            }
        }
    }
}

fn vote_stats(frames: usize, votes: u64, known: &[u32]) -> VoteStats {
    let total: u64 = known.iter().map(|&n| u64::from(n)).sum();
    VoteStats {
        frames,
        frames_skipped: 0,
        votes,
        known_cells: known.len(),
        min_votes_per_cell: known.iter().copied().min().unwrap_or(0),
        mean_votes_per_cell: if known.is_empty() {
            0.0
        } else {
            total as f64 / known.len() as f64
        },
        max_votes_per_cell: known.iter().copied().max().unwrap_or(0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::pose_from_xyzw;
    use crate::planning::GridCell;

    /// A 1 m × 1 m BEV grid, 0.1 m pixels: x in [1, 2], y in [-0.5, 0.5].
    fn bev() -> BevGrid {
        BevGrid {
            x_min_m: 1.0,
            x_max_m: 2.0,
            y_min_m: -0.5,
            y_max_m: 0.5,
            resolution_m: 0.1,
        }
    }

    fn params(fusion: Fusion) -> MapParams {
        MapParams {
            resolution_m: 0.25,
            fusion,
            margin_m: 0.0,
            range_weight_half_m: None,
        }
    }

    /// Left half (y > 0, columns 0..5) class 0, right half class 1.
    fn left_right_mask() -> Vec<u8> {
        let g = bev();
        let mut mask = vec![0u8; g.width() * g.height()];
        for row in 0..g.height() {
            for col in g.width() / 2..g.width() {
                mask[row * g.width() + col] = 1;
            }
        }
        mask
    }

    fn yaw_pose(x: f64, y: f64, yaw: f64) -> Pose {
        let (s, c) = (yaw / 2.0).sin_cos();
        pose_from_xyzw([x, y, 0.0], [0.0, 0.0, s, c]).unwrap()
    }

    fn majority(mask: &[u8]) -> FrameLabels<'_> {
        FrameLabels {
            mask,
            probabilities: None,
            confidence: None,
        }
    }

    #[test]
    fn near_views_outvote_more_numerous_far_ones_when_votes_weigh_range() {
        let g = BevGrid {
            x_min_m: 1.0,
            x_max_m: 5.0,
            y_min_m: -0.5,
            y_max_m: 0.5,
            resolution_m: 0.1,
        };
        let n = g.width() * g.height();
        let (zeros, ones) = (vec![0u8; n], vec![1u8; n]);
        let fused = |half: Option<f64>| {
            let p = MapParams {
                range_weight_half_m: half,
                ..params(Fusion::Majority)
            };
            let mut b = MapBuilder::new(p, &g, 2).unwrap();
            // World x in [1, 2] is seen once from 1-2 m (class 0), twice from 4-5 m (class 1).
            b.add_frame(&yaw_pose(0.0, 0.0, 0.0), majority(&zeros))
                .unwrap();
            for _ in 0..2 {
                b.add_frame(&yaw_pose(-3.0, 0.0, 0.0), majority(&ones))
                    .unwrap();
            }
            b.finish().unwrap().grid.class_at(1.6, 0.1)
        };
        assert_eq!(fused(None), Some(1), "equal votes: the two far views win");
        assert_eq!(
            fused(Some(1.5)),
            Some(0),
            "range-weighted: the near view wins"
        );
        assert!((range_weight(1.5, Some(1.5)) - 0.5).abs() < 1e-6);
        assert_eq!(range_weight(9.0, None), 1.0);
    }

    #[test]
    fn a_robot_at_a_known_pose_lands_classes_in_the_right_world_cells() {
        let mut b = MapBuilder::new(params(Fusion::Majority), &bev(), 2).unwrap();
        b.add_frame(&yaw_pose(10.0, 20.0, 0.0), majority(&left_right_mask()))
            .unwrap();
        let map = b.finish().unwrap();
        let g = map.grid.georef();
        // Seen ground: x in [11, 12], y in [19.5, 20.5], 4 × 4 cells of 0.25 m.
        assert_eq!(g.origin, [11.0, 19.5]);
        assert_eq!((g.width, g.height), (4, 4));
        // The robot's left (y > 20) is class 0, its right class 1.
        assert_eq!(map.grid.class_at(11.5, 20.3), Some(0));
        assert_eq!(map.grid.class_at(11.5, 19.7), Some(1));
        // Every cell got 2.5 × 2.5 pixels' worth of votes: 6.25 on average, 100 in all.
        assert_eq!(map.stats.votes, 100);
        assert_eq!(map.stats.known_cells, 16);
        assert!((map.stats.mean_votes_per_cell - 6.25).abs() < 1e-12);
    }

    #[test]
    fn a_pose_rotated_by_90_degrees_turns_the_mask() {
        let mut b = MapBuilder::new(params(Fusion::Majority), &bev(), 2).unwrap();
        // Facing +y: forward is world +y, the robot's left is world −x.
        let pose = yaw_pose(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        b.add_frame(&pose, majority(&left_right_mask())).unwrap();
        let map = b.finish().unwrap();
        let g = map.grid.georef();
        // Seen ground: x in [−0.5, 0.5], y in [1, 2].
        assert!((g.origin[0] + 0.5).abs() < 1e-9 && (g.origin[1] - 1.0).abs() < 1e-9);
        assert_eq!((g.width, g.height), (4, 4));
        assert_eq!(map.grid.class_at(-0.3, 1.5), Some(0));
        assert_eq!(map.grid.class_at(0.3, 1.5), Some(1));
        // The top row (largest y) is the far edge of the BEV.
        assert_eq!(map.grid.class(GridCell { row: 0, col: 0 }), 0);
        assert_eq!(map.grid.class(GridCell { row: 0, col: 3 }), 1);
    }

    #[test]
    fn majority_of_three_conflicting_frames_and_ties_to_the_lowest_class() {
        let g = bev();
        let n = g.width() * g.height();
        let pose = yaw_pose(0.0, 0.0, 0.0);
        let mut b = MapBuilder::new(params(Fusion::Majority), &g, 3).unwrap();
        for class in [2u8, 1, 2] {
            b.add_frame(&pose, majority(&vec![class; n])).unwrap();
        }
        let map = b.finish().unwrap();
        assert!(map.grid.cells().iter().all(|&c| c == 2));
        assert_eq!(map.stats.frames, 3);
        // Every cell: two of the votes that fell on it of three for the winner.
        let known = |i: &usize| map.grid.cells()[*i] != UNKNOWN_CLASS;
        let cells: Vec<usize> = (0..map.grid.cells().len()).filter(known).collect();
        assert!(!cells.is_empty());
        for &i in &cells {
            let votes = map.evidence.observations[i];
            assert_eq!(votes % 3, 0, "each frame votes alike");
            assert!((map.evidence.confidence[i] - 2.0 / 3.0).abs() < 1e-6);
        }
        let doubtful = doubtful_as_unknown(&map.grid, &map.evidence.confidence, 0.7).unwrap();
        assert!(doubtful.cells().iter().all(|&c| c == UNKNOWN_CLASS));
        let kept = doubtful_as_unknown(&map.grid, &map.evidence.confidence, 0.6).unwrap();
        assert_eq!(kept, map.grid);

        let mut b = MapBuilder::new(params(Fusion::Majority), &g, 3).unwrap();
        for class in [2u8, 1] {
            b.add_frame(&pose, majority(&vec![class; n])).unwrap();
        }
        let map = b.finish().unwrap();
        assert!(map.grid.cells().iter().all(|&c| c == 1));
    }

    #[test]
    fn unseen_pixels_do_not_vote_and_the_margin_is_unknown() {
        let g = bev();
        let mut mask = vec![UNKNOWN_CLASS; g.width() * g.height()];
        // Only the BEV's nearest row, right-most pixel: x = 1.05, y = −0.45.
        mask[(g.height() - 1) * g.width() + g.width() - 1] = 1;
        let mut p = params(Fusion::Majority);
        p.margin_m = 0.5;
        let mut b = MapBuilder::new(p, &g, 2).unwrap();
        b.add_frame(&yaw_pose(0.0, 0.0, 0.0), majority(&mask))
            .unwrap();
        let map = b.finish().unwrap();
        let geo = map.grid.georef();
        // The cell [1.0, 1.25) × [−0.5, −0.25) plus 2 cells of margin on each side.
        assert_eq!((geo.width, geo.height), (5, 5));
        assert_eq!(geo.origin, [0.5, -1.0]);
        assert_eq!(map.grid.class_at(1.05, -0.45), Some(1));
        let known = map.grid.cells().iter().filter(|&&c| c != 255).count();
        assert_eq!(known, 1);
        assert_eq!(map.stats.known_cells, 1);
    }

    #[test]
    fn the_winner_share_is_the_vote_share_or_the_bayes_posterior() {
        assert!((winner_share(&[1.0, 3.0], Fusion::Majority) - 0.75).abs() < 1e-6);
        assert_eq!(winner_share(&[0.0, 0.0], Fusion::Confidence), 0.0);
        // log p sums ln 0.2 and ln 0.8: the posterior of class 1 is 0.8.
        let bayes = winner_share(&[0.2f32.ln(), 0.8f32.ln()], Fusion::Bayes);
        assert!((bayes - 0.8).abs() < 1e-6);
    }

    #[test]
    fn bayes_and_majority_differ_where_confidence_matters() {
        let g = bev();
        let n = g.width() * g.height();
        let pose = yaw_pose(0.0, 0.0, 0.0);
        // Two frames weakly for class 0 (0.55), one strongly for class 1 (0.99).
        let frames: [(u8, [f32; 2]); 3] = [(0, [0.55, 0.45]), (0, [0.55, 0.45]), (1, [0.01, 0.99])];
        let mut fused = Vec::new();
        for fusion in [Fusion::Majority, Fusion::Bayes] {
            let mut b = MapBuilder::new(params(fusion), &g, 2).unwrap();
            for (class, p) in frames {
                let mask = vec![class; n];
                let probs: Vec<f32> = p.iter().flat_map(|&v| std::iter::repeat_n(v, n)).collect();
                b.add_frame(
                    &pose,
                    FrameLabels {
                        mask: &mask,
                        probabilities: Some(&probs),
                        confidence: None,
                    },
                )
                .unwrap();
            }
            fused.push(b.finish().unwrap());
        }
        assert!(fused[0].grid.cells().iter().all(|&c| c == 0));
        assert!(fused[1].grid.cells().iter().all(|&c| c == 1));
    }

    #[test]
    fn confidence_fusion_lets_sure_views_outvote_doubtful_ones() {
        let g = bev();
        let n = g.width() * g.height();
        let pose = yaw_pose(0.0, 0.0, 0.0);
        // Two doubtful views of class 0 (0.4 each) against one sure view of class 1 (0.95).
        let frames: [(u8, f32); 3] = [(0, 0.4), (0, 0.4), (1, 0.95)];
        let mut fused = Vec::new();
        for fusion in [Fusion::Majority, Fusion::Confidence] {
            let mut b = MapBuilder::new(params(fusion), &g, 2).unwrap();
            for (class, c) in frames {
                let (mask, confidence) = (vec![class; n], vec![c; n]);
                let labels = FrameLabels {
                    mask: &mask,
                    probabilities: None,
                    confidence: Some(&confidence),
                };
                b.add_frame(&pose, labels).unwrap();
            }
            fused.push(b.finish().unwrap());
        }
        assert!(fused[0].grid.cells().iter().all(|&c| c == 0));
        assert!(fused[1].grid.cells().iter().all(|&c| c == 1));
        // The default fusion of a map job with empty params.
        assert_eq!(MapParams::default().fusion, Fusion::Confidence);
        // Confidence fusion without confidences is refused, naming what is missing.
        let mut b = MapBuilder::new(params(Fusion::Confidence), &g, 2).unwrap();
        assert!(matches!(
            b.add_frame(&pose, majority(&vec![0; n])),
            Err(MapError::ConfidenceSize { got: 0, .. })
        ));
    }

    #[test]
    fn extent_snaps_to_the_resolution_at_negative_coordinates() {
        let mut b = MapBuilder::new(params(Fusion::Majority), &bev(), 2).unwrap();
        b.add_frame(&yaw_pose(-3.13, -7.07, 0.0), majority(&left_right_mask()))
            .unwrap();
        let map = b.finish().unwrap();
        let g = map.grid.georef();
        for v in g.origin {
            let cells = v / 0.25;
            assert!(
                (cells - cells.round()).abs() < 1e-9,
                "{v} is not on the 0.25 grid"
            );
        }
        // Seen x in [−2.13, −1.13] → cells from −2.25 to −1.0 exclusive: 5 columns.
        assert_eq!(g.origin[0], -2.25);
        assert_eq!(g.width, 5);
    }

    #[test]
    fn bad_inputs_are_rejected_naming_the_field() {
        let mut p = params(Fusion::Majority);
        p.resolution_m = 0.0;
        assert_eq!(
            MapBuilder::new(p, &bev(), 2).unwrap_err(),
            MapError::BadResolution(0.0)
        );
        assert!(MapBuilder::new(p, &bev(), 2)
            .unwrap_err()
            .to_string()
            .starts_with("resolution_m"));
        p = params(Fusion::Majority);
        p.margin_m = -1.0;
        assert!(MapBuilder::new(p, &bev(), 2)
            .unwrap_err()
            .to_string()
            .starts_with("margin_m"));
        assert_eq!(
            MapBuilder::new(params(Fusion::Majority), &bev(), 0).unwrap_err(),
            MapError::BadNumClasses(0)
        );
        let mut b = MapBuilder::new(params(Fusion::Majority), &bev(), 2).unwrap();
        let pose = yaw_pose(0.0, 0.0, 0.0);
        assert!(matches!(
            b.add_frame(&pose, majority(&[0; 3])),
            Err(MapError::MaskSize { got: 3, .. })
        ));
        let mut mask = vec![0u8; 100];
        mask[42] = 7;
        assert!(matches!(
            b.add_frame(&pose, majority(&mask)),
            Err(MapError::ClassOutOfRange {
                pixel: 42,
                class: 7,
                ..
            })
        ));
        assert_eq!(b.finish().unwrap_err(), MapError::NothingSeen);
        let mut b = MapBuilder::new(params(Fusion::Bayes), &bev(), 2).unwrap();
        assert!(matches!(
            b.add_frame(&pose, majority(&[0; 100])),
            Err(MapError::ProbabilitiesSize { got: 0, .. })
        ));
    }

    /// A terrain of 1 m squares in three classes, on cell boundaries of every map resolution
    /// used here.
    fn checkerboard(x: f64, y: f64) -> u8 {
        ((x.floor() as i64 + 2 * y.floor() as i64).rem_euclid(3)) as u8
    }

    #[test]
    fn a_curved_drive_over_known_terrain_maps_it_back() {
        use crate::geometry::pose::StampedPose;
        // 20 s along a quarter circle of radius 10 m, heading along the arc, a pose every 0.5 s.
        let poses = (0..=40)
            .map(|k| {
                let t = k as f64 * 0.5;
                let a = t / 20.0 * std::f64::consts::FRAC_PI_2;
                let pose = yaw_pose(10.0 * a.sin(), 10.0 - 10.0 * a.cos(), a);
                StampedPose { t, pose }
            })
            .collect();
        let trajectory = Trajectory::new(poses).unwrap();
        let g = BevGrid {
            x_min_m: 1.0,
            x_max_m: 3.0,
            y_min_m: -1.0,
            y_max_m: 1.0,
            resolution_m: 0.02,
        };
        let p = MapParams {
            resolution_m: 0.05,
            fusion: Fusion::Majority,
            ..MapParams::default()
        };
        let mut b = MapBuilder::new(p, &g, 3).unwrap();
        // Frames at 5 Hz, two of them outside the trajectory.
        for k in -1..=101 {
            let t = k as f64 * 0.2;
            let Some(pose) = trajectory.pose_at(t) else {
                let labels = majority(&[]);
                assert!(!b.add_frame_at(&trajectory, t, labels).unwrap());
                continue;
            };
            // The true class under every pixel centre; the near corners unseen, as in a camera.
            let mask: Vec<u8> = (0..g.height())
                .flat_map(|row| (0..g.width()).map(move |col| BevCell { row, col }))
                .map(|cell| {
                    let (bx, by) = g.cell_centre(cell);
                    if bx < 1.5 && by.abs() > 0.5 {
                        return UNKNOWN_CLASS;
                    }
                    let w = pose * Point3::new(bx, by, 0.0);
                    checkerboard(w.x, w.y)
                })
                .collect();
            assert!(b.add_frame_at(&trajectory, t, majority(&mask)).unwrap());
        }
        let map = b.finish().unwrap();
        assert_eq!((map.stats.frames, map.stats.frames_skipped), (101, 2));
        let geo = *map.grid.georef();
        let (mut known, mut wrong) = (0, 0);
        for row in 0..geo.height {
            for col in 0..geo.width {
                let class = map.grid.class(GridCell { row, col });
                if class == UNKNOWN_CLASS {
                    continue;
                }
                known += 1;
                let [x, y] = geo.cell_centre(GridCell { row, col });
                wrong += usize::from(class != checkerboard(x, y));
            }
        }
        // Every pixel centre in a map cell sees that cell's true class; only points within
        // rounding of a square's edge can disagree.
        assert!(known > 10_000, "{known} known cells");
        assert!(wrong * 1000 <= known, "{wrong} of {known} cells wrong");
    }

    /// The contract's example BEV (4 m × 4 m at 0.02 m: 200 × 200 pixels, 5 classes), 600
    /// frames driving 0.05 m per frame. `cargo test --lib fusion_speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn fusion_speed_on_a_drive_sized_input() {
        let g = BevGrid {
            x_min_m: 1.0,
            x_max_m: 5.0,
            y_min_m: -2.0,
            y_max_m: 2.0,
            resolution_m: 0.02,
        };
        let n = g.width() * g.height();
        let mask: Vec<u8> = (0..n).map(|i| ((i / 37) % 5) as u8).collect();
        let probs: Vec<f32> = vec![0.2; 5 * n];
        let confidence: Vec<f32> = vec![0.6; n];
        for fusion in [Fusion::Majority, Fusion::Confidence, Fusion::Bayes] {
            let p = MapParams {
                fusion,
                ..MapParams::default()
            };
            let mut b = MapBuilder::new(p, &g, 5).unwrap();
            let started = std::time::Instant::now();
            for f in 0..600 {
                let pose = yaw_pose(
                    f as f64 * 0.05,
                    0.1 * (f as f64 * 0.01).sin(),
                    0.002 * f as f64,
                );
                let labels = FrameLabels {
                    mask: &mask,
                    probabilities: Some(&probs),
                    confidence: Some(&confidence),
                };
                b.add_frame(&pose, labels).unwrap();
            }
            let map = b.finish().unwrap();
            let secs = started.elapsed().as_secs_f64();
            println!(
                "{fusion:?}: 600 frames of {n} pixels in {secs:.2} s ({:.1} ms/frame), map {} x {}, {} known cells",
                secs * 1000.0 / 600.0,
                map.grid.georef().width,
                map.grid.georef().height,
                map.stats.known_cells
            );
        }
    }

    #[test]
    fn params_deserialize_with_defaults() {
        let p: MapParams = serde_json::from_str(r#"{"fusion": "bayes"}"#).unwrap();
        assert_eq!(p.fusion, Fusion::Bayes);
        assert_eq!(p.resolution_m, DEFAULT_RESOLUTION_M);
        assert!(serde_json::from_str::<MapParams>(r#"{"resolution": 1}"#).is_err());
    }
}

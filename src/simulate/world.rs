//! The simulated campus: a class raster of the ground (the ground truth every other part of the
//! simulator reads), laid out like the paper's Freiburg campus: asphalt roads with cobblestone
//! sidewalks, lawns crossed by gravel paths, cobblestone plazas, grass-paver parking lots and
//! gravel yards. Shapes are painted in order on a grass base, so the robot crosses many
//! class boundaries on any straight line.

use rand::seq::SliceRandom;
use rand::Rng;

use super::rng;
use super::texture::fbm;
use super::TerrainClass;

/// Side of the square world, metres.
pub const WORLD_SIZE_M: f64 = 160.0;
/// Cell size of the class raster; fine enough that boundaries look smooth in near frames.
pub const WORLD_RESOLUTION_M: f64 = 0.05;

/// A class raster in nav2 convention: `origin` is the world position of the lower-left corner of
/// the lower-left cell; row 0 is the top (largest y).
#[derive(Debug, Clone)]
pub struct WorldMap {
    pub resolution: f64,
    pub origin: [f64; 2],
    pub width: usize,
    pub height: usize,
    /// Row-major class indices, row 0 at the top.
    pub cells: Vec<u8>,
}

impl WorldMap {
    fn filled(class: TerrainClass) -> Self {
        let n = (WORLD_SIZE_M / WORLD_RESOLUTION_M).round() as usize;
        Self {
            resolution: WORLD_RESOLUTION_M,
            origin: [-WORLD_SIZE_M / 2.0, -WORLD_SIZE_M / 2.0],
            width: n,
            height: n,
            cells: vec![class as u8; n * n],
        }
    }

    /// The centre of cell (row, col): x = ox + (col + ½)·r, y = oy + (H − row − ½)·r.
    pub fn cell_centre(&self, row: usize, col: usize) -> (f64, f64) {
        (
            self.origin[0] + (col as f64 + 0.5) * self.resolution,
            self.origin[1] + (self.height as f64 - row as f64 - 0.5) * self.resolution,
        )
    }

    /// The (row, col) holding a world point, if inside the raster.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        // Truncation is floor here: negative values are rejected below.
        let col = (x - self.origin[0]) / self.resolution;
        let row_from_bottom = (y - self.origin[1]) / self.resolution;
        if col < 0.0
            || row_from_bottom < 0.0
            || col >= self.width as f64
            || row_from_bottom >= self.height as f64
        {
            return None;
        }
        Some((self.height - 1 - row_from_bottom as usize, col as usize))
    }

    /// The class index at a world point; ground outside the raster is lawn.
    #[inline]
    pub fn class_at(&self, x: f64, y: f64) -> u8 {
        match self.cell_of(x, y) {
            Some((row, col)) => self.cells[row * self.width + col],
            None => TerrainClass::Grass as u8,
        }
    }

    /// Whether a point lies at least `margin_m` inside the raster.
    pub fn contains_with_margin(&self, x: f64, y: f64, margin_m: f64) -> bool {
        let x_max = self.origin[0] + self.width as f64 * self.resolution;
        let y_max = self.origin[1] + self.height as f64 * self.resolution;
        x >= self.origin[0] + margin_m
            && x <= x_max - margin_m
            && y >= self.origin[1] + margin_m
            && y <= y_max - margin_m
    }

    /// The world with `count` terrain classes (3 to 5, [`TERRAIN_COUNTS`]): below 5 parking
    /// lots become asphalt (paved lots), below 4 gravel becomes cobblestone (paved paths), so
    /// the layout, the drive's reasons to turn and every other class stay as they were.
    pub fn keep_terrains(mut self, count: usize) -> Self {
        let merged = |class: u8| match TerrainClass::from_index(class) {
            Some(TerrainClass::ParkingLot) if count < 5 => TerrainClass::Asphalt as u8,
            Some(TerrainClass::Gravel) if count < 4 => TerrainClass::Cobblestone as u8,
            _ => class,
        };
        for cell in &mut self.cells {
            *cell = merged(*cell);
        }
        self
    }

    /// Share of cells per class.
    pub fn class_shares(&self) -> [f64; TerrainClass::COUNT] {
        let mut counts = [0usize; TerrainClass::COUNT];
        for &c in &self.cells {
            counts[c as usize] += 1;
        }
        counts.map(|c| c as f64 / self.cells.len() as f64)
    }

    /// Paints `class` where the shape's signed distance, roughened by noise of `roughness_m`,
    /// is negative.
    fn paint(&mut self, shape: &Shape, class: TerrainClass, roughness_m: f64, salt: u32) {
        // A band along a polyline is the union of its segments' bands: painting them one by
        // one keeps each bounding box tight (a curved road's box would be the whole world).
        if let Shape::Stroke { points, width } = shape {
            if points.len() > 2 {
                for pair in points.windows(2) {
                    let segment = Shape::Stroke {
                        points: pair.to_vec(),
                        width: *width,
                    };
                    self.paint(&segment, class, roughness_m, salt);
                }
                return;
            }
        }
        let (x0, y0, x1, y1) = shape.bbox(roughness_m);
        let (Some((r_top, c_left)), Some((r_bottom, c_right))) = (
            self.cell_of(x0.max(self.origin[0]), y1.min(-self.origin[1] - 1e-9)),
            self.cell_of(x1.min(-self.origin[0] - 1e-9), y0.max(self.origin[1])),
        ) else {
            return;
        };
        for row in r_top..=r_bottom {
            for col in c_left..=c_right {
                let (x, y) = self.cell_centre(row, col);
                let mut d = shape.signed_distance(x, y);
                if roughness_m > 0.0 && d.abs() < roughness_m {
                    d += roughness_m
                        * (2.0 * fbm(x as f32 * 0.6, y as f32 * 0.6, 3, salt) - 1.0) as f64;
                }
                if d < 0.0 {
                    self.cells[row * self.width + col] = class as u8;
                }
            }
        }
    }
}

/// A region outline, by its signed distance (negative inside).
#[derive(Debug, Clone)]
enum Shape {
    /// A rotated rectangle with rounded corners.
    Rect {
        centre: (f64, f64),
        half: (f64, f64),
        angle: f64,
        corner_m: f64,
    },
    /// A disk whose radius wobbles with angle (gravel yards, flower-bed lawns).
    Blob {
        centre: (f64, f64),
        radius: f64,
        wobble: [(f64, f64); 3],
    },
    /// A band of `width` along a polyline (roads, paths, sidewalks).
    Stroke { points: Vec<(f64, f64)>, width: f64 },
}

impl Shape {
    fn bbox(&self, pad: f64) -> (f64, f64, f64, f64) {
        let (x0, y0, x1, y1) = match self {
            Shape::Rect { centre, half, .. } => {
                let r = (half.0 * half.0 + half.1 * half.1).sqrt();
                (centre.0 - r, centre.1 - r, centre.0 + r, centre.1 + r)
            }
            Shape::Blob { centre, radius, .. } => {
                let r = radius * 1.5;
                (centre.0 - r, centre.1 - r, centre.0 + r, centre.1 + r)
            }
            Shape::Stroke { points, width } => {
                let fold = |f: fn(f64, f64) -> f64, init: f64, k: usize| {
                    points
                        .iter()
                        .map(|p| if k == 0 { p.0 } else { p.1 })
                        .fold(init, f)
                };
                let h = width / 2.0;
                (
                    fold(f64::min, f64::INFINITY, 0) - h,
                    fold(f64::min, f64::INFINITY, 1) - h,
                    fold(f64::max, f64::NEG_INFINITY, 0) + h,
                    fold(f64::max, f64::NEG_INFINITY, 1) + h,
                )
            }
        };
        (x0 - pad, y0 - pad, x1 + pad, y1 + pad)
    }

    fn signed_distance(&self, x: f64, y: f64) -> f64 {
        match self {
            Shape::Rect {
                centre,
                half,
                angle,
                corner_m,
            } => {
                let (s, c) = angle.sin_cos();
                let (dx, dy) = (x - centre.0, y - centre.1);
                let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
                let qx = lx.abs() - (half.0 - corner_m);
                let qy = ly.abs() - (half.1 - corner_m);
                let outside = (qx.max(0.0).powi(2) + qy.max(0.0).powi(2)).sqrt();
                outside + qx.max(qy).min(0.0) - corner_m
            }
            Shape::Blob {
                centre,
                radius,
                wobble,
            } => {
                let (dx, dy) = (x - centre.0, y - centre.1);
                let a = dy.atan2(dx);
                let k = wobble
                    .iter()
                    .enumerate()
                    .map(|(i, (amp, phase))| amp * ((i + 2) as f64 * a + phase).sin())
                    .sum::<f64>();
                (dx * dx + dy * dy).sqrt() - radius * (1.0 + k)
            }
            Shape::Stroke { points, width } => {
                let d = points
                    .windows(2)
                    .map(|s| segment_distance((x, y), s[0], s[1]))
                    .fold(f64::INFINITY, f64::min);
                d - width / 2.0
            }
        }
    }
}

fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (abx, aby) = (b.0 - a.0, b.1 - a.1);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 {
        (((p.0 - a.0) * abx + (p.1 - a.1) * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (cx, cy) = (a.0 + t * abx, a.1 + t * aby);
    ((p.0 - cx).powi(2) + (p.1 - cy).powi(2)).sqrt()
}

/// A quadratic Bézier curve as a polyline of `n` segments.
fn bezier(a: (f64, f64), c: (f64, f64), b: (f64, f64), n: usize) -> Vec<(f64, f64)> {
    (0..=n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let (u, v, w) = ((1.0 - t) * (1.0 - t), 2.0 * t * (1.0 - t), t * t);
            (u * a.0 + v * c.0 + w * b.0, u * a.1 + v * c.1 + w * b.1)
        })
        .collect()
}

/// What fills one block between the roads.
#[derive(Debug, Clone, Copy)]
enum BlockUse {
    ParkingLot,
    Plaza,
    RoundPlaza,
    GravelYard,
    LawnWithPaths,
}

/// How many terrain classes a world may have ([`WorldMap::keep_terrains`]).
pub const TERRAIN_COUNTS: std::ops::RangeInclusive<usize> = 3..=5;

/// Lays out the campus for a seed.
pub fn generate(seed: u64) -> WorldMap {
    let mut rng = rng::stream(seed, "world", 0);
    let mut world = WorldMap::filled(TerrainClass::Grass);
    let half = WORLD_SIZE_M / 2.0;

    // Three roads each way split the campus into a 4 x 4 grid of blocks of about 40 m.
    let mut road_x = Vec::new();
    let mut road_y = Vec::new();
    for k in 0..3 {
        let base = -half + 40.0 * (k + 1) as f64;
        road_x.push(base + rng.random_range(-5.0..5.0));
        road_y.push(base + rng.random_range(-5.0..5.0));
    }
    let mut edges_x = vec![-half];
    edges_x.extend(&road_x);
    edges_x.push(half);
    let mut edges_y = vec![-half];
    edges_y.extend(&road_y);
    edges_y.push(half);

    let mut uses = vec![
        BlockUse::ParkingLot,
        BlockUse::ParkingLot,
        BlockUse::ParkingLot,
        BlockUse::Plaza,
        BlockUse::Plaza,
        BlockUse::RoundPlaza,
        BlockUse::RoundPlaza,
        BlockUse::GravelYard,
        BlockUse::GravelYard,
        BlockUse::GravelYard,
        BlockUse::LawnWithPaths,
        BlockUse::LawnWithPaths,
        BlockUse::LawnWithPaths,
        BlockUse::LawnWithPaths,
        BlockUse::Plaza,
        BlockUse::ParkingLot,
    ];
    uses.shuffle(&mut rng);

    let mut salt = 1u32;
    let mut next_salt = || {
        salt += 1;
        salt
    };
    for (b, block_use) in uses.iter().enumerate() {
        let (i, j) = (b % 4, b / 4);
        let (bx0, bx1) = (edges_x[i], edges_x[i + 1]);
        let (by0, by1) = (edges_y[j], edges_y[j + 1]);
        let (cx, cy) = ((bx0 + bx1) / 2.0, (by0 + by1) / 2.0);
        let (hw, hh) = ((bx1 - bx0) / 2.0 - 4.0, (by1 - by0) / 2.0 - 4.0);
        match block_use {
            BlockUse::ParkingLot => {
                let half_size = (
                    hw * rng.random_range(0.6..0.95),
                    hh * rng.random_range(0.5..0.9),
                );
                let shift = (
                    rng.random_range(-1.0..1.0) * (hw - half_size.0),
                    rng.random_range(-1.0..1.0) * (hh - half_size.1),
                );
                let shape = Shape::Rect {
                    centre: (cx + shift.0, cy + shift.1),
                    half: half_size,
                    angle: 0.0,
                    corner_m: 1.0,
                };
                world.paint(&shape, TerrainClass::ParkingLot, 0.0, next_salt());
                // A lawn island in the middle of the larger lots.
                if half_size.0 > 12.0 {
                    let island = Shape::Rect {
                        centre: (cx + shift.0, cy + shift.1),
                        half: (half_size.0 * 0.6, 1.5),
                        angle: 0.0,
                        corner_m: 1.4,
                    };
                    world.paint(&island, TerrainClass::Grass, 0.0, next_salt());
                }
            }
            BlockUse::Plaza => {
                let shape = Shape::Rect {
                    centre: (cx, cy),
                    half: (
                        hw * rng.random_range(0.5..0.9),
                        hh * rng.random_range(0.5..0.9),
                    ),
                    angle: rng.random_range(-0.4..0.4),
                    corner_m: rng.random_range(0.5..4.0),
                };
                world.paint(&shape, TerrainClass::Cobblestone, 0.0, next_salt());
                // A round lawn or fountain bed in the plaza.
                let bed = Shape::Blob {
                    centre: (cx, cy),
                    radius: rng.random_range(2.0..4.0),
                    wobble: [(0.0, 0.0); 3],
                };
                world.paint(&bed, TerrainClass::Grass, 0.0, next_salt());
            }
            BlockUse::RoundPlaza => {
                let shape = Shape::Blob {
                    centre: (cx, cy),
                    radius: hw.min(hh) * rng.random_range(0.6..0.9),
                    wobble: [(0.0, 0.0); 3],
                };
                world.paint(&shape, TerrainClass::Cobblestone, 0.0, next_salt());
                // Gravel paths radiating from the plaza.
                for _ in 0..2 {
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    let r = hw.min(hh) + 4.0;
                    let end = (cx + r * a.cos(), cy + r * a.sin());
                    let ctrl = (
                        (cx + end.0) / 2.0 + rng.random_range(-5.0..5.0),
                        (cy + end.1) / 2.0 + rng.random_range(-5.0..5.0),
                    );
                    let path = Shape::Stroke {
                        points: bezier((cx, cy), ctrl, end, 16),
                        width: rng.random_range(1.8..3.0),
                    };
                    world.paint(&path, TerrainClass::Gravel, 0.15, next_salt());
                }
            }
            BlockUse::GravelYard => {
                let wobble = [
                    (rng.random_range(0.05..0.15), rng.random_range(0.0..6.3)),
                    (rng.random_range(0.03..0.1), rng.random_range(0.0..6.3)),
                    (rng.random_range(0.0..0.06), rng.random_range(0.0..6.3)),
                ];
                let shape = Shape::Blob {
                    centre: (
                        cx + rng.random_range(-4.0..4.0),
                        cy + rng.random_range(-4.0..4.0),
                    ),
                    radius: hw.min(hh) * rng.random_range(0.55..0.8),
                    wobble,
                };
                world.paint(&shape, TerrainClass::Gravel, 0.4, next_salt());
            }
            BlockUse::LawnWithPaths => {
                // Desire-line gravel paths from corner to corner across the lawn.
                for _ in 0..2 {
                    let corners = [(bx0, by0), (bx1, by0), (bx1, by1), (bx0, by1)];
                    let k = rng.random_range(0..4);
                    let (a, b) = (corners[k], corners[(k + 2) % 4]);
                    let ctrl = (
                        cx + rng.random_range(-10.0..10.0),
                        cy + rng.random_range(-10.0..10.0),
                    );
                    let path = Shape::Stroke {
                        points: bezier(a, ctrl, b, 24),
                        width: rng.random_range(1.6..2.8),
                    };
                    world.paint(&path, TerrainClass::Gravel, 0.15, next_salt());
                }
                // A small cobbled square where the paths meet.
                let square = Shape::Rect {
                    centre: (cx, cy),
                    half: (rng.random_range(3.0..6.0), rng.random_range(3.0..6.0)),
                    angle: rng.random_range(0.0..1.5),
                    corner_m: 0.5,
                };
                world.paint(&square, TerrainClass::Cobblestone, 0.0, next_salt());
            }
        }
    }

    // Small features scattered over the campus: bike-stand pavers, cobbled entrances, gravel
    // beds and lawn islands, so that boundaries come every few metres in places.
    let small = [
        TerrainClass::ParkingLot,
        TerrainClass::Cobblestone,
        TerrainClass::Gravel,
        TerrainClass::Grass,
    ];
    for k in 0..90 {
        let class = small[k % small.len()];
        let centre = (
            rng.random_range(-half + 8.0..half - 8.0),
            rng.random_range(-half + 8.0..half - 8.0),
        );
        let shape = if k % 2 == 0 {
            Shape::Rect {
                centre,
                half: (rng.random_range(1.5..4.0), rng.random_range(1.5..4.0)),
                angle: rng.random_range(0.0..1.6),
                corner_m: 0.3,
            }
        } else {
            Shape::Blob {
                centre,
                radius: rng.random_range(1.5..4.0),
                wobble: [
                    (rng.random_range(0.0..0.15), rng.random_range(0.0..6.3)),
                    (rng.random_range(0.0..0.1), rng.random_range(0.0..6.3)),
                    (0.0, 0.0),
                ],
            }
        };
        let roughness = if class == TerrainClass::Gravel {
            0.2
        } else {
            0.0
        };
        world.paint(&shape, class, roughness, next_salt());
    }

    // Roads on top: asphalt with a cobblestone sidewalk on one side.
    for (k, &x) in road_x.iter().enumerate() {
        let width = rng.random_range(5.0..7.0);
        let side = if k % 2 == 0 { 1.0 } else { -1.0 };
        let walk = Shape::Stroke {
            points: vec![
                (x + side * (width / 2.0 + 1.0), -half - 5.0),
                (x + side * (width / 2.0 + 1.0), half + 5.0),
            ],
            width: 2.0,
        };
        world.paint(&walk, TerrainClass::Cobblestone, 0.0, next_salt());
        let road = Shape::Stroke {
            points: vec![(x, -half - 5.0), (x, half + 5.0)],
            width,
        };
        world.paint(&road, TerrainClass::Asphalt, 0.0, next_salt());
    }
    for (k, &y) in road_y.iter().enumerate() {
        let width = rng.random_range(5.0..7.0);
        let side = if k % 2 == 0 { -1.0 } else { 1.0 };
        let walk = Shape::Stroke {
            points: vec![
                (-half - 5.0, y + side * (width / 2.0 + 1.0)),
                (half + 5.0, y + side * (width / 2.0 + 1.0)),
            ],
            width: 2.0,
        };
        world.paint(&walk, TerrainClass::Cobblestone, 0.0, next_salt());
        let road = Shape::Stroke {
            points: vec![(-half - 5.0, y), (half + 5.0, y)],
            width,
        };
        world.paint(&road, TerrainClass::Asphalt, 0.0, next_salt());
    }
    // A curved service road across the campus.
    let curve = bezier(
        (-half, rng.random_range(-half..half)),
        (rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0)),
        (half, rng.random_range(-half..half)),
        48,
    );
    world.paint(
        &Shape::Stroke {
            points: curve,
            width: 4.0,
        },
        TerrainClass::Asphalt,
        0.0,
        next_salt(),
    );
    world
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_class_has_a_fair_area_and_the_raster_is_georeferenced() {
        let world = generate(3);
        let shares = world.class_shares();
        for (k, s) in shares.iter().enumerate() {
            assert!(*s > 0.03, "class {k} covers only {s}");
        }
        // The centre of the lower-left cell is half a cell inside the origin.
        let (x, y) = world.cell_centre(world.height - 1, 0);
        assert!((x - (world.origin[0] + 0.025)).abs() < 1e-9);
        assert!((y - (world.origin[1] + 0.025)).abs() < 1e-9);
        assert_eq!(world.cell_of(x, y), Some((world.height - 1, 0)));
        assert_eq!(world.cell_of(-1000.0, 0.0), None);
    }

    #[test]
    fn fewer_terrains_merge_lots_into_asphalt_then_gravel_into_cobblestone() {
        let five = generate(3);
        let present = |w: &WorldMap| {
            let shares = w.class_shares();
            (0..TerrainClass::COUNT)
                .filter(|&k| shares[k] > 0.0)
                .count()
        };
        assert_eq!(present(&five), 5);
        let four = five.clone().keep_terrains(4);
        assert_eq!(present(&four), 4);
        assert_eq!(four.class_shares()[TerrainClass::ParkingLot as usize], 0.0);
        let three = five.clone().keep_terrains(3);
        assert_eq!(present(&three), 3);
        let (s5, s3) = (five.class_shares(), three.class_shares());
        let asphalt = TerrainClass::Asphalt as usize;
        let cobble = TerrainClass::Cobblestone as usize;
        let (lot, gravel) = (
            TerrainClass::ParkingLot as usize,
            TerrainClass::Gravel as usize,
        );
        assert!((s3[asphalt] - (s5[asphalt] + s5[lot])).abs() < 1e-9);
        assert!((s3[cobble] - (s5[cobble] + s5[gravel])).abs() < 1e-9);
        assert_eq!(
            s3[TerrainClass::Grass as usize],
            s5[TerrainClass::Grass as usize]
        );
    }

    #[test]
    fn the_layout_depends_on_the_seed_only() {
        assert_eq!(generate(5).cells, generate(5).cells);
        assert_ne!(generate(5).cells, generate(6).cells);
    }
}

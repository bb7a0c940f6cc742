//! Pictures of the ladder's routes: a rung's worst route within the mapped area beside the
//! optimum on the truth, so a person sees why the route lost (a detour around ground its map
//! does not know, a boundary in the wrong place, a strip of terrain missing).
//!
//! Two panels side by side over the same crop of the world, one pixel block per map cell: the
//! truth within the mapped area (left) and the rung's map with its clusters named (right), both
//! with the rung's route and the optimum drawn on them. The crop is the routes' bounding box
//! plus a margin, scaled up so that single cells stay visible.

use std::path::Path;

use image::{Rgb, RgbImage};

use serde::Serialize;

use crate::evaluate::metrics::Matching;
use crate::planning::{ClassGrid, CostTable, UNKNOWN_CLASS};

/// Ground shown around the routes' bounding box, metres.
const MARGIN_M: f64 = 1.5;
/// A panel's longer side is scaled up towards this many pixels (never down).
const TARGET_SIDE_PX: usize = 1600;
/// The largest scale: a short route's cells need no more than 8 × 8 pixels each.
const MAX_SCALE: usize = 8;
/// Dark pixels between the two panels.
const GAP_PX: u32 = 6;
/// Cells of ground no frame saw (or the truth outside the mapped area).
pub const UNKNOWN_COLOR: [u8; 3] = [20, 20, 20];
/// The rung's route, the optimum on the truth, and cells both take.
pub const ROUTE_COLOR: [u8; 3] = [255, 0, 255];
pub const OPTIMUM_COLOR: [u8; 3] = [0, 230, 255];
pub const SHARED_COLOR: [u8; 3] = [255, 255, 255];
/// Start and goal markers (3 × 3 cells).
pub const START_COLOR: [u8; 3] = [255, 255, 0];
pub const GOAL_COLOR: [u8; 3] = [255, 30, 30];
/// Colours of the simulator's classes by name, from cheap (greys) to costly (green); a class
/// not listed is drawn white-ish so it stands out.
pub const CLASS_COLORS: [(&str, [u8; 3]); 5] = [
    ("asphalt", [110, 110, 110]),
    ("parking_lot", [160, 160, 205]),
    ("cobblestone", [190, 110, 60]),
    ("gravel", [220, 200, 130]),
    ("grass", [50, 140, 50]),
];
const OTHER_CLASS_COLOR: [u8; 3] = [240, 240, 200];

/// What one picture shows.
pub struct RoutePicture<'a> {
    /// The truth, unknown outside the mapped area.
    pub truth: &'a ClassGrid,
    /// The rung's map and how its clusters are named (class indices of `classes`).
    pub map: &'a ClassGrid,
    pub naming: &'a Matching,
    pub classes: &'a [String],
    /// World points of the rung's route and of the optimum on the truth, cell centres.
    pub route: &'a [[f64; 2]],
    pub optimum: &'a [[f64; 2]],
}

/// The crop: the world window drawn, on the truth's cell lattice.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Crop {
    /// World position of the window's lower-left corner.
    x0: f64,
    y0: f64,
    resolution: f64,
    cols: usize,
    rows: usize,
    scale: usize,
}

impl Crop {
    /// The routes' bounding box plus [`MARGIN_M`], snapped to the truth's cells.
    fn around(points: &[[f64; 2]], truth: &ClassGrid) -> Option<Self> {
        let geo = truth.georef();
        let r = geo.resolution;
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for p in points {
            for d in 0..2 {
                lo[d] = lo[d].min(p[d] - MARGIN_M);
                hi[d] = hi[d].max(p[d] + MARGIN_M);
            }
        }
        if points.is_empty() {
            return None;
        }
        // Snapping to the truth's lattice keeps every crop cell on exactly one truth cell.
        let snap = |v: f64, origin: f64| origin + ((v - origin) / r).floor() * r;
        let (x0, y0) = (snap(lo[0], geo.origin[0]), snap(lo[1], geo.origin[1]));
        let cols = ((hi[0] - x0) / r).ceil() as usize;
        let rows = ((hi[1] - y0) / r).ceil() as usize;
        let scale = (TARGET_SIDE_PX / cols.max(rows).max(1)).clamp(1, MAX_SCALE);
        Some(Self {
            x0,
            y0,
            resolution: r,
            cols,
            rows,
            scale,
        })
    }

    /// The world centre of crop cell (row 0 at the top).
    fn centre(&self, row: usize, col: usize) -> [f64; 2] {
        let r = self.resolution;
        [
            self.x0 + (col as f64 + 0.5) * r,
            self.y0 + ((self.rows - row) as f64 - 0.5) * r,
        ]
    }

    /// The crop cell holding a world point, if inside.
    fn cell(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let col = ((p[0] - self.x0) / self.resolution).floor();
        let from_bottom = ((p[1] - self.y0) / self.resolution).floor();
        let inside = col >= 0.0
            && from_bottom >= 0.0
            && (col as usize) < self.cols
            && (from_bottom as usize) < self.rows;
        inside.then(|| (self.rows - 1 - from_bottom as usize, col as usize))
    }
}

/// The colour of a class index of `classes` (`None`: unknown or unnamed).
fn class_color(class: Option<usize>, classes: &[String]) -> [u8; 3] {
    let Some(name) = class.and_then(|c| classes.get(c)) else {
        return UNKNOWN_COLOR;
    };
    CLASS_COLORS
        .iter()
        .find(|(n, _)| n == name)
        .map_or(OTHER_CLASS_COLOR, |&(_, c)| c)
}

/// One panel: each crop cell coloured by `class_of` its world centre, then the routes.
fn panel(crop: &Crop, class_of: &dyn Fn([f64; 2]) -> [u8; 3], picture: &RoutePicture) -> RgbImage {
    let mut cells = vec![UNKNOWN_COLOR; crop.rows * crop.cols];
    for row in 0..crop.rows {
        for col in 0..crop.cols {
            cells[row * crop.cols + col] = class_of(crop.centre(row, col));
        }
    }
    draw_routes(crop, &mut cells, picture);
    let s = crop.scale;
    RgbImage::from_fn((crop.cols * s) as u32, (crop.rows * s) as u32, |x, y| {
        Rgb(cells[(y as usize / s) * crop.cols + x as usize / s])
    })
}

/// The optimum, then the rung's route (white where both go), then the end markers on top.
fn draw_routes(crop: &Crop, cells: &mut [[u8; 3]], picture: &RoutePicture) {
    let mut mark = |p: [f64; 2], color: [u8; 3]| {
        if let Some((row, col)) = crop.cell(p) {
            let cell = &mut cells[row * crop.cols + col];
            *cell = match (*cell == OPTIMUM_COLOR || *cell == SHARED_COLOR, color) {
                (true, ROUTE_COLOR) => SHARED_COLOR,
                _ => color,
            };
        }
    };
    picture.optimum.iter().for_each(|&p| mark(p, OPTIMUM_COLOR));
    picture.route.iter().for_each(|&p| mark(p, ROUTE_COLOR));
    let ends = [
        (picture.route.first(), START_COLOR),
        (picture.route.last(), GOAL_COLOR),
    ];
    for (end, color) in ends {
        let Some(&[x, y]) = end else { continue };
        let r = crop.resolution;
        for (dx, dy) in (-1..=1).flat_map(|dx| (-1..=1).map(move |dy| (dx, dy))) {
            mark([x + dx as f64 * r, y + dy as f64 * r], color);
        }
    }
}

impl RoutePicture<'_> {
    /// The two panels side by side; `None` when there is no route to draw.
    pub fn render(&self) -> Option<RgbImage> {
        let points: Vec<[f64; 2]> = self.route.iter().chain(self.optimum).copied().collect();
        let crop = Crop::around(&points, self.truth)?;
        let known = |c: Option<u8>| c.filter(|&c| c != UNKNOWN_CLASS);
        let truth = |p: [f64; 2]| {
            let class = known(self.truth.class_at(p[0], p[1])).map(usize::from);
            class_color(class, self.classes)
        };
        let map = |p: [f64; 2]| {
            let class = known(self.map.class_at(p[0], p[1]))
                .and_then(|c| self.naming.class_of(c))
                .filter(|&c| c < self.classes.len());
            match known(self.map.class_at(p[0], p[1])) {
                // A cluster with no name is ground the map knows but cannot price by class.
                Some(_) if class.is_none() => OTHER_CLASS_COLOR,
                _ => class_color(class, self.classes),
            }
        };
        let (left, right) = (panel(&crop, &truth, self), panel(&crop, &map, self));
        let mut out = RgbImage::from_pixel(
            left.width() + GAP_PX + right.width(),
            left.height(),
            Rgb(UNKNOWN_COLOR),
        );
        image::imageops::replace(&mut out, &left, 0, 0);
        image::imageops::replace(&mut out, &right, i64::from(left.width() + GAP_PX), 0);
        Some(out)
    }

    /// Renders and writes the picture as PNG; `Ok(false)` when there was nothing to draw.
    pub fn write(&self, path: &Path) -> Result<bool, image::ImageError> {
        let Some(image) = self.render() else {
            return Ok(false);
        };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        image.save(path)?;
        Ok(true)
    }
}

/// A route cell's class on the truth and (named) on the map; `None` off a raster.
type CellPair = (Option<u8>, Option<u8>);

/// What a route's moves cost on the truth, split by whether the rung's map had both of a
/// move's cells right: a route that loses on moves the map misread lost to the map's errors,
/// one that loses on moves it read right lost to the map's extent (or the planner).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct RouteAudit {
    pub moves: usize,
    /// The route's cost on the truth, and what the map believed it would cost.
    pub true_cost: f64,
    pub believed_cost: f64,
    /// Moves with a cell whose class on the map (by its name) is not the true one.
    pub misread_moves: usize,
    pub misread_true_cost: f64,
    pub misread_believed_cost: f64,
}

impl RouteAudit {
    /// Audits `path` (cell centres) on `truth` with `truth_costs`, the map's classes named by
    /// `naming`; a cell unknown on either side counts as misread at the unknown cost.
    pub fn of(
        path: &[[f64; 2]],
        truth: &ClassGrid,
        map: &ClassGrid,
        naming: &Matching,
        truth_costs: &CostTable,
    ) -> Self {
        let class_cost = |class: Option<u8>| class.and_then(|c| truth_costs.cost(c));
        let cells: Vec<CellPair> = path
            .iter()
            .map(|p| {
                let t = truth.class_at(p[0], p[1]);
                let m = map.class_at(p[0], p[1]).map(|c| match c {
                    UNKNOWN_CLASS => UNKNOWN_CLASS,
                    c => naming
                        .class_of(c)
                        .and_then(|c| u8::try_from(c).ok())
                        .unwrap_or(UNKNOWN_CLASS),
                });
                (t, m)
            })
            .collect();
        let mut audit = Self::default();
        for (points, ends) in path.windows(2).zip(cells.windows(2)) {
            let length = (points[0][0] - points[1][0]).hypot(points[0][1] - points[1][1]);
            let cost = |pick: fn(&CellPair) -> Option<u8>| {
                let (a, b) = (class_cost(pick(&ends[0])), class_cost(pick(&ends[1])));
                length * 0.5 * (a.unwrap_or(f64::NAN) + b.unwrap_or(f64::NAN))
            };
            let (true_cost, believed) = (cost(|c| c.0), cost(|c| c.1));
            audit.moves += 1;
            audit.true_cost += true_cost;
            audit.believed_cost += believed;
            if ends.iter().any(|(t, m)| t != m) {
                audit.misread_moves += 1;
                audit.misread_true_cost += true_cost;
                audit.misread_believed_cost += believed;
            }
        }
        audit
    }

    /// One line for the report.
    pub fn describe(&self) -> String {
        format!(
            "{} moves, true cost {:.2} (the map believed {:.2}); {} moves on misread cells, true \
             cost {:.2} (believed {:.2})",
            self.moves,
            self.true_cost,
            self.believed_cost,
            self.misread_moves,
            self.misread_true_cost,
            self.misread_believed_cost
        )
    }
}

/// A worst route as written beside its picture (`.json`), for study off line.
#[derive(Debug, Clone, Serialize)]
pub struct RouteRecord<'a> {
    pub rung: &'a str,
    pub ratio: f64,
    pub route: &'a [[f64; 2]],
    pub optimum: &'a [[f64; 2]],
    pub route_audit: RouteAudit,
    pub optimum_audit: RouteAudit,
    /// The rung's map raster beside it (`-map.png`, class indices, 255 unknown) and its
    /// georeference.
    pub map_georef: crate::planning::GridGeoref,
}

/// The legend of the pictures, for the report.
pub fn legend() -> String {
    let classes = CLASS_COLORS
        .iter()
        .map(|(n, c)| format!("{n} {}", hex(*c)))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        "left: the truth within the mapped area, right: the rung's map (clusters by their \
         names); {classes}; unknown {}; the rung's route {}, the optimum on the truth {}, \
         cells both take {}; start {}, goal {} (3 × 3 cells)",
        hex(UNKNOWN_COLOR),
        hex(ROUTE_COLOR),
        hex(OPTIMUM_COLOR),
        hex(SHARED_COLOR),
        hex(START_COLOR),
        hex(GOAL_COLOR)
    )
}

fn hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::GridGeoref;

    fn grid(origin: [f64; 2], width: usize, height: usize, class: u8) -> ClassGrid {
        let georef = GridGeoref {
            resolution: 0.05,
            origin,
            width,
            height,
        };
        ClassGrid::new(georef, vec![class; width * height]).unwrap()
    }

    fn classes() -> Vec<String> {
        CLASS_COLORS.iter().map(|(n, _)| n.to_string()).collect()
    }

    #[test]
    fn the_crop_holds_both_routes_with_the_margin_on_the_truth_lattice() {
        let truth = grid([-10.0, -10.0], 400, 400, 0);
        let points = [[0.025, 0.025], [2.025, 1.025]];
        let crop = Crop::around(&points, &truth).unwrap();
        // x from −1.5 to 3.5 (100 cells), y from −1.5 to 2.5 (80 cells), snapped to 0.05.
        assert!((crop.x0 + 1.5).abs() < 1e-9 && (crop.y0 + 1.5).abs() < 1e-9);
        assert_eq!((crop.cols, crop.rows), (101, 81));
        assert_eq!(crop.scale, MAX_SCALE);
        let (row, col) = crop.cell([0.025, 0.025]).unwrap();
        let centre = crop.centre(row, col);
        assert!((centre[0] - 0.025).abs() < 1e-9 && (centre[1] - 0.025).abs() < 1e-9);
        assert_eq!(crop.cell([-5.0, 0.0]), None);
    }

    #[test]
    fn routes_ends_and_unknown_ground_get_their_colours() {
        let truth = grid([-5.0, -5.0], 200, 200, 4);
        // The map knows only x >= 0: the left half of the crop is unknown on it.
        let map = grid([0.0, -5.0], 100, 200, 0);
        let naming = Matching {
            cluster_to_class: vec![Some(0)],
            num_classes: 5,
        };
        let route: Vec<[f64; 2]> = (0..20).map(|i| [0.025 + i as f64 * 0.05, 0.025]).collect();
        let optimum = route.clone();
        let classes = classes();
        let picture = RoutePicture {
            truth: &truth,
            map: &map,
            naming: &naming,
            classes: &classes,
            route: &route,
            optimum: &optimum,
        };
        let image = picture.render().unwrap();
        let crop = Crop::around(&[route[0], route[19]], &truth).unwrap();
        let s = crop.scale as u32;
        let px = |p: [f64; 2], panel: u32| {
            let (row, col) = crop.cell(p).unwrap();
            let x = panel * (crop.cols as u32 * s + GAP_PX) + col as u32 * s;
            image.get_pixel(x, row as u32 * s).0
        };
        assert_eq!(px([0.525, 0.025], 0), SHARED_COLOR);
        assert_eq!(px(route[0], 0), START_COLOR);
        assert_eq!(px(route[19], 1), GOAL_COLOR);
        // Off the route: grass on the truth; on the map asphalt where known, unknown left of 0.
        assert_eq!(px([0.525, 1.025], 0), CLASS_COLORS[4].1);
        assert_eq!(px([0.525, 1.025], 1), CLASS_COLORS[0].1);
        assert_eq!(px([-1.0, 1.025], 1), UNKNOWN_COLOR);
    }
}

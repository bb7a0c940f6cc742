//! The fused map's exports: the grey class raster of the contract, a color picture for
//! people (optionally with a route drawn on it), a nav2 `map_server` pair (YAML + PGM) of the
//! cost raster, and a route as a GeoJSON feature.
//!
//! Every raster keeps the map's layout: one pixel per cell, row 0 at the top (largest y).

use std::fmt::Write as _;

use image::{GrayImage, Rgb, RgbImage};
use serde_json::{json, Value};

use crate::planning::{ClassGrid, CostTable, GridCell, GridGeoref, Route, UNKNOWN_CLASS};

/// Color of cells with no class.
pub const UNKNOWN_COLOR: [u8; 3] = [128, 128, 128];
pub use crate::palette::PALETTE;
/// The route's line, and its start and goal markers.
pub const ROUTE_COLOR: [u8; 3] = [255, 0, 255];
pub const START_COLOR: [u8; 3] = [255, 255, 255];
pub const GOAL_COLOR: [u8; 3] = [0, 0, 0];

/// Grey of the cheapest class in the nav2 PGM: free.
pub const PGM_FREE: u8 = 254;
/// Grey of the costliest passable class in scale mode: nav2 reads it as 99.
pub const PGM_COSTLIEST: u8 = 90;
/// Grey just above `free_thresh` in scale mode: nav2 reads it as 1.
pub const PGM_LEAST_COSTLY: u8 = 204;
/// Grey of impassable cells: occupied (nav2 100, lethal).
pub const PGM_OCCUPIED: u8 = 0;
/// Grey of unknown cells, map_server's unknown (-1) in trinary mode.
pub const PGM_UNKNOWN: u8 = 205;
/// Thresholds written to the YAML; `free_thresh` just under (255 − 205)/255 keeps 205 out of
/// the free range (map_saver's own convention).
pub const FREE_THRESH: f64 = 0.196;
pub const OCCUPIED_THRESH: f64 = 0.65;

/// nav2 `map_server` interpretation of the PGM's greys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Nav2Mode {
    /// Costs as greys: cheapest free, others 1..99, impassable lethal; unknown 205 (which
    /// nav2's scale mode, having no alpha channel in a PGM, reads as free).
    #[default]
    Scale,
    /// Occupancy only: every passable class free, impassable occupied, unknown unknown.
    Trinary,
}

impl Nav2Mode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Nav2Mode::Scale => "scale",
            Nav2Mode::Trinary => "trinary",
        }
    }
}

/// The color of a class index (255 = unknown).
pub fn class_color(class: u8) -> [u8; 3] {
    if class == UNKNOWN_CLASS {
        UNKNOWN_COLOR
    } else {
        PALETTE[class as usize % PALETTE.len()]
    }
}

/// The contract's raster: 8-bit grey, each pixel the cell's class index.
pub fn classes_image(grid: &ClassGrid) -> GrayImage {
    let g = grid.georef();
    // A validated grid has exactly width × height cells, so this never fails.
    GrayImage::from_raw(g.width as u32, g.height as u32, grid.cells().to_vec())
        .unwrap_or_else(|| GrayImage::new(g.width as u32, g.height as u32))
}

/// The map in color, one pixel per cell.
pub fn color_image(grid: &ClassGrid) -> RgbImage {
    let g = grid.georef();
    let mut image = RgbImage::new(g.width as u32, g.height as u32);
    for (pixel, &class) in image.pixels_mut().zip(grid.cells()) {
        *pixel = Rgb(class_color(class));
    }
    image
}

/// Draws a route on a color map: its cells in [`ROUTE_COLOR`], thicker on large maps so it
/// stays visible when the picture is shown scaled down, and square markers at both ends.
pub fn draw_route(image: &mut RgbImage, route: &Route) {
    let side = image.width().min(image.height());
    let brush = (side / 400) as i64;
    for cell in &route.cells {
        fill_square(image, *cell, brush, ROUTE_COLOR);
    }
    let marker = 2 * brush + 1;
    if let (Some(first), Some(last)) = (route.cells.first(), route.cells.last()) {
        fill_square(image, *first, marker, START_COLOR);
        fill_square(image, *last, marker, GOAL_COLOR);
    }
}

fn fill_square(image: &mut RgbImage, centre: GridCell, half: i64, color: [u8; 3]) {
    let (w, h) = (image.width() as i64, image.height() as i64);
    let (cx, cy) = (centre.col as i64, centre.row as i64);
    for y in (cy - half).max(0)..=(cy + half).min(h - 1) {
        for x in (cx - half).max(0)..=(cx + half).min(w - 1) {
            image.put_pixel(x as u32, y as u32, Rgb(color));
        }
    }
}

/// The grey of each class index (255 = unknown) in the nav2 PGM, for the classes
/// `0..num_classes` of a map; see docs/mapping.md for the mapping.
pub fn nav2_greys(costs: &CostTable, num_classes: usize, mode: Nav2Mode) -> [u8; 256] {
    let mut greys = [PGM_UNKNOWN; 256];
    let classes = 0..num_classes.min(UNKNOWN_CLASS as usize) as u8;
    let finite: Vec<f64> = classes.clone().filter_map(|c| costs.cost(c)).collect();
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for class in classes {
        greys[class as usize] = match (costs.cost(class), mode) {
            (None, _) => PGM_OCCUPIED,
            (Some(_), Nav2Mode::Trinary) => PGM_FREE,
            (Some(c), Nav2Mode::Scale) => scale_grey(c, lo, hi),
        };
    }
    greys
}

/// Cheapest → free; the rest linearly from 204 (nav2 1) to 90 (nav2 99) by the relative cost.
fn scale_grey(cost: f64, lo: f64, hi: f64) -> u8 {
    if cost <= lo || hi <= lo {
        return PGM_FREE;
    }
    let t = (cost - lo) / (hi - lo);
    let span = f64::from(PGM_LEAST_COSTLY - PGM_COSTLIEST);
    (f64::from(PGM_LEAST_COSTLY) - t * span).round() as u8
}

/// The binary PGM (P5, maxval 255, row 0 at the top) of the cost raster.
pub fn nav2_pgm(
    grid: &ClassGrid,
    costs: &CostTable,
    num_classes: usize,
    mode: Nav2Mode,
) -> Vec<u8> {
    let greys = nav2_greys(costs, num_classes, mode);
    let g = grid.georef();
    let mut out = format!(
        "P5\n# terrasense cost map, mode {}\n{} {}\n255\n",
        mode.as_str(),
        g.width,
        g.height
    )
    .into_bytes();
    out.extend(grid.cells().iter().map(|&c| greys[c as usize]));
    out
}

/// The map_server YAML that goes with a PGM named `image`.
pub fn nav2_yaml(g: &GridGeoref, image: &str, mode: Nav2Mode) -> String {
    let mut yaml = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(yaml, "image: {image}");
    let _ = writeln!(yaml, "mode: {}", mode.as_str());
    // `{:?}` keeps a decimal point (`-1.0`), so YAML reads floats.
    let _ = writeln!(yaml, "resolution: {:?}", g.resolution);
    let _ = writeln!(yaml, "origin: [{:?}, {:?}, 0.0]", g.origin[0], g.origin[1]);
    let _ = writeln!(yaml, "negate: 0");
    let _ = writeln!(yaml, "occupied_thresh: {OCCUPIED_THRESH}");
    let _ = writeln!(yaml, "free_thresh: {FREE_THRESH}");
    yaml
}

/// A route as a GeoJSON Feature with a LineString in the local `world` frame (metres, not
/// WGS84 longitude/latitude), `length_m` and `cost` as properties.
pub fn route_feature(route: &Route, extra_properties: &[(&str, Value)]) -> Value {
    let mut properties = serde_json::Map::new();
    properties.insert("length_m".into(), json!(route.length_m));
    properties.insert("cost".into(), json!(route.cost));
    properties.insert("frame".into(), json!("world"));
    for (key, value) in extra_properties {
        properties.insert((*key).to_string(), value.clone());
    }
    json!({
        "type": "Feature",
        "geometry": { "type": "LineString", "coordinates": route.path },
        "properties": properties,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::{plan_route, Algorithm};

    /// 4 × 3: classes 0, 1, 2 and one unknown cell.
    fn grid() -> ClassGrid {
        let georef = GridGeoref {
            resolution: 0.5,
            origin: [-1.0, 2.0],
            width: 4,
            height: 3,
        };
        ClassGrid::new(georef, vec![0, 0, 1, 1, 0, 2, 2, 1, 0, 0, 255, 1]).unwrap()
    }

    #[test]
    fn classes_image_is_the_raster_row_0_at_the_top() {
        let image = classes_image(&grid());
        assert_eq!(image.dimensions(), (4, 3));
        assert_eq!(image.get_pixel(3, 0).0, [1]);
        assert_eq!(image.get_pixel(2, 2).0, [255]);
        assert_eq!(image.into_raw(), grid().cells());
    }

    #[test]
    fn color_image_uses_the_palette_and_grey_for_unknown() {
        let image = color_image(&grid());
        assert_eq!(image.get_pixel(0, 0).0, PALETTE[0]);
        assert_eq!(image.get_pixel(1, 1).0, PALETTE[2]);
        assert_eq!(image.get_pixel(2, 2).0, UNKNOWN_COLOR);
        assert!(!PALETTE.contains(&ROUTE_COLOR) && !PALETTE.contains(&UNKNOWN_COLOR));
    }

    #[test]
    fn pgm_maps_costs_to_greys() {
        let costs = CostTable::from_keys([("1", Some(3.0)), ("2", None)], 3, &[]).unwrap();
        let pgm = nav2_pgm(&grid(), &costs, 3, Nav2Mode::Scale);
        let header = b"P5\n# terrasense cost map, mode scale\n4 3\n255\n";
        assert_eq!(&pgm[..header.len()], header);
        // Class 0 (cost 1) free, class 1 (cost 3, the costliest passable) 90, class 2 (null)
        // occupied, unknown 205.
        assert_eq!(
            &pgm[header.len()..],
            &[254, 254, 90, 90, 254, 0, 0, 90, 254, 254, 205, 90]
        );
        let pgm = nav2_pgm(&grid(), &costs, 3, Nav2Mode::Trinary);
        assert_eq!(
            &pgm[pgm.len() - 12..],
            &[254, 254, 254, 254, 254, 0, 0, 254, 254, 254, 205, 254]
        );
    }

    #[test]
    fn scale_greys_are_linear_between_the_cheapest_and_the_costliest() {
        let costs = CostTable::from_keys(
            [("0", Some(2.0)), ("1", Some(4.0)), ("2", Some(6.0))],
            3,
            &[],
        )
        .unwrap();
        let greys = nav2_greys(&costs, 3, Nav2Mode::Scale);
        assert_eq!(&greys[..3], &[254, 147, 90]);
        assert_eq!(greys[255], PGM_UNKNOWN);
        // nav2 reads 147 as rint(((255 − 147)/255 − 0.196) / (0.65 − 0.196) · 100) = 50.
        let occ = (255.0 - 147.0) / 255.0;
        assert_eq!(
            ((occ - FREE_THRESH) / (OCCUPIED_THRESH - FREE_THRESH) * 100.0).round(),
            50.0
        );
    }

    #[test]
    fn yaml_names_the_image_and_the_georef() {
        let yaml = nav2_yaml(grid().georef(), "map.pgm", Nav2Mode::Scale);
        assert_eq!(
            yaml,
            "image: map.pgm\nmode: scale\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n\
             occupied_thresh: 0.65\nfree_thresh: 0.196\n"
        );
    }

    #[test]
    fn route_feature_is_a_linestring_with_length_and_cost() {
        let g = grid();
        let route = plan_route(
            &g,
            &CostTable::default(),
            [-0.75, 3.25],
            [0.75, 3.25],
            Algorithm::AStar,
        )
        .unwrap();
        let feature = route_feature(&route, &[("map_id", json!("m1"))]);
        assert_eq!(feature["type"], "Feature");
        assert_eq!(feature["geometry"]["type"], "LineString");
        let coords = feature["geometry"]["coordinates"].as_array().unwrap();
        assert_eq!(coords.len(), route.path.len());
        assert_eq!(coords[0], json!([-0.75, 3.25]));
        assert_eq!(feature["properties"]["length_m"], json!(route.length_m));
        assert_eq!(feature["properties"]["cost"], json!(route.cost));
        assert_eq!(feature["properties"]["frame"], "world");
        assert_eq!(feature["properties"]["map_id"], "m1");
    }

    #[test]
    fn drawn_route_marks_its_cells_and_ends() {
        let g = grid();
        let route = plan_route(
            &g,
            &CostTable::default(),
            [-0.75, 3.25],
            [0.75, 2.25],
            Algorithm::AStar,
        )
        .unwrap();
        let mut image = color_image(&g);
        draw_route(&mut image, &route);
        let first = route.cells[0];
        assert_eq!(
            image.get_pixel(first.col as u32, first.row as u32).0,
            START_COLOR
        );
        let last = route.cells[route.cells.len() - 1];
        assert_eq!(
            image.get_pixel(last.col as u32, last.row as u32).0,
            GOAL_COLOR
        );
    }
}

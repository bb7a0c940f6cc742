//! Optimal terrain-aware routes over a class raster (the contract's `POST /v1/routes` rule).
//!
//! Moves go between the centres of 8-connected cells; a move costs its length in metres times
//! the mean of the two cells' costs, so the cost of a path does not depend on its start cell's
//! own cost. A* uses the octile distance × the smallest cell cost × the resolution, which never
//! overestimates (every move is at least its octile length times the cheapest cost) and is
//! consistent, so the first time the goal leaves the queue its cost is optimal. Dijkstra is the
//! same search with a zero heuristic.

use super::costs::CostTable;
use super::radix_heap::RadixHeap;
use super::raster::{ClassGrid, GridCell};

/// Which end of a route request is at fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RouteEnd {
    Start,
    Goal,
}

impl std::fmt::Display for RouteEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RouteEnd::Start => "start",
            RouteEnd::Goal => "goal",
        })
    }
}

/// Why no route was planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("{end} [{x}, {y}] lies off the map")]
    OffMap { end: RouteEnd, x: f64, y: f64 },
    #[error("{end} [{x}, {y}] lies on an impassable cell")]
    ImpassableEnd { end: RouteEnd, x: f64, y: f64 },
    #[error("no path exists from start to goal over passable cells")]
    NoPath,
    #[error("the map has {cells} cells; the planner indexes at most {max}")]
    TooLarge { cells: usize, max: usize },
    /// The caller gave up (its request timed out or its client went away).
    #[error("the search was cancelled after {expanded} cells")]
    Cancelled { expanded: usize },
}

/// Cells expanded between two looks at the cancel flag (a few hundred microseconds).
const CANCEL_CHECK_CELLS: usize = 4096;

/// The search used; both return an optimal route.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Algorithm {
    Dijkstra,
    #[default]
    AStar,
}

/// A planned route: cells from start to goal and their centres in world metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    pub cells: Vec<GridCell>,
    pub path: Vec<[f64; 2]>,
    pub length_m: f64,
    pub cost: f64,
    /// Cells taken off the queue, a measure of the search's work.
    pub expanded: usize,
}

/// The 8 moves as (row step, column step); straight moves first.
const MOVES: [(isize, isize); 8] = [
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (-1, 1),
    (1, -1),
    (1, 1),
];
const NO_PARENT: u8 = u8::MAX;

/// Plans an optimal route between the cells holding two world points.
pub fn plan_route(
    grid: &ClassGrid,
    costs: &CostTable,
    start: [f64; 2],
    goal: [f64; 2],
    algorithm: Algorithm,
) -> Result<Route, PlanError> {
    plan_route_until(grid, costs, start, goal, algorithm, &|| false)
}

/// [`plan_route`] that stops with [`PlanError::Cancelled`] once `cancelled` says so (it is
/// asked every few thousand expanded cells).
pub fn plan_route_until(
    grid: &ClassGrid,
    costs: &CostTable,
    start: [f64; 2],
    goal: [f64; 2],
    algorithm: Algorithm,
    cancelled: &dyn Fn() -> bool,
) -> Result<Route, PlanError> {
    let georef = grid.georef();
    let start_cell = end_cell(grid, costs, start, RouteEnd::Start)?;
    let goal_cell = end_cell(grid, costs, goal, RouteEnd::Goal)?;
    let search = Search::new(grid, costs)?;
    let heuristic_scale = match algorithm {
        Algorithm::Dijkstra => 0.0,
        Algorithm::AStar => search.min_cost * georef.resolution,
    };
    let (cost, parents, expanded) =
        search.run(start_cell, goal_cell, heuristic_scale, cancelled)?;
    let cells = search.trace_back(&parents, start_cell, goal_cell);
    let path: Vec<[f64; 2]> = cells.iter().map(|c| georef.cell_centre(*c)).collect();
    Ok(Route {
        length_m: polyline_length(&path),
        cells,
        path,
        cost,
        expanded,
    })
}

/// The cost of a path through world points by the contract's rule, each point standing for the
/// cell that holds it: the sum over consecutive points of the distance times the mean of the
/// two cells' costs. `None` when a point is off the raster or on an impassable cell.
pub fn path_cost(grid: &ClassGrid, costs: &CostTable, path: &[[f64; 2]]) -> Option<f64> {
    let cell_costs = path
        .iter()
        .map(|p| grid.class_at(p[0], p[1]).and_then(|c| costs.cost(c)))
        .collect::<Option<Vec<f64>>>()?;
    let total = path
        .windows(2)
        .zip(cell_costs.windows(2))
        .map(|(p, c)| distance(p[0], p[1]) * 0.5 * (c[0] + c[1]))
        .sum();
    Some(total)
}

/// The length of a polyline in metres.
pub fn polyline_length(path: &[[f64; 2]]) -> f64 {
    path.windows(2).map(|p| distance(p[0], p[1])).sum()
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn end_cell(
    grid: &ClassGrid,
    costs: &CostTable,
    point: [f64; 2],
    end: RouteEnd,
) -> Result<GridCell, PlanError> {
    let [x, y] = point;
    let cell = grid
        .georef()
        .cell_at(x, y)
        .ok_or(PlanError::OffMap { end, x, y })?;
    match costs.cost(grid.class(cell)) {
        Some(_) => Ok(cell),
        None => Err(PlanError::ImpassableEnd { end, x, y }),
    }
}

/// The raster as a padded cost array: one ring of impassable cells around it lets the inner
/// loop step to neighbours without bounds checks.
struct Search {
    padded_width: usize,
    cell_costs: Vec<f64>,
    min_cost: f64,
    resolution: f64,
}

impl Search {
    fn new(grid: &ClassGrid, costs: &CostTable) -> Result<Self, PlanError> {
        let georef = grid.georef();
        let (width, height) = (georef.width, georef.height);
        let padded_width = width + 2;
        let padded_len = padded_width * (height + 2);
        if padded_len > u32::MAX as usize {
            return Err(PlanError::TooLarge {
                cells: georef.len(),
                max: u32::MAX as usize,
            });
        }
        let lookup: Vec<f64> = (0..=255u8)
            .map(|c| costs.cost(c).unwrap_or(f64::INFINITY))
            .collect();
        let mut cell_costs = vec![f64::INFINITY; padded_len];
        for (row, classes) in grid.cells().chunks_exact(width).enumerate() {
            let base = (row + 1) * padded_width + 1;
            for (dst, class) in cell_costs[base..base + width].iter_mut().zip(classes) {
                *dst = lookup[*class as usize];
            }
        }
        let present = {
            let mut seen = [false; 256];
            grid.cells().iter().for_each(|c| seen[*c as usize] = true);
            (0..=255u8).filter(move |c| seen[*c as usize])
        };
        let min_cost = costs.min_cost_of(present).unwrap_or(0.0);
        Ok(Self {
            padded_width,
            cell_costs,
            min_cost,
            resolution: georef.resolution,
        })
    }

    fn padded_index(&self, cell: GridCell) -> usize {
        (cell.row + 1) * self.padded_width + cell.col + 1
    }

    /// Runs A* (Dijkstra when `heuristic_scale` is 0); returns the goal's cost, each cell's
    /// parent move and the number of cells expanded.
    fn run(
        &self,
        start: GridCell,
        goal: GridCell,
        heuristic_scale: f64,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<(f64, Vec<u8>, usize), PlanError> {
        let offsets: [isize; 8] = MOVES.map(|(dr, dc)| dr * self.padded_width as isize + dc);
        // Half the move's length: a move costs len · (a + b) / 2.
        let half_lengths: [f64; 8] = MOVES.map(|(dr, dc)| {
            let len = if dr != 0 && dc != 0 {
                std::f64::consts::SQRT_2
            } else {
                1.0
            };
            0.5 * len * self.resolution
        });
        let (start_i, goal_i) = (self.padded_index(start), self.padded_index(goal));
        let pw = self.padded_width;
        let (goal_row, goal_col) = (goal_i / pw, goal_i % pw);
        let octile = |row: usize, col: usize| -> f64 {
            let dr = row.abs_diff(goal_row) as f64;
            let dc = col.abs_diff(goal_col) as f64;
            let (lo, hi) = if dr < dc { (dr, dc) } else { (dc, dr) };
            hi - lo + std::f64::consts::SQRT_2 * lo
        };

        let mut dist = vec![f64::INFINITY; self.cell_costs.len()];
        let mut parents = vec![NO_PARENT; self.cell_costs.len()];
        let mut closed = vec![false; self.cell_costs.len()];
        let mut queue = RadixHeap::default();
        dist[start_i] = 0.0;
        queue.push(
            octile(start_i / pw, start_i % pw) * heuristic_scale,
            start_i as u32,
        );
        let mut expanded = 0usize;
        while let Some((_, index)) = queue.pop() {
            let i = index as usize;
            if closed[i] {
                continue; // a stale entry; the cell was expanded from a cheaper one
            }
            closed[i] = true;
            expanded += 1;
            if expanded.is_multiple_of(CANCEL_CHECK_CELLS) && cancelled() {
                return Err(PlanError::Cancelled { expanded });
            }
            let g = dist[i];
            if i == goal_i {
                return Ok((g, parents, expanded));
            }
            let here = self.cell_costs[i];
            // One division per expansion; neighbours' rows and columns follow from it.
            let (row, col) = (i / pw, i % pw);
            for k in 0..8 {
                // The padding ring keeps `j` inside the array for every interior `i`.
                let j = (i as isize + offsets[k]) as usize;
                let there = self.cell_costs[j];
                if there == f64::INFINITY {
                    continue;
                }
                let candidate = g + half_lengths[k] * (here + there);
                if candidate < dist[j] {
                    dist[j] = candidate;
                    parents[j] = k as u8;
                    let h = if heuristic_scale == 0.0 {
                        0.0
                    } else {
                        let (dr, dc) = MOVES[k];
                        let (nr, nc) = (row as isize + dr, col as isize + dc);
                        octile(nr as usize, nc as usize) * heuristic_scale
                    };
                    queue.push(candidate + h, j as u32);
                }
            }
        }
        Err(PlanError::NoPath)
    }

    fn trace_back(&self, parents: &[u8], start: GridCell, goal: GridCell) -> Vec<GridCell> {
        let pw = self.padded_width as isize;
        let start_i = self.padded_index(start);
        let mut i = self.padded_index(goal);
        let mut cells = vec![goal];
        while i != start_i {
            let (dr, dc) = MOVES[parents[i] as usize];
            i = (i as isize - (dr * pw + dc)) as usize;
            let (row, col) = (i / self.padded_width - 1, i % self.padded_width - 1);
            cells.push(GridCell { row, col });
        }
        cells.reverse();
        cells
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::raster::{GridGeoref, UNKNOWN_CLASS};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn grid(width: usize, height: usize, resolution: f64, cells: Vec<u8>) -> ClassGrid {
        let georef = GridGeoref {
            resolution,
            origin: [-1.0, 2.0],
            width,
            height,
        };
        ClassGrid::new(georef, cells).unwrap()
    }

    fn centre(g: &ClassGrid, row: usize, col: usize) -> [f64; 2] {
        g.georef().cell_centre(GridCell { row, col })
    }

    #[test]
    fn a_cancelled_search_stops_early_and_says_so() {
        let g = grid(300, 300, 0.1, vec![0; 300 * 300]);
        let costs = CostTable::default();
        let (start, goal) = (centre(&g, 0, 0), centre(&g, 299, 299));
        let looks = std::cell::Cell::new(0usize);
        let stop = || {
            looks.set(looks.get() + 1);
            true
        };
        let err =
            plan_route_until(&g, &costs, start, goal, Algorithm::Dijkstra, &stop).unwrap_err();
        assert_eq!(
            err,
            PlanError::Cancelled {
                expanded: CANCEL_CHECK_CELLS
            }
        );
        assert_eq!(looks.get(), 1);
        // Never cancelled: the same route as plan_route.
        let full = plan_route_until(&g, &costs, start, goal, Algorithm::Dijkstra, &|| false);
        assert_eq!(
            full.unwrap(),
            plan_route(&g, &costs, start, goal, Algorithm::Dijkstra).unwrap()
        );
    }

    /// Bellman-Ford over all cells: the reference optimum of the contract's cost rule.
    fn brute_force(g: &ClassGrid, costs: &CostTable, start: GridCell, goal: GridCell) -> f64 {
        let geo = *g.georef();
        let (w, h) = (geo.width as isize, geo.height as isize);
        let cost_of = |r: isize, c: isize| {
            costs.cost(g.class(GridCell {
                row: r as usize,
                col: c as usize,
            }))
        };
        let mut dist = vec![f64::INFINITY; geo.len()];
        dist[geo.index(start)] = 0.0;
        for _ in 0..geo.len() {
            let mut changed = false;
            for r in 0..h {
                for c in 0..w {
                    let Some(ca) = cost_of(r, c) else { continue };
                    let d = dist[(r * w + c) as usize];
                    if d == f64::INFINITY {
                        continue;
                    }
                    for (dr, dc) in MOVES {
                        let (nr, nc) = (r + dr, c + dc);
                        if nr < 0 || nc < 0 || nr >= h || nc >= w {
                            continue;
                        }
                        let Some(cb) = cost_of(nr, nc) else { continue };
                        let len = ((dr * dr + dc * dc) as f64).sqrt() * geo.resolution;
                        let nd = d + len * (ca + cb) / 2.0;
                        let slot = &mut dist[(nr * w + nc) as usize];
                        if nd < *slot - 1e-12 {
                            *slot = nd;
                            changed = true;
                        }
                    }
                }
            }
            if !changed {
                break;
            }
        }
        dist[geo.index(goal)]
    }

    fn random_costs(rng: &mut ChaCha8Rng) -> CostTable {
        let mut costs = CostTable::default();
        for class in 0..4u8 {
            let cost = if class == 3 {
                None
            } else {
                Some(rng.random_range(0.5..8.0))
            };
            costs.set(class, cost).unwrap();
        }
        costs
            .set(UNKNOWN_CLASS, Some(rng.random_range(1.0..12.0)))
            .unwrap();
        costs
    }

    #[test]
    fn both_searches_match_brute_force_on_random_grids() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut compared = 0;
        for trial in 0..150 {
            let (w, h) = (rng.random_range(1..9), rng.random_range(1..9));
            let cells: Vec<u8> = (0..w * h)
                .map(|_| match rng.random_range(0..10) {
                    0 => 3,
                    1 => UNKNOWN_CLASS,
                    n => (n % 3) as u8,
                })
                .collect();
            let g = grid(w, h, rng.random_range(0.05..1.0), cells);
            let costs = random_costs(&mut rng);
            let start = GridCell {
                row: rng.random_range(0..h),
                col: rng.random_range(0..w),
            };
            let goal = GridCell {
                row: rng.random_range(0..h),
                col: rng.random_range(0..w),
            };
            let expected = brute_force(&g, &costs, start, goal);
            for algorithm in [Algorithm::Dijkstra, Algorithm::AStar] {
                let got = plan_route(
                    &g,
                    &costs,
                    centre(&g, start.row, start.col),
                    centre(&g, goal.row, goal.col),
                    algorithm,
                );
                match got {
                    Ok(route) => {
                        assert!(
                            (route.cost - expected).abs() <= 1e-9 * expected.max(1.0),
                            "trial {trial} {algorithm:?}: {} vs {expected}",
                            route.cost
                        );
                        // The returned path really costs what is claimed and avoids walls.
                        let recomputed = path_cost(&g, &costs, &route.path).unwrap();
                        assert!((recomputed - route.cost).abs() <= 1e-9 * expected.max(1.0));
                        compared += 1;
                    }
                    Err(PlanError::NoPath) => assert_eq!(expected, f64::INFINITY, "trial {trial}"),
                    Err(PlanError::ImpassableEnd { .. }) => {
                        assert!(g.class(start) == 3 || g.class(goal) == 3)
                    }
                    Err(e) => panic!("trial {trial}: {e}"),
                }
            }
        }
        assert!(compared > 150, "too few routes compared: {compared}");
    }

    #[test]
    fn path_runs_from_start_centre_to_goal_centre() {
        let g = grid(5, 4, 0.5, vec![0; 20]);
        let costs = CostTable::default();
        // Points inside (not at the centre of) the end cells.
        let start = [g.georef().origin[0] + 0.1, g.georef().origin[1] + 0.1];
        let goal = [g.georef().origin[0] + 2.4, g.georef().origin[1] + 1.9];
        let route = plan_route(&g, &costs, start, goal, Algorithm::AStar).unwrap();
        assert_eq!(route.path.first(), Some(&centre(&g, 3, 0)));
        assert_eq!(route.path.last(), Some(&centre(&g, 0, 4)));
        // 3 diagonal moves and 1 straight one at 0.5 m, all at cost 1.
        let expected = 0.5 * (3.0 * std::f64::consts::SQRT_2 + 1.0);
        assert!((route.cost - expected).abs() < 1e-12);
        assert!((route.length_m - expected).abs() < 1e-12);
    }

    #[test]
    fn impassable_cells_are_never_entered() {
        // A wall of class 1 with one gap at the bottom row.
        #[rustfmt::skip]
        let cells = vec![
            0, 1, 0,
            0, 1, 0,
            0, 0, 0,
        ];
        let g = grid(3, 3, 1.0, cells);
        let mut costs = CostTable::default();
        costs.set(1, None).unwrap();
        let route = plan_route(
            &g,
            &costs,
            centre(&g, 0, 0),
            centre(&g, 0, 2),
            Algorithm::AStar,
        )
        .unwrap();
        assert!(route.cells.iter().all(|c| g.class(*c) == 0));
        // Through the gap: down 1, diagonal into the gap, diagonal out, up 1 = 2 + 2√2.
        assert!(route.cells.contains(&GridCell { row: 2, col: 1 }));
        assert!((route.cost - (2.0 + 2.0 * std::f64::consts::SQRT_2)).abs() < 1e-12);
    }

    #[test]
    fn cheap_terrain_is_preferred_over_the_straight_line() {
        // Row 0 is expensive grass (class 1), row 1 cheap asphalt (class 0).
        let g = grid(6, 2, 1.0, vec![1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]);
        let mut costs = CostTable::default();
        costs.set(1, Some(10.0)).unwrap();
        let route = plan_route(
            &g,
            &costs,
            centre(&g, 0, 0),
            centre(&g, 0, 5),
            Algorithm::AStar,
        )
        .unwrap();
        // Straight down (1·5.5), 5 moves on asphalt (5), straight up (5.5) = 16; beats the
        // top row (5·10 = 50) and the diagonal variant (2·5.5·√2 + 3 ≈ 18.56).
        let expected = 16.0;
        assert!((route.cost - expected).abs() < 1e-12, "{}", route.cost);
    }

    #[test]
    fn an_unreachable_goal_is_an_error() {
        let g = grid(3, 1, 1.0, vec![0, 1, 0]);
        let mut costs = CostTable::default();
        costs.set(1, None).unwrap();
        for algorithm in [Algorithm::Dijkstra, Algorithm::AStar] {
            let err =
                plan_route(&g, &costs, centre(&g, 0, 0), centre(&g, 0, 2), algorithm).unwrap_err();
            assert_eq!(err, PlanError::NoPath);
        }
        let err = plan_route(
            &g,
            &costs,
            centre(&g, 0, 0),
            centre(&g, 0, 1),
            Algorithm::AStar,
        )
        .unwrap_err();
        assert!(matches!(
            err,
            PlanError::ImpassableEnd {
                end: RouteEnd::Goal,
                ..
            }
        ));
    }

    #[test]
    fn an_end_off_the_map_is_an_error() {
        let g = grid(3, 3, 1.0, vec![0; 9]);
        let costs = CostTable::default();
        let inside = centre(&g, 1, 1);
        let err = plan_route(&g, &costs, [-5.0, 3.0], inside, Algorithm::AStar).unwrap_err();
        assert!(matches!(
            err,
            PlanError::OffMap {
                end: RouteEnd::Start,
                ..
            }
        ));
        let err = plan_route(&g, &costs, inside, [0.0, 100.0], Algorithm::AStar).unwrap_err();
        assert!(matches!(
            err,
            PlanError::OffMap {
                end: RouteEnd::Goal,
                ..
            }
        ));
    }

    #[test]
    fn start_equal_to_goal_is_a_one_point_route() {
        let g = grid(2, 2, 1.0, vec![0; 4]);
        let p = centre(&g, 1, 1);
        let route = plan_route(&g, &CostTable::default(), p, p, Algorithm::AStar).unwrap();
        assert_eq!(route.path, vec![p]);
        assert_eq!((route.cost, route.length_m), (0.0, 0.0));
    }
}

//! `terrasense bench ...` (hidden): timing entry points that benchmark scripts call, one
//! measurement per invocation so that a script can alternate them with a reference program.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use terrasense::planning::{plan_route, Algorithm, ClassGrid, CostTable, GridCell, GridGeoref};

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub target: BenchTarget,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchTarget {
    /// Plans one route on a class raster and prints `{"cost", "length_m", "seconds", ...}`.
    Planning(PlanningArgs),
}

#[derive(Debug, clap::Args)]
pub struct PlanningArgs {
    /// Raw class raster: width·height bytes, row-major, row 0 at the top (255 = unknown).
    /// Without it, a seeded synthetic raster of smooth class regions is planned on.
    #[arg(long)]
    pub grid: Option<PathBuf>,
    /// Seed of the synthetic raster.
    #[arg(long, default_value_t = 3)]
    pub seed: u64,
    /// Raster side in cells (square raster) unless --width/--height are given.
    #[arg(long, default_value_t = 2000)]
    pub size: usize,
    #[arg(long)]
    pub width: Option<usize>,
    #[arg(long)]
    pub height: Option<usize>,
    #[arg(long, default_value_t = 0.05)]
    pub resolution: f64,
    /// Costs as in `POST /v1/routes`.
    #[arg(
        long,
        default_value = r#"{"0": 1.0, "1": 3.0, "2": 2.0, "3": 1.5, "4": 2.5, "unknown": null}"#
    )]
    pub costs: String,
    /// Start as `x,y` in world metres (the raster's origin is 0,0); default: the cell 5 % in
    /// from the top-left corner.
    #[arg(long, value_parser = parse_point)]
    pub start: Option<[f64; 2]>,
    /// Goal as `x,y`; default: the cell 5 % in from the bottom-right corner.
    #[arg(long, value_parser = parse_point)]
    pub goal: Option<[f64; 2]>,
    #[arg(long, value_enum, default_value = "astar")]
    pub algorithm: AlgorithmArg,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum AlgorithmArg {
    Astar,
    Dijkstra,
}

fn parse_point(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [x, y] = parts.as_slice() else {
        return Err(format!("expected x,y, got {s:?}"));
    };
    let parse = |v: &str| v.trim().parse::<f64>().map_err(|e| format!("{v:?}: {e}"));
    Ok([parse(x)?, parse(y)?])
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.target {
        BenchTarget::Planning(args) => bench_planning(args),
    }
}

fn bench_planning(args: PlanningArgs) -> anyhow::Result<()> {
    let width = args.width.unwrap_or(args.size);
    let height = args.height.unwrap_or(args.size);
    let cells = match &args.grid {
        Some(path) => {
            let cells = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
            if cells.len() != width * height {
                bail!(
                    "{}: {} bytes, expected {width} x {height}",
                    path.display(),
                    cells.len()
                );
            }
            cells
        }
        None => synthetic_classes(width, height, args.seed),
    };
    let georef = GridGeoref {
        resolution: args.resolution,
        origin: [0.0, 0.0],
        width,
        height,
    };
    let grid = ClassGrid::new(georef, cells)?;
    let entries: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&args.costs).context("--costs")?;
    let mut keyed = Vec::with_capacity(entries.len());
    for (key, value) in &entries {
        let cost = match value {
            serde_json::Value::Null => None,
            v => Some(
                v.as_f64()
                    .with_context(|| format!("--costs.{key}: not a number"))?,
            ),
        };
        keyed.push((key.as_str(), cost));
    }
    let costs = CostTable::from_keys(keyed, 255, &[])?;
    let algorithm = match args.algorithm {
        AlgorithmArg::Astar => Algorithm::AStar,
        AlgorithmArg::Dijkstra => Algorithm::Dijkstra,
    };
    let corner_cell = |from_top_left: bool| {
        let (dr, dc) = (height / 20, width / 20);
        let cell = if from_top_left {
            GridCell { row: dr, col: dc }
        } else {
            GridCell {
                row: height - 1 - dr,
                col: width - 1 - dc,
            }
        };
        georef.cell_centre(cell)
    };
    let start = args.start.unwrap_or_else(|| corner_cell(true));
    let goal = args.goal.unwrap_or_else(|| corner_cell(false));
    let started = Instant::now();
    let route = plan_route(&grid, &costs, start, goal, algorithm)?;
    let seconds = started.elapsed().as_secs_f64();
    let report = serde_json::json!({
        "algorithm": format!("{algorithm:?}"),
        "width": width,
        "height": height,
        "cost": route.cost,
        "length_m": route.length_m,
        "path_cells": route.cells.len(),
        "expanded": route.expanded,
        "seconds": seconds,
    });
    println!("{report}");
    Ok(())
}

/// Smooth class regions: the argmax of 5 random fields on a coarse lattice (one node per
/// ~40 cells), bilinearly interpolated. Deterministic per seed.
fn synthetic_classes(width: usize, height: usize, seed: u64) -> Vec<u8> {
    use rand::{Rng, SeedableRng};
    const CLASSES: usize = 5;
    const STEP: usize = 40;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (lw, lh) = (width / STEP + 2, height / STEP + 2);
    let lattice: Vec<[f32; CLASSES]> = (0..lw * lh)
        .map(|_| std::array::from_fn(|_| rng.random::<f32>()))
        .collect();
    let mut cells = Vec::with_capacity(width * height);
    for row in 0..height {
        let (r0, fr) = (row / STEP, (row % STEP) as f32 / STEP as f32);
        for col in 0..width {
            let (c0, fc) = (col / STEP, (col % STEP) as f32 / STEP as f32);
            let at = |r: usize, c: usize| &lattice[r * lw + c];
            let (a, b, c, d) = (
                at(r0, c0),
                at(r0, c0 + 1),
                at(r0 + 1, c0),
                at(r0 + 1, c0 + 1),
            );
            let value = |k: usize| {
                (a[k] * (1.0 - fc) + b[k] * fc) * (1.0 - fr) + (c[k] * (1.0 - fc) + d[k] * fc) * fr
            };
            let best = (0..CLASSES)
                .max_by(|x, y| value(*x).total_cmp(&value(*y)))
                .unwrap_or(0);
            cells.push(best as u8);
        }
    }
    cells
}

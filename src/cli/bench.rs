//! `terrasense bench ...` (hidden): timing entry points that benchmark scripts call, one
//! measurement per invocation so that a script can alternate them with a reference program.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use terrasense::planning::{plan_route, Algorithm, ClassGrid, CostTable, GridGeoref};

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
    #[arg(long)]
    pub grid: PathBuf,
    /// Raster side in cells (square raster) unless --width/--height are given.
    #[arg(long, default_value_t = 2000)]
    pub size: usize,
    #[arg(long)]
    pub width: Option<usize>,
    #[arg(long)]
    pub height: Option<usize>,
    #[arg(long, default_value_t = 0.05)]
    pub resolution: f64,
    /// Costs as in `POST /v1/routes`, e.g. '{"0": 1.0, "1": 3.0, "unknown": null}'.
    #[arg(long)]
    pub costs: String,
    /// Start as `x,y` in world metres (the raster's origin is 0,0).
    #[arg(long, value_parser = parse_point)]
    pub start: [f64; 2],
    #[arg(long, value_parser = parse_point)]
    pub goal: [f64; 2],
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
    let cells = std::fs::read(&args.grid).with_context(|| format!("{}", args.grid.display()))?;
    if cells.len() != width * height {
        bail!(
            "{}: {} bytes, expected {width} x {height}",
            args.grid.display(),
            cells.len()
        );
    }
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
    let started = Instant::now();
    let route = plan_route(&grid, &costs, args.start, args.goal, algorithm)?;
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

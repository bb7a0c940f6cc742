//! `terrasense simulate`: writes a simulated drive (bundle, bundle.tar, ground truth).

use std::path::PathBuf;

use anyhow::Context;
use terrasense::simulate::{simulate, Condition, SimParams};

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ConditionArg {
    Day,
    Dusk,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    /// bundle/ and bundle.tar (`terrasense-recording/1`).
    Bundle,
    /// Also bundle.mcap: the drive as a ROS 2 bag with the contract's topics.
    Mcap,
}

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Seed of every random choice; the same seed and options give byte-identical output.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Length of the drive in minutes.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Lighting: `day`, or `dusk` (darker, color cast, more noise, motion blur).
    #[arg(long, value_enum, default_value = "day")]
    pub condition: ConditionArg,
    /// Output folder: bundle/, bundle.tar and gt/ are written inside it.
    #[arg(long)]
    pub out: PathBuf,
    /// `mcap` also writes the drive as a ROS 2 bag, bundle.mcap (docs/rosbag.md).
    #[arg(long, value_enum, default_value = "bundle")]
    pub format: FormatArg,
    /// Also write the dense BEV class mask of every frame (gt/masks/).
    #[arg(long)]
    pub dense_gt: bool,
    /// Wheel sound over background and disturbances, dB.
    #[arg(long, default_value_t = 20.0)]
    pub snr_db: f64,
    /// The look and sound of the terrain: 0 is the home campus, any other number draws
    /// another (colours, tile and sett sizes, pitches, levels; docs/simulator.md).
    #[arg(long, default_value_t = 0)]
    pub campus: u64,
    /// Terrain classes in the world, 3 to 5: 4 paves the parking lots with asphalt, 3 also
    /// the gravel with cobblestone (docs/simulator.md).
    #[arg(long, default_value_t = 5)]
    pub terrains: usize,
    /// Also write the figures of docs/simulator.md into this folder.
    #[arg(long)]
    pub doc_images: Option<PathBuf>,
}

pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let params = SimParams {
        seed: args.seed,
        minutes: args.minutes,
        condition: match args.condition {
            ConditionArg::Day => Condition::Day,
            ConditionArg::Dusk => Condition::Dusk,
        },
        dense_gt: args.dense_gt,
        snr_db: args.snr_db,
        campus: args.campus,
        terrains: args.terrains,
    };
    let started = std::time::Instant::now();
    let summary = simulate(&params, &args.out)
        .with_context(|| format!("simulating into {}", args.out.display()))?;
    eprintln!(
        "simulated {:.1} s: {} frames, {} clips, {} poses in {:.1} s",
        summary.duration_s,
        summary.frames,
        summary.clips,
        summary.poses,
        started.elapsed().as_secs_f64()
    );
    if args.format == FormatArg::Mcap {
        let bag = args.out.join("bundle.mcap");
        terrasense::recording::bag::export::write_bag(&args.out.join("bundle"), &bag)
            .with_context(|| format!("writing {}", bag.display()))?;
        eprintln!("wrote {}", bag.display());
    }
    println!("{}", serde_json::to_string_pretty(&summary)?);
    if let Some(dir) = args.doc_images {
        terrasense::simulate::doc_images::write_all(&params, &args.out, &dir)
            .with_context(|| format!("writing figures into {}", dir.display()))?;
    }
    Ok(())
}

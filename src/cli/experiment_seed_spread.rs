//! `terrasense experiment seg-seeds`: one segmentation training configuration under several
//! segmentation seeds, scored on a held-out world (src/experiment/seed_spread.rs).

use std::path::PathBuf;

use terrasense::experiment::perspective::View;
use terrasense::experiment::seed_spread::{self, SeedSpreadConfig, SpreadLabels};
use terrasense::segmentation::{Architecture, PseudoLabels, TrainConfig};

use super::experiment_ladder::parse_pseudo_labels;

#[derive(Debug, clap::Args)]
pub struct SeedSpreadArgs {
    /// Work folder for the simulated drives (shared with the ladder's).
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: PathBuf,
    /// The Markdown report (a `.json` beside it holds every score).
    #[arg(long, default_value = "docs/results/seg-seeds.md")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 3.0)]
    pub minutes: f64,
    /// The training drive's world.
    #[arg(long, default_value_t = 1305)]
    pub seed: u64,
    /// The held-out world (its day and dusk drives).
    #[arg(long, default_value_t = 1306)]
    pub held_out_seed: u64,
    #[arg(long, value_enum, default_value = "dense")]
    pub labels: SpreadLabels,
    /// Segmentation seeds, one training each.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    pub seg_seeds: Vec<u64>,
    /// Networks, each trained under every seed (issue 17's architectures table).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "skip-decoder"
    )]
    pub architectures: Vec<Architecture>,
    /// Views of the frames, each network trained in each (issue 17's "perspective vs
    /// bird's-eye view": `bev,perspective`); every model is scored in the BEV grid.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "bev")]
    pub views: Vec<View>,
    /// Epochs on the labels (the job's default otherwise).
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub self_training_epochs: Option<usize>,
    /// Where self-training's labels come from: `confident` or `map` (default: the
    /// pipeline's; the perspective view has no map).
    #[arg(long, value_parser = parse_pseudo_labels)]
    pub self_training_labels: Option<PseudoLabels>,
    /// Adam's initial learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Serve the moving average of the weights with this decay per step (the job's default
    /// otherwise; `--no-ema` for the last iterate alone).
    #[arg(long, conflicts_with = "no_ema")]
    pub ema_decay: Option<f64>,
    #[arg(long)]
    pub no_ema: bool,
    #[arg(long)]
    pub frames_per_epoch: Option<usize>,
    #[arg(long)]
    pub no_color_constancy: bool,
    /// Share of the exposure changes undone after the sensor, as color constancy undoes a
    /// dim recording's light (default: the pipeline's).
    #[arg(long)]
    pub restore_exposure: Option<f32>,
    /// Score every n-th held-out frame.
    #[arg(long, default_value_t = 2)]
    pub eval_stride: usize,
    /// `auto` (CUDA when available), `cpu` or `cuda`.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: terrasense::device::DeviceChoice,
}

pub fn run(args: SeedSpreadArgs) -> anyhow::Result<()> {
    let mut train = TrainConfig::default();
    if let Some(e) = args.epochs {
        train.epochs = e;
    }
    if let Some(e) = args.self_training_epochs {
        train.self_training.epochs = e;
    }
    if let Some(labels) = args.self_training_labels {
        train.self_training.labels = labels;
    }
    if let Some(lr) = args.lr {
        train.lr = lr;
    }
    if let Some(n) = args.frames_per_epoch {
        train.frames_per_epoch = Some(n);
    }
    train.ema_decay = match args.no_ema {
        true => None,
        false => args.ema_decay.or(train.ema_decay),
    };
    if args.no_color_constancy {
        train.color_constancy = false;
    }
    if let Some(share) = args.restore_exposure {
        train.augment.restore_exposure = share;
    }
    let config = SeedSpreadConfig {
        work_dir: args.work_dir,
        out: args.out,
        minutes: args.minutes,
        seed: args.seed,
        held_out_seed: args.held_out_seed,
        labels: args.labels,
        seg_seeds: args.seg_seeds,
        architectures: args.architectures,
        views: args.views,
        train,
        eval_stride: args.eval_stride,
        device: args.device.resolve()?,
        command: format!(
            "terrasense {}",
            std::env::args().skip(1).collect::<Vec<_>>().join(" ")
        ),
    };
    let report = seed_spread::run(&config, &|line| eprintln!("[experiment seg-seeds] {line}"))?;
    println!("{}", report.markdown(&config));
    Ok(())
}

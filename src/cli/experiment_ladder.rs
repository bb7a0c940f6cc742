//! `terrasense experiment ladder`: the method on simulated drives with each stage in turn
//! replaced by its ground truth (issue 11), written as Markdown.

use std::path::PathBuf;

use terrasense::clustering::ClusteringMethod;
use terrasense::device::DeviceChoice;
use terrasense::experiment::ladder::{self, LadderConfig, Rung};
use terrasense::segmentation::PseudoLabels;

#[derive(Debug, clap::Args)]
pub struct LadderArgs {
    /// Work folder for the simulated drives (prepared once, shared with the other experiments).
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: PathBuf,
    /// Where the report goes (rewritten after every seed).
    #[arg(long, default_value = "docs/results/ladder.md")]
    pub out: PathBuf,
    /// Length of each drive, minutes.
    #[arg(long, default_value_t = 15.0)]
    pub minutes: f64,
    /// Training day drives, one per seed, comma separated. The simulator draws the world and
    /// the drive from one seed, so each seed is a world of its own (none of these was used
    /// while tuning).
    #[arg(long, value_delimiter = ',', default_value = "201,202,203")]
    pub seeds: Vec<u64>,
    /// The day drive masks are scored on (never trained on).
    #[arg(long, default_value_t = 204)]
    pub held_out_seed: u64,
    /// SE-R training epochs (default: the pipeline's).
    #[arg(long)]
    pub audio_epochs: Option<usize>,
    /// Segmentation training epochs (default: the pipeline's).
    #[arg(long)]
    pub seg_epochs: Option<usize>,
    /// Self-training epochs after the segmentation epochs (default: the pipeline's).
    #[arg(long)]
    pub self_training_epochs: Option<usize>,
    /// Seed of segmentation training (initialisation, batch order, augmentation), for the
    /// spread between trainings on the same labels (default: the pipeline's).
    #[arg(long)]
    pub seg_seed: Option<u64>,
    /// Serve the moving average of the segmentation weights with this decay per step
    /// (default: the pipeline's).
    #[arg(long, conflicts_with = "no_ema")]
    pub ema_decay: Option<f64>,
    /// Serve the last iterate of segmentation training, not the weight average.
    #[arg(long)]
    pub no_ema: bool,
    /// Where self-training's labels off the path come from: `confident` (each frame's own
    /// confident predictions) or `map` (the map fused from all of the drive's predictions)
    /// (default: the pipeline's).
    #[arg(long, value_parser = parse_pseudo_labels)]
    pub self_training_labels: Option<PseudoLabels>,
    /// How the audio embeddings are clustered: `kmeans`, `gaussian_mixture` or `spectral`,
    /// each with the `cluster` job's defaults (default: the pipeline's).
    #[arg(long)]
    pub clustering: Option<ClusteringMethod>,
    /// Share of each audio cluster's clips, most confident first, that label the path
    /// (default: the pipeline's; 1 labels with every clip).
    #[arg(long)]
    pub label_share: Option<f64>,
    /// Train segmentation without the exposure augmentation (the earlier default).
    #[arg(long, conflicts_with = "exposure_stops")]
    pub no_exposure_augment: bool,
    /// Exposure augmentation range in stops, `MIN,MAX` (default: the pipeline's).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub exposure_stops: Option<Vec<f32>>,
    /// Light-color augmentation: per-channel gain from [1 − w, 1 + w] (default: the pipeline's).
    #[arg(long)]
    pub white_balance: Option<f32>,
    /// Sensor-noise augmentation: the largest per-image σ, sRGB units (default: the pipeline's).
    #[arg(long)]
    pub sensor_noise: Option<f32>,
    /// Share of the exposure changes undone after the sensor, as color constancy undoes a
    /// dim recording's light (default: the pipeline's).
    #[arg(long)]
    pub restore_exposure: Option<f32>,
    /// Do not score the masks on the held-out drive at dusk.
    #[arg(long)]
    pub no_dusk: bool,
    /// Train and predict without color constancy per recording (frames as recorded).
    #[arg(long)]
    pub no_color_constancy: bool,
    /// Start/goal pairs per seed.
    #[arg(long, default_value_t = 20)]
    pub route_pairs: usize,
    /// Cost of unknown map cells (default: the contract's, as in the demo).
    #[arg(long, default_value_t = ladder::UNKNOWN_COST)]
    pub unknown_cost: f64,
    /// Score every n-th kept frame of the held-out drive.
    #[arg(long, default_value_t = 2)]
    pub eval_stride: usize,
    /// Run the map stage alone: the drive (no patch features), "3. true masks → map", "4. true
    /// map" and the routes, no training and no held-out drives (minutes, not hours).
    #[arg(long)]
    pub maps_only: bool,
    /// The campus of every drive (the simulator's `--campus`; 0, the default, is home).
    #[arg(long, default_value_t = 0)]
    pub campus: u64,
    /// `auto` (CUDA when available), `cpu` or `cuda`.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: DeviceChoice,
}

pub(crate) fn parse_pseudo_labels(name: &str) -> Result<PseudoLabels, String> {
    serde_json::from_value(serde_json::Value::String(name.to_string()))
        .map_err(|_| format!("`confident` or `map`, not `{name}`"))
}

pub fn run(args: LadderArgs) -> anyhow::Result<()> {
    let mut config = LadderConfig::new(args.work_dir, args.out);
    config.minutes = args.minutes;
    config.seeds = args.seeds;
    config.held_out_seed = args.held_out_seed;
    if let Some(e) = args.audio_epochs {
        config.embedding.train.epochs = e;
    }
    if let Some(e) = args.seg_epochs {
        config.segmentation.epochs = e;
    }
    if let Some(e) = args.self_training_epochs {
        config.segmentation.self_training.epochs = e;
    }
    if let Some(seed) = args.seg_seed {
        config.segmentation.seed = seed;
    }
    if let Some(decay) = args.ema_decay {
        config.segmentation.ema_decay = Some(decay);
    }
    if args.no_ema {
        config.segmentation.ema_decay = None;
    }
    if let Some(labels) = args.self_training_labels {
        config.segmentation.self_training.labels = labels;
    }
    if let Some(method) = args.clustering {
        config.clustering = method;
    }
    if let Some(share) = args.label_share {
        anyhow::ensure!(
            share > 0.0 && share <= 1.0,
            "--label-share must be in (0, 1], not {share}"
        );
        config.label_share = share;
    }
    let augment = &mut config.segmentation.augment;
    if args.no_exposure_augment {
        augment.exposure_stops = [0.0, 0.0];
    }
    if let Some(stops) = args.exposure_stops {
        let [lo, hi] = stops[..] else {
            anyhow::bail!("--exposure-stops takes MIN,MAX, not {stops:?}");
        };
        augment.exposure_stops = [lo, hi];
    }
    if let Some(w) = args.white_balance {
        augment.white_balance = w;
    }
    if let Some(n) = args.sensor_noise {
        augment.noise = n;
    }
    if let Some(share) = args.restore_exposure {
        augment.restore_exposure = share;
    }
    if args.no_color_constancy {
        config.segmentation.color_constancy = false;
    }
    config.held_out_dusk = !args.no_dusk;
    config.route_pairs = args.route_pairs;
    config.unknown_cost = args.unknown_cost;
    config.eval_stride = args.eval_stride;
    config.maps_only = args.maps_only;
    config.campus = args.campus;
    config.device = args.device.resolve()?;
    config.command = format!(
        "terrasense {}",
        std::env::args().skip(1).collect::<Vec<_>>().join(" ")
    );
    let report = ladder::run(&config, &|line| eprintln!("[experiment ladder] {line}"))?;
    for seed in &report.seeds {
        let route = |rung| {
            seed.rung(rung)
                .and_then(|r| r.routes.as_ref()?.mean_ratio)
                .map_or("–".to_string(), |v| format!("{v:.3}"))
        };
        println!(
            "seed {}: route cost / optimum: learned {}, true clip classes {}, true masks {}, true map {}, shortest {}",
            seed.seed,
            route(Rung::Learned),
            route(Rung::TrueClipClasses),
            route(Rung::TrueMasks),
            route(Rung::TrueMap),
            route(Rung::Shortest)
        );
    }
    println!("wrote {} in {:.0} s", config.out.display(), report.seconds);
    Ok(())
}

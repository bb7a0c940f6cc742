//! `terrasense experiment clustering`: Table I (SE-R, SE and the baselines), the triplet
//! ablation and the triplet-count and noise sweeps on simulated drives, written as Markdown.

use std::path::PathBuf;

use anyhow::Context;
use terrasense::device::DeviceChoice;
use terrasense::embedding::triplets::TripletMechanism;
use terrasense::embedding::{Reconstruct, SpectrumAugment};
use terrasense::experiment::clustering::{self, ClusteringExperiment};
use terrasense::experiment::DriveSpec;
use terrasense::simulate::Condition;

#[derive(Debug, clap::Args)]
pub struct ClusteringArgs {
    /// Work folder for the simulated drives and intermediate files.
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: PathBuf,
    /// Where the results go.
    #[arg(long, default_value = "docs/results/clustering.md")]
    pub out: PathBuf,
    /// A small configuration for a smoke test (1-minute drive, tiny net, few epochs); the
    /// options below override it.
    #[arg(long)]
    pub quick: bool,
    /// Length of each training drive, minutes (default 15).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Seeds of the training drives and trainings, comma separated (default 101,102,103).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// Training epochs (default 100).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Fine-tuning iterations at most for DEC, IDEC and DCEC (default 2000).
    #[arg(long)]
    pub dec_iterations: Option<usize>,
    /// Triplet counts of the sweep as fractions of the default count, comma separated.
    #[arg(long, value_delimiter = ',')]
    pub triplet_fractions: Option<Vec<f64>>,
    /// Added white-noise SNRs of the noise sweep, dB, comma separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub snr_db: Option<Vec<f64>>,
    /// Shares of correct triplets for the "ratio of correct triplets" sweep (triplets from the
    /// ground truth; SE-R), comma separated, e.g. 0.2,0.4,0.6,0.8,1.0.
    #[arg(long, value_delimiter = ',')]
    pub correct_ratios: Option<Vec<f64>>,
    /// Table I with image k-means and SE-R only (no AE, DEC, IDEC, DCEC, SE): a timing run.
    #[arg(long)]
    pub se_r_only: bool,
    /// Train on one fixed triplet set instead of fresh triplets every epoch (the pipeline's
    /// default redraws).
    #[arg(long)]
    pub fixed_triplets: bool,
    /// Compare raw encoder outputs in the triplet loss and k-means instead of L2-normalised
    /// ones (the pipeline's default normalises).
    #[arg(long)]
    pub no_l2_normalize: bool,
    /// Margin of the triplet loss (default: the pipeline's).
    #[arg(long)]
    pub margin: Option<f64>,
    /// Which triplet members SE-R's decoder reconstructs (default: the pipeline's, anchors).
    #[arg(long, value_enum)]
    pub reconstruct: Option<Reconstruct>,
    /// Seconds a nearest-neighbour positive lies at least from its anchor (default: the
    /// pipeline's; 0 is the paper's plain nearest neighbour).
    #[arg(long)]
    pub positive_gap_s: Option<f64>,
    /// Speed difference, m/s, a nearest-neighbour positive has at least from its anchor
    /// (default: the pipeline's; 0 allows any).
    #[arg(long)]
    pub positive_speed_diff: Option<f64>,
    /// L2-normalise the patch features before forming triplets, or not (default: the
    /// pipeline's).
    #[arg(long)]
    pub normalize_visual: Option<bool>,
    /// How Table I's SE and SE-R triplets are formed (default: the pipeline's), e.g.
    /// nearest_random.
    #[arg(long, value_parser = parse_mechanism)]
    pub triplet_mechanism: Option<TripletMechanism>,
    /// Spectrum augmentation of the training views as `SCALE,GAIN_DB`: frequency scale from
    /// [1/SCALE, SCALE], gain from ±GAIN_DB (default: the pipeline's; `1,0` turns it off).
    #[arg(long, value_delimiter = ',')]
    pub spectrum_augment: Option<Vec<f64>>,
    /// Cluster the audio embeddings by a Gaussian mixture on principal components instead of
    /// the pipeline's k-means.
    #[arg(long)]
    pub gaussian_mixture: bool,
    /// Table I without the AE, DEC, IDEC and DCEC (image k-means, SE and SE-R).
    #[arg(long)]
    pub no_deep_baselines: bool,
    /// Skip the triplet-count and noise sweeps.
    #[arg(long)]
    pub no_sweeps: bool,
    /// Skip the triplet-mechanism ablation.
    #[arg(long)]
    pub no_ablation: bool,
    /// Held-out drives labelled by the first seed's SE-R and DEC, as condition:seed:minutes
    /// (e.g. dusk:7:5,day:8:5).
    #[arg(long, value_delimiter = ',', value_parser = parse_drive)]
    pub label_drives: Vec<DriveSpec>,
    /// The campus of the drives (the simulator's `--campus`; 0, the default, is home).
    #[arg(long, default_value_t = 0)]
    pub campus: u64,
    /// Terrain classes in the drives' worlds, 3 to 5 (the simulator's `--terrains`).
    #[arg(long, default_value_t = 5)]
    pub terrains: usize,
    /// Torch device: auto, cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
}

fn parse_mechanism(text: &str) -> Result<TripletMechanism, String> {
    TripletMechanism::from_name(text).ok_or_else(|| {
        let names: Vec<&str> = TripletMechanism::ALL.iter().map(|m| m.name()).collect();
        format!("{text:?}: expected one of {}", names.join(", "))
    })
}

fn parse_drive(text: &str) -> Result<DriveSpec, String> {
    let parts: Vec<&str> = text.split(':').collect();
    let [condition, seed, minutes] = parts[..] else {
        return Err(format!("{text:?}: expected condition:seed:minutes"));
    };
    let condition = match condition {
        "day" => Condition::Day,
        "dusk" => Condition::Dusk,
        other => return Err(format!("{other:?}: condition must be day or dusk")),
    };
    let seed = seed
        .parse()
        .map_err(|e| format!("{seed:?}: seed must be an integer ({e})"))?;
    let minutes = minutes
        .parse()
        .map_err(|e| format!("{minutes:?}: minutes must be a number ({e})"))?;
    Ok(DriveSpec {
        condition,
        ..DriveSpec::day(seed, minutes)
    })
}

fn experiment(args: &ClusteringArgs) -> anyhow::Result<ClusteringExperiment> {
    let work = args.work_dir.clone();
    let mut exp = if args.quick {
        ClusteringExperiment::quick(work)
    } else {
        ClusteringExperiment::full(work)
    };
    if let Some(m) = args.minutes {
        exp.minutes = m;
    }
    if let Some(s) = &args.seeds {
        exp.seeds = s.clone();
    }
    if let Some(e) = args.epochs {
        exp.epochs = e;
    }
    if let Some(i) = args.dec_iterations {
        exp.dec_iterations = i;
    }
    if let Some(f) = &args.triplet_fractions {
        exp.triplet_fractions = f.clone();
    }
    if let Some(r) = &args.correct_ratios {
        exp.correct_ratios = r.clone();
    }
    if let Some(s) = &args.snr_db {
        exp.snr_db = s.clone();
    }
    exp.redraw_triplets = !args.fixed_triplets;
    exp.net.l2_normalize = !args.no_l2_normalize;
    if let Some(r) = args.reconstruct {
        exp.reconstruct = r;
    }
    if let Some(m) = args.margin {
        exp.margin = m;
    }
    if let Some(d) = args.positive_speed_diff {
        exp.positive_min_speed_diff_m_s = d;
    }
    if let Some(g) = args.positive_gap_s {
        exp.positive_min_gap_s = g;
    }
    exp.mixture_audio = args.gaussian_mixture;
    exp.campus = args.campus;
    exp.terrains = args.terrains;
    // Table I clusters at the true number of terrains, as the pipeline at a dataset's K.
    exp.k = args.terrains;
    if let Some(m) = args.triplet_mechanism {
        exp.mechanism = m;
    }
    if let Some(v) = &args.spectrum_augment {
        let [frequency_scale, gain_db] = v[..] else {
            anyhow::bail!("--spectrum-augment takes SCALE,GAIN_DB, not {v:?}");
        };
        exp.spectrum_augment = SpectrumAugment {
            frequency_scale,
            gain_db,
        };
    }
    if let Some(n) = args.normalize_visual {
        exp.normalize_visual = n;
    }
    exp.ablation = !args.no_ablation;
    exp.deep_baselines = !args.no_deep_baselines;
    exp.sweeps = !args.no_sweeps;
    exp.baselines = !args.se_r_only;
    exp.label_drives = args.label_drives.clone();
    exp.device = args.device.resolve()?;
    Ok(exp)
}

pub fn run(args: ClusteringArgs) -> anyhow::Result<()> {
    let exp = experiment(&args)?;
    let command = format!(
        "terrasense {}",
        std::env::args().skip(1).collect::<Vec<_>>().join(" ")
    );
    if let Some(parent) = args.out.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let start = std::time::Instant::now();
    let write = |report: &clustering::ClusteringReport, done: bool| -> anyhow::Result<()> {
        let mut md = report.to_markdown(&exp, &command, start.elapsed().as_secs_f64());
        if !done {
            md.push_str("\n(Partial: the run was still going when this was written.)\n");
        }
        std::fs::write(&args.out, md).with_context(|| format!("writing {}", args.out.display()))
    };
    let report = clustering::run(&exp, &mut |partial| {
        if let Err(e) = write(partial, false) {
            tracing::warn!("{e:#}");
        }
    })?;
    write(&report, true)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

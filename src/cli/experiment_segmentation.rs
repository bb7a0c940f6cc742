//! `terrasense experiment segmentation`: Table II (segmentation from SE-R, DEC, ground-truth
//! clip and dense labels on held-out day drives) and the dusk fine-tuning experiment.

use std::path::PathBuf;

use terrasense::experiment::segmentation::{self, SegExperimentConfig};
use terrasense::segmentation::{AugmentConfig, SegNetConfig, TrainConfig};

#[derive(Debug, clap::Args)]
pub struct SegmentationArgs {
    /// Work folder for the simulated drives and intermediate files.
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: PathBuf,
    /// Where segmentation.md and img/ are written.
    #[arg(long, default_value = "docs/results")]
    pub results_dir: PathBuf,
    /// Minutes of each simulated drive.
    #[arg(long, default_value_t = 15.0)]
    pub minutes: f64,
    /// Training epochs on the day drives.
    #[arg(long, default_value_t = 8)]
    pub epochs: usize,
    /// Fine-tuning epochs on the dusk drives.
    #[arg(long, default_value_t = 10)]
    pub finetune_epochs: usize,
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Encoder blocks (with the stem) left at their ImageNet weights.
    #[arg(long, default_value_t = 3)]
    pub frozen_blocks: usize,
    /// Train on random square crops of this side (pixels) instead of whole BEV images.
    #[arg(long, default_value = "128")]
    pub crop_side: Option<u32>,
    /// Score every n-th held-out frame.
    #[arg(long, default_value_t = 2)]
    pub eval_stride: usize,
    /// Day drive to train on (the clustering experiment trains its SE-R and DEC on the
    /// first of its seeds, 101, and labels its `--label-drives` day:8 and dusk:7 with them).
    #[arg(long, default_value_t = 101)]
    pub train_seed: u64,
    #[arg(long, default_value_t = 8)]
    pub heldout_seed: u64,
    /// Dusk drive to fine-tune on (it needs the audio labels).
    #[arg(long, default_value_t = 7)]
    pub dusk_finetune_seed: u64,
    /// Dusk drive to score on (dense ground truth only).
    #[arg(long, default_value_t = 9)]
    pub dusk_heldout_seed: u64,
    /// Another work folder to copy SE-R / DEC assignments of the same drives from.
    #[arg(long)]
    pub assignments_from: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A small, fast configuration: 1-minute drives, 2 epochs, 2 fine-tuning epochs.
    #[arg(long)]
    pub quick: bool,
    /// `auto` (CUDA when available), `cpu` or `cuda`.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: terrasense::device::DeviceChoice,
}

pub fn run(args: SegmentationArgs) -> anyhow::Result<()> {
    let command = format!(
        "terrasense experiment segmentation {}",
        std::env::args().skip(3).collect::<Vec<_>>().join(" ")
    );
    let (minutes, epochs, finetune_epochs) = if args.quick {
        (1.0, 2, 2)
    } else {
        (args.minutes, args.epochs, args.finetune_epochs)
    };
    let config = SegExperimentConfig {
        work_dir: args.work_dir,
        results_dir: args.results_dir,
        minutes,
        train_seeds: vec![args.train_seed],
        heldout_seeds: vec![args.heldout_seed],
        dusk_finetune_seeds: vec![args.dusk_finetune_seed],
        dusk_heldout_seeds: vec![args.dusk_heldout_seed],
        net: SegNetConfig::default(),
        train: TrainConfig {
            epochs,
            batch_size: args.batch_size,
            seed: args.seed,
            frozen_blocks: args.frozen_blocks,
            augment: AugmentConfig {
                crop_side: args.crop_side,
                ..AugmentConfig::default()
            },
            ..TrainConfig::default()
        },
        finetune_epochs,
        eval_stride: args.eval_stride,
        device: args.device.resolve()?,
        command: command.trim_end().to_string(),
        notes: Vec::new(),
        assignments_from: args.assignments_from,
    };
    let started = std::time::Instant::now();
    let report = segmentation::run(&config, &|line| eprintln!("{line}"))?;
    for row in &report.rows {
        println!(
            "{}: held-out day mIoU {:.3}",
            row.labels, row.segmentation.miou
        );
    }
    for d in &report.dusk {
        println!(
            "dusk ({}): before {:.3}, after {:.3}",
            d.labels, d.before.miou, d.after.miou
        );
    }
    println!(
        "wrote {} in {:.0} s",
        config.results_dir.join("segmentation.md").display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

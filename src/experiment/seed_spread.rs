//! The seed spread of segmentation training: one training configuration run under several
//! segmentation seeds (decoder initialisation, batch order, augmentations) on the same drive
//! and labels, each model scored on a held-out world's day and dusk drives as served (color
//! constancy class by class), with gray-world gains alone, and as recorded. On short drives a
//! single training says little (issue 11: two seeds 10 points apart with dense supervision);
//! this puts a mean, a spread and a worst seed on a configuration, so two configurations
//! compare by more than one draw each.
//!
//! With several `architectures` the same grid runs for each network (issue 17's
//! "segmentation architectures" table): the same labels and schedule, each model's held-out
//! mIoU and recall per class, its inference time per frame and its parameters. With several
//! `views` it runs for each view of the frames (issue 17's "perspective vs bird's-eye view":
//! the camera image against the BEV grid, `super::perspective`), every model scored in the
//! BEV grid on the same truth.

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;
use tch::Device;

use super::drives::{prepare_drive, DriveSpec, ExperimentError, PreparedDrive};
use super::perspective::{View, PERSPECTIVE_DOWNSCALE};
use super::segmentation::{
    drive_gains, gray_world_gains, pixel_matching, predict_drives_in_view, samples_in_view, score,
    write_ground_truth_assignments, FrameColors, LabelSource, Log, GROUND_TRUTH_METHOD,
};
use crate::evaluate::metrics::SegmentationScores;
use crate::evaluate::Truth;
use crate::mapping::self_training_labeller;
use crate::preprocess::PreprocessParams;
use crate::segmentation::{
    train_self_labelled_and_last_iterate, Architecture, Lineage, PseudoLabels, SegNetConfig,
    SegSample, SegmentationConfig, SegmentationModel, TrainConfig, IGNORE,
};

/// Frames whose prediction is timed per architecture, after as many again to warm up.
const TIMED_FRAMES: usize = 20;

/// Which labels the models train on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
pub enum SpreadLabels {
    /// Every kept frame's dense ground-truth mask (the ladder's ceiling).
    Dense,
    /// The path cells labelled by each clip's true class (the ladder's rung 2).
    TrueClips,
}

#[derive(Debug, Clone)]
pub struct SeedSpreadConfig {
    pub work_dir: PathBuf,
    pub out: PathBuf,
    pub minutes: f64,
    /// The training drive's world.
    pub seed: u64,
    /// The world of the held-out day and dusk drives.
    pub held_out_seed: u64,
    pub labels: SpreadLabels,
    pub seg_seeds: Vec<u64>,
    /// Networks, each trained under every seed.
    pub architectures: Vec<Architecture>,
    /// Views of the frames, each network trained in each.
    pub views: Vec<View>,
    /// The `train_segmentation` job's settings (its seed is replaced by each of `seg_seeds`).
    pub train: TrainConfig,
    pub eval_stride: usize,
    pub device: Device,
    pub command: String,
}

/// Which weights of a run a row scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Weights {
    LastIterate,
    /// The moving average (`ema_decay`).
    Average,
}

impl Weights {
    fn words(self) -> &'static str {
        match self {
            Weights::LastIterate => "last iterate",
            Weights::Average => "weight average",
        }
    }
}

/// The weights a trained model serves.
fn served_weights(model: &SegmentationModel) -> Weights {
    match model.config.train.ema_decay {
        Some(_) => Weights::Average,
        None => Weights::LastIterate,
    }
}

/// One model's held-out scores: as served (color constancy class by class), with the
/// gray-world gains alone, and as recorded.
#[derive(Debug, Clone, Serialize)]
pub struct RowScores {
    pub day: SegmentationScores,
    pub day_gray_world: SegmentationScores,
    pub day_as_recorded: SegmentationScores,
    pub dusk: SegmentationScores,
    pub dusk_gray_world: SegmentationScores,
    pub dusk_as_recorded: SegmentationScores,
}

#[derive(Debug, Clone, Serialize)]
pub struct SeedRow {
    pub architecture: Architecture,
    pub view: View,
    pub seg_seed: u64,
    pub weights: Weights,
    pub scores: RowScores,
    /// The gains served per channel, day and dusk.
    pub served_gains: [[f32; 3]; 2],
    pub gray_world_gains: [[f32; 3]; 2],
    pub train_seconds: f64,
}

/// An architecture's size and speed in a view, from its first served model there.
#[derive(Debug, Clone, Serialize)]
pub struct ArchitectureCost {
    pub architecture: Architecture,
    pub view: View,
    pub parameters: usize,
    /// Median wall time of one frame's prediction (batch of one, as `predict` serves it).
    pub inference_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SeedSpreadReport {
    pub classes: Vec<String>,
    pub rows: Vec<SeedRow>,
    pub costs: Vec<ArchitectureCost>,
    pub seconds: f64,
}

pub fn run(
    config: &SeedSpreadConfig,
    log: &dyn Fn(&str),
) -> Result<SeedSpreadReport, ExperimentError> {
    if config.seg_seeds.is_empty() {
        return Err(ExperimentError::Other("no --seg-seeds given".into()));
    }
    if config.architectures.is_empty() {
        return Err(ExperimentError::Other("no --architectures given".into()));
    }
    if config.views.is_empty() {
        return Err(ExperimentError::Other("no --views given".into()));
    }
    let map_self_training = config.train.self_training.epochs > 0
        && config.train.self_training.labels == PseudoLabels::Map;
    if map_self_training && config.views.contains(&View::Perspective) {
        return Err(ExperimentError::Other(
            "the perspective view cannot self-train on map labels (the map is fused from BEV \
             masks): pass --self-training-epochs 0 or --self-training-labels confident"
                .into(),
        ));
    }
    config
        .train
        .validate()
        .map_err(|e| ExperimentError::Other(e.to_string()))?;
    let started = Instant::now();
    let prepare = |spec: DriveSpec| -> Result<PreparedDrive, ExperimentError> {
        log(&format!("preparing {}", spec.name()));
        let device = config.device;
        prepare_drive(
            &config.work_dir,
            &spec,
            &PreprocessParams::default(),
            device,
        )
    };
    let training = prepare(DriveSpec::day(config.seed, config.minutes))?;
    let day = prepare(DriveSpec::day(config.held_out_seed, config.minutes))?;
    let dusk = prepare(DriveSpec::dusk(config.held_out_seed, config.minutes))?;
    let classes = Truth::load(&day.gt_dir())
        .map_err(|e| ExperimentError::Other(e.to_string()))?
        .classes()
        .to_vec();
    let mut report = SeedSpreadReport {
        classes,
        rows: Vec::new(),
        costs: Vec::new(),
        seconds: 0.0,
    };
    for &view in &config.views {
        let train_samples = training_samples(&training, config.labels, report.classes.len(), view)?;
        log(&format!(
            "{} training frames in the {view:?} view",
            train_samples.len()
        ));
        for &architecture in &config.architectures {
            for &seg_seed in &config.seg_seeds {
                run_one(
                    config,
                    (&training, &train_samples, &day, &dusk),
                    (architecture, view, seg_seed),
                    &mut report,
                    log,
                )?;
                report.seconds = started.elapsed().as_secs_f64();
                write(config, &report)?;
                log(&format!(
                    "{architecture:?}, {view:?}, seed {seg_seed}: day {:.1}, wrote {}",
                    100.0 * report.rows.last().map_or(0.0, |r| r.scores.day.miou),
                    config.out.display()
                ));
            }
        }
    }
    Ok(report)
}

/// The training drive, its samples in the view, and the held-out day and dusk drives.
type Drives<'a> = (
    &'a PreparedDrive,
    &'a [SegSample],
    &'a PreparedDrive,
    &'a PreparedDrive,
);

/// Trains one (architecture, view, seed) and adds its rows (and its cost, the first time).
fn run_one(
    config: &SeedSpreadConfig,
    (training, train_samples, day, dusk): Drives,
    (architecture, view, seg_seed): (Architecture, View, u64),
    report: &mut SeedSpreadReport,
    log: &dyn Fn(&str),
) -> Result<(), ExperimentError> {
    log(&format!(
        "{architecture:?}, {view:?}, segmentation seed {seg_seed}"
    ));
    let clock = Instant::now();
    let (served, last_iterate) = train(
        config,
        training,
        train_samples,
        report.classes.len(),
        (architecture, view, seg_seed),
        log,
    )?;
    let train_seconds = clock.elapsed().as_secs_f64();
    let measured = |c: &ArchitectureCost| c.architecture == architecture && c.view == view;
    if !report.costs.iter().any(measured) {
        let cost = measure_cost((architecture, view), &served, train_samples)?;
        report.costs.push(cost);
    }
    let models = [
        last_iterate.as_ref().map(|m| (Weights::LastIterate, m)),
        Some((served_weights(&served), &served)),
    ];
    for (weights, model) in models.into_iter().flatten() {
        let row = score_model(config, model, view, (day, dusk), report.classes.len())?;
        report.rows.push(SeedRow {
            architecture,
            seg_seed,
            weights,
            train_seconds,
            ..row
        });
    }
    Ok(())
}

/// Parameters and the median time of one frame's prediction, over [`TIMED_FRAMES`] training
/// frames after as many to warm up (what is timed does not depend on what the frame shows).
fn measure_cost(
    (architecture, view): (Architecture, View),
    model: &SegmentationModel,
    samples: &[SegSample],
) -> Result<ArchitectureCost, ExperimentError> {
    let frames: Vec<(&image::RgbImage, &[bool])> = samples
        .iter()
        .take(TIMED_FRAMES)
        .map(|s| (&s.image, &s.visible[..]))
        .collect();
    let inference_ms = model
        .median_ms_per_frame(&frames, 1, (TIMED_FRAMES, TIMED_FRAMES))
        .map_err(|e| ExperimentError::Other(e.to_string()))?;
    Ok(ArchitectureCost {
        architecture,
        view,
        parameters: model.parameters(),
        inference_ms,
    })
}

/// `model` on the held-out drives under every way of coloring their frames.
fn score_model(
    config: &SeedSpreadConfig,
    model: &SegmentationModel,
    view: View,
    (day, dusk): (&PreparedDrive, &PreparedDrive),
    num_classes: usize,
) -> Result<SeedRow, ExperimentError> {
    // Dense supervision trains class i on class i; clip labels are matched like clusters.
    let identity = config.labels == SpreadLabels::Dense;
    let on = |drive: &PreparedDrive, colors| -> Result<SegmentationScores, ExperimentError> {
        let eval = predict_drives_in_view(
            model,
            std::slice::from_ref(drive),
            None,
            config.eval_stride,
            colors,
            view,
        )?;
        let matching = pixel_matching(&eval, model.num_classes(), num_classes, identity);
        Ok(score(&eval, &matching)?.0)
    };
    // Each drive's gains once: the served ones (what `FrameColors::AsServed` measures) cost
    // two predictions of 64 frames each.
    let served = [drive_gains(model, day)?, drive_gains(model, dusk)?];
    let gray_world = [
        gray_world_gains(model, day)?,
        gray_world_gains(model, dusk)?,
    ];
    Ok(SeedRow {
        architecture: model.config.net.architecture,
        view,
        seg_seed: model.config.train.seed,
        weights: Weights::LastIterate,
        scores: RowScores {
            day: on(day, FrameColors::Given(served[0]))?,
            day_as_recorded: on(day, FrameColors::AsRecorded)?,
            day_gray_world: on(day, FrameColors::Given(gray_world[0]))?,
            dusk: on(dusk, FrameColors::Given(served[1]))?,
            dusk_as_recorded: on(dusk, FrameColors::AsRecorded)?,
            dusk_gray_world: on(dusk, FrameColors::Given(gray_world[1]))?,
        },
        served_gains: served.map(|g| g.gains()),
        gray_world_gains: gray_world.map(|g| g.gains()),
        train_seconds: 0.0,
    })
}

fn training_samples(
    drive: &PreparedDrive,
    labels: SpreadLabels,
    num_classes: usize,
    view: View,
) -> Result<Vec<SegSample>, ExperimentError> {
    let source = match labels {
        SpreadLabels::Dense => LabelSource::Dense,
        SpreadLabels::TrueClips => {
            write_ground_truth_assignments(drive)?;
            LabelSource::Clips(GROUND_TRUTH_METHOD.into())
        }
    };
    let mut out = samples_in_view(std::slice::from_ref(drive), &source, num_classes, view)?;
    // As the job forms its samples: frames with no labelled pixel teach nothing.
    out.retain(|s| s.labels.iter().any(|&l| l != IGNORE));
    Ok(out)
}

fn train(
    config: &SeedSpreadConfig,
    drive: &PreparedDrive,
    samples: &[SegSample],
    num_classes: usize,
    (architecture, view, seg_seed): (Architecture, View, u64),
    log: &dyn Fn(&str),
) -> Result<(SegmentationModel, Option<SegmentationModel>), ExperimentError> {
    let mut train = TrainConfig {
        seed: seg_seed,
        ..config.train.clone()
    };
    if view == View::Perspective {
        // A turned or upside-down camera image is no view the robot has: the sky would be
        // below the ground. The BEV grid has no up, so it keeps both.
        train.augment.rotate = false;
        train.augment.flip = false;
    }
    let seg_config = SegmentationConfig {
        net: SegNetConfig {
            num_classes: num_classes as i64,
            architecture,
            ..SegNetConfig::default()
        },
        train,
        class_weights: Vec::new(),
        lineage: Lineage {
            labels: format!("{:?}", config.labels),
            parent: None,
        },
        color_reference: None,
        class_colors: None,
    };
    let bev = drive.artifacts()?.manifest.bev;
    let mut labeller = self_training_labeller(
        &seg_config.train.self_training,
        &bev,
        seg_config.net.num_classes,
    )
    .map_err(|e| ExperimentError::Other(format!("self-training: {e}")))?;
    train_self_labelled_and_last_iterate(
        samples,
        &seg_config,
        None,
        config.device,
        &Log(log),
        labeller.as_mut(),
    )
    .map_err(|e| ExperimentError::Other(e.to_string()))
}

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// Mean, sample standard deviation, worst and best of `values`.
fn spread(values: &[f64]) -> [f64; 4] {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = match values.len() {
        0 | 1 => 0.0,
        _ => values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0),
    };
    let worst = values.iter().copied().fold(f64::INFINITY, f64::min);
    let best = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    [mean, var.sqrt(), worst, best]
}

/// A column of the report: which of a row's scores it shows.
type Column = fn(&RowScores) -> &SegmentationScores;

/// An architecture as the report names it.
fn architecture_words(architecture: Architecture) -> &'static str {
    match architecture {
        Architecture::SkipDecoder => "EfficientNet-Lite0 + skip decoder (default)",
        Architecture::Deeplabv3Plus => "EfficientNet-Lite0 + DeepLabv3+ (ASPP)",
        Architecture::FastScnn => "Fast-SCNN (from scratch)",
    }
}

/// A network in a view, as the report names it (the view only where it is not the BEV).
fn net_words(architecture: Architecture, view: View) -> String {
    match view {
        View::Bev => architecture_words(architecture).to_string(),
        View::Perspective => format!("{}, perspective", architecture_words(architecture)),
    }
}

/// Rows trained alike: one network in one view, one kind of weights.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Group {
    architecture: Architecture,
    view: View,
    weights: Weights,
}

impl Group {
    fn of(row: &SeedRow) -> Self {
        Self {
            architecture: row.architecture,
            view: row.view,
            weights: row.weights,
        }
    }

    fn words(&self) -> String {
        net_words(self.architecture, self.view)
    }
}

impl SeedSpreadReport {
    /// The rows of one group.
    fn rows_of(&self, group: Group) -> Vec<&SeedRow> {
        self.rows.iter().filter(|r| Group::of(r) == group).collect()
    }

    /// The groups with rows, in the run's order.
    fn groups(&self) -> Vec<Group> {
        let mut out: Vec<Group> = Vec::new();
        for row in &self.rows {
            if !out.contains(&Group::of(row)) {
                out.push(Group::of(row));
            }
        }
        out
    }

    pub fn markdown(&self, config: &SeedSpreadConfig) -> String {
        let columns: [(&str, Column); 6] = [
            ("day, as served", |r| &r.day),
            ("day, gray world", |r| &r.day_gray_world),
            ("day, as recorded", |r| &r.day_as_recorded),
            ("dusk, as served", |r| &r.dusk),
            ("dusk, gray world", |r| &r.dusk_gray_world),
            ("dusk, as recorded", |r| &r.dusk_as_recorded),
        ];
        let mut md = format!(
            "# Segmentation seed spread: {} labels, world {} → held-out world {}\n\n\
             Written by `{}` (`src/experiment/seed_spread.rs`) in {:.1} min on {:?}.\n\n\
             Training drive `{}`; held-out `{}` and `{}` (never trained on), every {}-th kept \
             frame scored. Training settings (the segmentation seed replaced per row): \
             `{:?}`.\n\n",
            match config.labels {
                SpreadLabels::Dense => "dense ground-truth",
                SpreadLabels::TrueClips => "true clip-class",
            },
            config.seed,
            config.held_out_seed,
            config.command,
            self.seconds / 60.0,
            config.device,
            DriveSpec::day(config.seed, config.minutes).name(),
            DriveSpec::day(config.held_out_seed, config.minutes).name(),
            DriveSpec::dusk(config.held_out_seed, config.minutes).name(),
            config.eval_stride,
            config.train,
        );
        if config.views.contains(&View::Perspective) {
            md.push_str(&format!(
                "Perspective view: each camera frame downscaled by {PERSPECTIVE_DOWNSCALE} per \
                 side, labelled where its ground falls in a labelled cell of the BEV grid, and \
                 trained without the rotations and flips (a camera image has an up).\n\n"
            ));
        }
        md.push_str(&self.architectures_markdown());
        md.push_str("## Held-out mIoU (%) per segmentation seed\n\n| network | seed | weights |");
        for (name, _) in &columns {
            md.push_str(&format!(" {name} |"));
        }
        md.push_str(" training (s) |\n");
        md.push_str(&"| --- ".repeat(columns.len() + 4));
        md.push_str("|\n");
        for row in &self.rows {
            md.push_str(&format!(
                "| {} | {} | {} |",
                net_words(row.architecture, row.view),
                row.seg_seed,
                row.weights.words()
            ));
            for (_, get) in &columns {
                md.push_str(&format!(" {} |", pct(get(&row.scores).miou)));
            }
            md.push_str(&format!(" {:.0} |\n", row.train_seconds));
        }
        md.push_str(
            "\n## Over the seeds\n\n| network | weights | held-out mIoU (%) | mean | sd | \
             worst | best |\n| --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for group in self.groups() {
            let rows = self.rows_of(group);
            for (name, get) in &columns {
                let values: Vec<f64> = rows.iter().map(|r| get(&r.scores).miou).collect();
                let [mean, sd, worst, best] = spread(&values);
                md.push_str(&format!(
                    "| {} | {} | {name} | {} | {} | {} | {} |\n",
                    group.words(),
                    group.weights.words(),
                    pct(mean),
                    pct(sd),
                    pct(worst),
                    pct(best)
                ));
            }
        }
        md.push_str(
            "\n## Color gains per channel (R, G, B): as served (class by class) / gray world\n\n\
             | network | seed | weights | day | dusk |\n| --- | --- | --- | --- | --- |\n",
        );
        let g = |g: [f32; 3]| format!("{:.2} {:.2} {:.2}", g[0], g[1], g[2]);
        for row in &self.rows {
            md.push_str(&format!(
                "| {} | {} | {} | {} / {} | {} / {} |\n",
                net_words(row.architecture, row.view),
                row.seg_seed,
                row.weights.words(),
                g(row.served_gains[0]),
                g(row.gray_world_gains[0]),
                g(row.served_gains[1]),
                g(row.gray_world_gains[1])
            ));
        }
        md.push_str(
            &self.per_class_markdown("Held-out day IoU per class (%), as served", |scores, c| {
                scores.per_class_iou.get(c).copied().flatten()
            }),
        );
        md
    }

    /// A table of one per-class figure of the served day scores: mean over the seeds (worst),
    /// a row per architecture and weights.
    fn per_class_markdown(
        &self,
        title: &str,
        figure: fn(&SegmentationScores, usize) -> Option<f64>,
    ) -> String {
        let mut md = format!("\n## {title}: mean over the seeds (worst)\n\n| network | weights |");
        for class in &self.classes {
            md.push_str(&format!(" {class} |"));
        }
        md.push('\n');
        md.push_str(&"| --- ".repeat(self.classes.len() + 2));
        md.push_str("|\n");
        for group in self.groups() {
            let rows = self.rows_of(group);
            md.push_str(&format!(
                "| {} | {} |",
                group.words(),
                group.weights.words()
            ));
            for c in 0..self.classes.len() {
                let values: Vec<f64> = rows
                    .iter()
                    .filter_map(|r| figure(&r.scores.day, c))
                    .collect();
                match values.is_empty() {
                    true => md.push_str(" – |"),
                    false => {
                        let [mean, _, worst, _] = spread(&values);
                        md.push_str(&format!(" {} ({}) |", pct(mean), pct(worst)));
                    }
                }
            }
            md.push('\n');
        }
        md
    }

    /// Issue 17's tables: each network's served weights in each view, mean over the seeds
    /// (worst), with its size and speed; then its recall per class. Titled by what the run
    /// compares: views where it has several, else architectures.
    fn architectures_markdown(&self) -> String {
        let views = self.costs.iter().any(|c| c.view != View::Bev);
        let (title, scored) = match views {
            true => (
                "Perspective vs bird's-eye view",
                " Every model is scored in the BEV grid on the same truth: a perspective \
                 prediction is read at the pixel holding each cell's centre.",
            ),
            false => ("Segmentation architectures", ""),
        };
        let mut md = format!(
            "## {title}\n\nServed weights, held-out mIoU as served: mean over the seeds (worst \
             seed).{scored} Inference: the median of one frame's `predict` (batch of one, f32, \
             this run's device and threads) over 20 frames after 20 to warm up.\n\n\
             | network | day mIoU (%) | dusk mIoU (%) | inference (ms / frame) | parameters | \
             day mIoU per ms | training (s, mean) |\n\
             | --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for cost in &self.costs {
            // The served weights: the average where the run kept one, else the last iterate.
            let group = |weights| Group {
                architecture: cost.architecture,
                view: cost.view,
                weights,
            };
            let average = self.rows_of(group(Weights::Average));
            let served = match average.is_empty() {
                true => self.rows_of(group(Weights::LastIterate)),
                false => average,
            };
            let day: Vec<f64> = served.iter().map(|r| r.scores.day.miou).collect();
            let dusk: Vec<f64> = served.iter().map(|r| r.scores.dusk.miou).collect();
            let training: Vec<f64> = served.iter().map(|r| r.train_seconds).collect();
            let [day_mean, _, day_worst, _] = spread(&day);
            let [dusk_mean, _, dusk_worst, _] = spread(&dusk);
            md.push_str(&format!(
                "| {} | {} ({}) | {} ({}) | {:.1} | {} | {:.2} | {:.0} |\n",
                net_words(cost.architecture, cost.view),
                pct(day_mean),
                pct(day_worst),
                pct(dusk_mean),
                pct(dusk_worst),
                cost.inference_ms,
                cost.parameters,
                100.0 * day_mean / cost.inference_ms,
                spread(&training)[0],
            ));
        }
        md.push_str(&self.per_class_markdown(
            "Held-out day recall per class (%), as served",
            |scores, c| {
                scores
                    .confusion_row_shares(c)
                    .and_then(|row| row.get(c).copied())
            },
        ));
        md.push('\n');
        md
    }
}

fn write(config: &SeedSpreadConfig, report: &SeedSpreadReport) -> Result<(), ExperimentError> {
    let io = |e: std::io::Error| ExperimentError::Other(format!("{}: {e}", config.out.display()));
    if let Some(dir) = config.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    std::fs::write(&config.out, report.markdown(config)).map_err(io)?;
    let json =
        serde_json::to_string_pretty(report).map_err(|e| ExperimentError::Other(e.to_string()))?;
    std::fs::write(config.out.with_extension("json"), json).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::spread;

    #[test]
    fn spread_is_mean_sample_sd_worst_best() {
        let [mean, sd, worst, best] = spread(&[1.0, 2.0, 3.0, 6.0]);
        assert_eq!((mean, worst, best), (3.0, 1.0, 6.0));
        assert!((sd - (14.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(spread(&[0.5])[1], 0.0);
    }
}

//! The ladder (issue 11): the method's stages run in-process on simulated drives, each stage in
//! turn replaced by its ground truth, so the quality every stage loses is a number.
//!
//! Per training drive (one per seed; the simulator draws the world and the drive from the same
//! seed, so every seed is a world of its own):
//!
//! 1. **learned**: SE-R → k-means → weak labels → segmentation → masks of the drive's frames →
//!    fused map → routes, every stage as its job runs it with empty parameters;
//! 2. **true clip classes**: the same from the weak labels on, each clip's true class as its
//!    cluster;
//! 3. **true masks**: the simulator's dense masks of the same frames, fused by the same builder
//!    with the same (SLAM-noisy) poses;
//!    3b. **true masks by true poses**: the same masks fused by the simulator's true poses, so
//!    what the SLAM noise costs is a number of its own;
//!    3c. **true masks, wary routes** (a diagnostic, not the contract's planner): the rung-3 map
//!    with every cell priced at the costliest class within [`WARY_RADIUS_CELLS`], so routes keep
//!    off class boundaries that the pose noise may have drawn a cell off;
//! 4. **true map**: the world raster itself;
//!
//! beside them the reference **shortest route** (every cell costs 1) on the learned map, and
//! the same segmentation net trained on the dense masks, the segmentation ceiling.
//!
//! Masks are scored on a held-out day drive (another world, never trained on) and, with no
//! adaptation, on the same drive at dusk, clusters matched to classes by the Hungarian
//! algorithm on its pixels; maps and routes on the training drive's
//! world, clusters named by the Hungarian matching of the training drive's clips (standing in for
//! the person who names them). Every score comes from `crate::evaluate`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

use super::clustering::{ClusteringExperimentError, DriveData};
use super::drives::{
    campus_words, prepare_drive, prepare_frames, DriveSpec, ExperimentError, PreparedDrive,
};
use super::route_picture::{self, RouteAudit, RoutePicture, RouteRecord};
use super::segmentation::{
    bev_image, drive_gains, pixel_matching, predict_drives, samples, score, visibility,
    FrameColors, LabelSource, Log,
};
use crate::clustering::look::MERGE_BY_LOOK;
use crate::clustering::{
    cluster_terrains, cluster_terrains_by_look, most_confident, ClusteringError, ClusteringMethod,
    TerrainClustering, LABEL_SHARE,
};
use crate::embedding::triplets::{TripletError, TripletParams};
use crate::embedding::{
    train_from_visual, EmbeddingConfig, EmbeddingError, EpochLoss, TrainProgress, TrainedEmbedding,
};
use crate::evaluate::metrics::{
    score_route, ClusteringScores, MapScores, Matching, MetricError, RouteScores,
    SegmentationScores,
};
use crate::evaluate::report::{score_clips, score_predicted_map, Assignment, EvaluateError};
use crate::evaluate::{Truth, TruthError};
use crate::geometry::{Trajectory, TumError};
use crate::mapping::fusion::RANGE_WEIGHT_HALF_M;
use crate::mapping::{
    self_training_labeller, FrameLabels, FusedMap, Fusion, MapBuilder, MapError, MapParams,
};
use crate::planning::{
    costliest_within, plan_route, Algorithm, ClassGrid, CostError, CostTable, GridCell,
    UNKNOWN_CLASS,
};
use crate::preprocess::{Artifacts, PreprocessParams};
use crate::segmentation::{
    self as seg, weak_label_image, ClipClusters, Lineage, SegNetConfig, SegSample,
    SegmentationConfig, SegmentationError, SegmentationModel, IGNORE,
};

/// The ground-truth traversal costs of `scripts/demo.sh`, by class name.
pub const GROUND_TRUTH_COSTS: [(&str, f64); 5] = [
    ("asphalt", 1.0),
    ("parking_lot", 1.0),
    ("cobblestone", 2.0),
    ("gravel", 3.0),
    ("grass", 5.0),
];
/// Unknown cells cost what a client gets when it gives no cost (the contract's 10), as in the
/// demo: ground no frame saw is a risk, worth a detour over known ground (at 2, the mean of
/// the class costs, routes cut across unseen ground and paid for it in the demo: docs/benchmarks.md).
pub use crate::planning::costs::DEFAULT_UNKNOWN_COST as UNKNOWN_COST;
/// The fusions every rung's masks are also fused by (fusion, range weight half distance),
/// so one run compares them; the routes use the configured map.
pub const MAP_VARIANTS: [(Fusion, Option<f64>); 4] = [
    (Fusion::Majority, None),
    (Fusion::Majority, Some(RANGE_WEIGHT_HALF_M)),
    (Fusion::Confidence, None),
    (Fusion::Confidence, Some(RANGE_WEIGHT_HALF_M)),
];
/// A terrain-aware route counts as dearer than the shortest route above this ratio (issue 11).
pub const DEARER_TOLERANCE: f64 = 1.02;
/// Rung 3c prices each cell at the costliest class within this many cells: the bundle's SLAM
/// noise (about 2.5 cm a side, 3.6 cm in the plane) moves a pass's class boundaries by up to a
/// 5 cm cell, and an optimal route that runs along a boundary pays the costlier class on every
/// cell the map drew on the wrong side.
pub const WARY_RADIUS_CELLS: usize = 1;
/// Frames per prediction batch.
const BATCH: usize = 8;

#[derive(Debug, thiserror::Error)]
pub enum LadderError {
    #[error(transparent)]
    Drive(#[from] ExperimentError),
    #[error(transparent)]
    Clips(#[from] ClusteringExperimentError),
    #[error("embedding: {0}")]
    Embedding(#[from] EmbeddingError),
    #[error("triplets: {0}")]
    Triplets(#[from] TripletError),
    #[error("k-means: {0}")]
    Clustering(#[from] ClusteringError),
    #[error("segmentation: {0}")]
    Segmentation(#[from] SegmentationError),
    #[error("ground truth: {0}")]
    Truth(#[from] TruthError),
    #[error("scoring: {0}")]
    Evaluate(#[from] EvaluateError),
    #[error("scoring: {0}")]
    Metric(#[from] MetricError),
    #[error("map: {0}")]
    Map(#[from] MapError),
    #[error("raster: {0}")]
    Raster(#[from] crate::planning::RasterError),
    #[error("route costs: {0}")]
    Costs(#[from] CostError),
    #[error("{}: poses: {source}", path.display())]
    Poses { path: PathBuf, source: TumError },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: frame {frame} has no dense ground-truth mask", path.display())]
    NoMask { path: PathBuf, frame: usize },
    #[error("class {0:?} has no ground-truth cost")]
    NoCost(String),
    #[error("{}: {source}", path.display())]
    Picture {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{0} needs the held-out drives, which a maps-only run does not prepare")]
    NoHeldOut(&'static str),
    #[error("parameter {field}: {message}")]
    Param {
        field: &'static str,
        message: String,
    },
}

type Result<T> = std::result::Result<T, LadderError>;

/// What to run. [`LadderConfig::new`] is the pipeline's defaults on 15-minute drives.
#[derive(Debug, Clone)]
pub struct LadderConfig {
    pub work_dir: PathBuf,
    /// The Markdown report.
    pub out: PathBuf,
    pub minutes: f64,
    /// One training day drive per seed.
    pub seeds: Vec<u64>,
    /// The day drive masks are scored on; never trained on.
    pub held_out_seed: u64,
    /// Also score the masks on the held-out drive at dusk (the same world and path), with no
    /// adaptation: what a day model is worth when the light changes.
    pub held_out_dusk: bool,
    /// The dataset's number of terrain classes (K of the audio k-means and the network).
    pub k: usize,
    pub embedding: EmbeddingConfig,
    /// How the audio embeddings are clustered (with that method's default parameters).
    pub clustering: ClusteringMethod,
    /// Share of each cluster's clips, most confident first, whose clusters label the path.
    pub label_share: f64,
    pub segmentation: seg::TrainConfig,
    pub map: MapParams,
    pub route_pairs: usize,
    pub unknown_cost: f64,
    /// Score every n-th kept frame of the held-out drive.
    pub eval_stride: usize,
    pub device: Device,
    /// The command line, for the report.
    pub command: String,
    /// Run the map stage alone: the drive, "3. true masks → map", "4. true map" and the
    /// routes, no training (minutes instead of hours), and no held-out drives.
    pub maps_only: bool,
    /// The campus of every drive (`simulate::campus`; 0 is home).
    pub campus: u64,
}

impl LadderConfig {
    pub fn new(work_dir: PathBuf, out: PathBuf) -> Self {
        Self {
            work_dir,
            out,
            minutes: 15.0,
            seeds: vec![201, 202, 203],
            held_out_seed: 204,
            held_out_dusk: true,
            k: 5,
            embedding: EmbeddingConfig::default(),
            clustering: ClusteringMethod::default(),
            label_share: LABEL_SHARE,
            segmentation: seg::TrainConfig::default(),
            map: MapParams::default(),
            route_pairs: 20,
            unknown_cost: UNKNOWN_COST,
            eval_stride: 2,
            device: Device::Cpu,
            command: String::new(),
            maps_only: false,
            campus: 0,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |field, message: &str| {
            Err(LadderError::Param {
                field,
                message: message.into(),
            })
        };
        if self.seeds.is_empty() {
            return bad("seeds", "list at least one seed");
        }
        if !self.maps_only && self.seeds.contains(&self.held_out_seed) {
            return bad("held_out_seed", "must not be one of the training seeds");
        }
        if !(2..=254).contains(&self.k) {
            return bad("k", "must be in 2..=254");
        }
        if self.route_pairs == 0 {
            return bad("route_pairs", "must be at least 1");
        }
        if !(self.unknown_cost.is_finite() && self.unknown_cost >= 0.0) {
            return bad("unknown_cost", "must be a finite number >= 0");
        }
        if self.eval_stride == 0 {
            return bad("eval_stride", "must be at least 1");
        }
        self.embedding.validate()?;
        self.segmentation.validate()?;
        self.map.validate()?;
        Ok(())
    }
}

/// A row of the ladder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rung {
    Learned,
    TrueClipClasses,
    DenseSupervised,
    TrueMasks,
    TrueMasksTruePoses,
    TrueMasksWary,
    TrueMap,
    Shortest,
}

impl Rung {
    /// A file-name form of the rung.
    pub fn slug(self) -> &'static str {
        match self {
            Rung::Learned => "1-learned",
            Rung::TrueClipClasses => "2-true-clip-classes",
            Rung::DenseSupervised => "dense-supervised",
            Rung::TrueMasks => "3-true-masks",
            Rung::TrueMasksTruePoses => "3b-true-masks-true-poses",
            Rung::TrueMasksWary => "3c-true-masks-wary-routes",
            Rung::TrueMap => "4-true-map",
            Rung::Shortest => "shortest",
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Rung::Learned => "1. learned (SE-R → k-means → segmentation → map)",
            Rung::TrueClipClasses => "2. true clip classes → segmentation → map",
            Rung::DenseSupervised => "dense-supervised segmentation (ceiling)",
            Rung::TrueMasks => "3. true masks → map",
            Rung::TrueMasksTruePoses => "3b. true masks by true poses → map",
            Rung::TrueMasksWary => {
                "3c. true masks → map, wary routes (each cell at the costliest class within 1 cell; diagnostic)"
            }
            Rung::TrueMap => "4. true map",
            Rung::Shortest => "shortest route (reference map, every cell 1)",
        }
    }
}

/// Routes of one map over a seed's pairs, each scored on the true map.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteSummary {
    /// True cost over the true optimum per pair; `None` where no route was planned or it
    /// crossed ground the true map does not have.
    pub ratios: Vec<Option<f64>>,
    pub mean_ratio: Option<f64>,
    pub worst_ratio: Option<f64>,
    /// Share of the pairs (both routes scored) whose route costs more than
    /// [`DEARER_TOLERANCE`] × the shortest route on the true map.
    pub dearer_than_shortest: Option<f64>,
    pub failed: usize,
}

/// A model's masks scored on the held-out day drive and, when scored, at dusk.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldOutScores {
    pub day: SegmentationScores,
    pub dusk: Option<SegmentationScores>,
}

/// One rung's scores on one seed; sections a rung has nothing for are `None`.
#[derive(Debug, Clone, PartialEq)]
pub struct RungScores {
    pub rung: Rung,
    pub clips: Option<ClusteringScores>,
    /// Held-out drive.
    pub segmentation: Option<SegmentationScores>,
    /// The held-out drive at dusk, no adaptation.
    pub dusk_segmentation: Option<SegmentationScores>,
    /// The same model scored on the held-out frames as recorded, when it has color
    /// constancy (what that step buys).
    pub as_recorded: Option<HeldOutScores>,
    /// mIoU over the dense-supervised mIoU.
    pub of_dense: Option<f64>,
    /// The training drive's fused map against its world.
    pub map: Option<MapScores>,
    /// The same masks fused by each of [`MAP_VARIANTS`], in its order (empty for rungs with
    /// no masks): what the vote weighting does, at no extra training.
    pub map_by_fusion: Vec<MapScores>,
    /// Routes that may cross ground the map does not know (at the unknown cost), scored
    /// against the optimum over the whole true map.
    pub routes: Option<RouteSummary>,
    /// Routes kept to the ground the reference map knows (unknown cells impassable), scored
    /// against the optimum over the true map restricted to that ground: map quality alone,
    /// without the loss of ground no frame saw.
    pub routes_known: Option<RouteSummary>,
    /// The picture of the worst of `routes_known` (module `route_picture`), when drawn.
    pub worst_known_picture: Option<PathBuf>,
    /// That route's and the optimum's moves on the truth, split by what the map misread.
    pub worst_known_audit: Option<(RouteAudit, RouteAudit)>,
}

impl RungScores {
    fn new(rung: Rung) -> Self {
        Self {
            rung,
            clips: None,
            segmentation: None,
            dusk_segmentation: None,
            as_recorded: None,
            of_dense: None,
            map: None,
            map_by_fusion: Vec::new(),
            routes: None,
            routes_known: None,
            worst_known_picture: None,
            worst_known_audit: None,
        }
    }
}

/// Everything measured on one training drive.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedResult {
    pub seed: u64,
    pub drive: String,
    pub clips: usize,
    pub triplets_per_epoch: usize,
    /// Frames the learned rung's segmentation trained on.
    pub weak_frames: usize,
    /// The class name each SE-R cluster was given (Hungarian on the training clips).
    pub cluster_names: Vec<Option<String>>,
    pub pairs: usize,
    /// Start and goal of every pair, world metres.
    pub route_ends: Vec<RoutePair>,
    pub min_separation_m: f64,
    pub rungs: Vec<RungScores>,
    /// (stage, seconds) in the order run.
    pub stages: Vec<(String, f64)>,
}

impl SeedResult {
    pub fn rung(&self, rung: Rung) -> Option<&RungScores> {
        self.rungs.iter().find(|r| r.rung == rung)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LadderReport {
    pub classes: Vec<String>,
    /// The held-out day drive (`None` in a maps-only run).
    pub held_out: Option<String>,
    /// The held-out drive at dusk, when scored.
    pub held_out_dusk: Option<String>,
    pub seeds: Vec<SeedResult>,
    pub seconds: f64,
}

/// Runs the ladder on every seed, writing the report after each (so a long run leaves its
/// results so far behind). `log` gets progress lines.
pub fn run(config: &LadderConfig, log: &dyn Fn(&str)) -> Result<LadderReport> {
    config.validate()?;
    let started = Instant::now();
    let held_out = match config.maps_only {
        true => None,
        false => Some(prepare_held_out(config, log)?),
    };
    let mut report = LadderReport {
        classes: match &held_out {
            Some(h) => Truth::load(&h.day.gt_dir())?.classes().to_vec(),
            // Filled from the first training drive's ground truth.
            None => Vec::new(),
        },
        held_out: held_out.as_ref().map(|h| h.day.spec.name()),
        held_out_dusk: held_out
            .as_ref()
            .and_then(|h| h.dusk.as_ref())
            .map(|d| d.spec.name()),
        seeds: Vec::new(),
        seconds: 0.0,
    };
    for &seed in &config.seeds {
        let result = match &held_out {
            Some(h) => run_seed(config, seed, h, &report.classes, log)?,
            None => run_maps_seed(config, seed, &mut report.classes, log)?,
        };
        report.seeds.push(result);
        report.seconds = started.elapsed().as_secs_f64();
        write_report(config, &report)?;
        log(&format!("seed {seed} done: wrote {}", config.out.display()));
    }
    Ok(report)
}

fn prepare_held_out(config: &LadderConfig, log: &dyn Fn(&str)) -> Result<HeldOut> {
    log(&format!(
        "preparing the held-out day drive (seed {})",
        config.held_out_seed
    ));
    let day = prepare(
        config,
        &DriveSpec::day(config.held_out_seed, config.minutes).on_campus(config.campus),
    )?;
    let dusk = match config.held_out_dusk {
        true => {
            log("preparing the held-out drive at dusk");
            Some(prepare(
                config,
                &DriveSpec::dusk(config.held_out_seed, config.minutes).on_campus(config.campus),
            )?)
        }
        false => None,
    };
    Ok(HeldOut { day, dusk })
}

/// The drives masks are scored on: never trained on.
struct HeldOut {
    day: PreparedDrive,
    /// The same world and path at dusk.
    dusk: Option<PreparedDrive>,
}

fn prepare(config: &LadderConfig, spec: &DriveSpec) -> Result<PreparedDrive> {
    let device = config.device;
    Ok(prepare_drive(
        &config.work_dir,
        spec,
        &PreprocessParams::default(),
        device,
    )?)
}

/// Wall time of each stage, in the order run.
#[derive(Default)]
struct Stopwatch {
    stages: Vec<(String, f64)>,
}

impl Stopwatch {
    fn time<T>(&mut self, stage: impl Into<String>, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let started = Instant::now();
        let out = f()?;
        self.stages
            .push((stage.into(), started.elapsed().as_secs_f64()));
        Ok(out)
    }
}

/// What the rungs of one seed share.
struct SeedData<'a> {
    config: &'a LadderConfig,
    drive: PreparedDrive,
    truth: Truth,
    /// `None` in a maps-only run.
    held_out: Option<&'a HeldOut>,
    classes: &'a [String],
    log: &'a dyn Fn(&str),
}

fn run_seed(
    config: &LadderConfig,
    seed: u64,
    held_out: &HeldOut,
    classes: &[String],
    log: &dyn Fn(&str),
) -> Result<SeedResult> {
    let mut clock = Stopwatch::default();
    log(&format!("seed {seed}: preparing the training drive"));
    let drive = clock.time("drive: simulation, preprocessing, patch features", || {
        prepare(
            config,
            &DriveSpec::day(seed, config.minutes).on_campus(config.campus),
        )
    })?;
    let data = DriveData::load(drive.clone())?;
    let s = SeedData {
        config,
        truth: Truth::load(&drive.gt_dir())?,
        drive,
        held_out: Some(held_out),
        classes,
        log,
    };

    log(&format!(
        "seed {seed}: SE-R, {} epochs",
        config.embedding.train.epochs
    ));
    let (audio, triplets) = clock.time("SE-R training", || train_audio(config, &data, log))?;
    let (clusters, confident) = clock.time("k-means", || cluster(config, &audio, &data))?;
    drop(audio);
    let learned_clips = clip_assignments(&s.drive, &data, &clusters)?;
    let (mut learned, learned_map, naming, weak_frames) = labels_to_map(
        &s,
        Rung::Learned,
        &learned_clips,
        &confident,
        config.k,
        &mut clock,
    )?;

    let true_clips = true_clip_assignments(&s);
    let (mut true_clip, true_clip_map, true_naming, _) = labels_to_map(
        &s,
        Rung::TrueClipClasses,
        &true_clips,
        &vec![true; true_clips.len()],
        classes.len(),
        &mut clock,
    )?;

    let dense = dense_rung(&s, &mut clock)?;
    let dense_miou = dense.segmentation.as_ref().map(|d| d.miou);
    for rung in [&mut learned, &mut true_clip] {
        rung.of_dense = of_dense(rung.segmentation.as_ref(), dense_miou);
    }

    let identity = identity_matching(classes.len());
    let mut stage = MapStage::run(&s, &mut clock)?;
    let (pairs, min_separation_m) = route_pairs(
        &learned_map,
        &[&true_clip_map, &stage.masks_map],
        &s.truth.world,
        config.route_pairs,
        seed,
    );
    log_pairs(log, seed, &pairs, min_separation_m);
    let mut shortest = RungScores::new(Rung::Shortest);
    clock.time("routes", || {
        let mut maps = vec![
            RouteMap::new(&mut learned, Some(&learned_map), &naming),
            RouteMap::new(&mut true_clip, Some(&true_clip_map), &true_naming),
        ];
        maps.extend(stage.route_maps(&identity));
        score_routes(
            &s,
            &pairs,
            (&learned_map, &naming),
            &mut maps,
            &mut shortest,
        )
    })?;
    let MapStage {
        true_masks,
        true_poses,
        wary,
        true_map,
        ..
    } = stage;

    Ok(SeedResult {
        seed,
        drive: s.drive.spec.name(),
        clips: data.spectrograms.len(),
        triplets_per_epoch: triplets,
        weak_frames,
        cluster_names: naming
            .cluster_to_class
            .iter()
            .map(|c| c.and_then(|c| classes.get(c).cloned()))
            .collect(),
        pairs: pairs.len(),
        route_ends: pairs,
        min_separation_m,
        rungs: vec![
            learned, true_clip, dense, true_masks, true_poses, wary, true_map, shortest,
        ],
        stages: clock.stages,
    })
}

/// The map stage alone (`LadderConfig::maps_only`): the drive's frames and ground truth (no
/// patch features), "3. true masks → map", "4. true map" and the shortest route, pairs drawn
/// among the cells the masks' map and the truth know, the masks' map the reference (the
/// mapped area, the shortest route). No rung trains, so what the map stage itself loses on
/// routes is measured in minutes.
fn run_maps_seed(
    config: &LadderConfig,
    seed: u64,
    classes: &mut Vec<String>,
    log: &dyn Fn(&str),
) -> Result<SeedResult> {
    let mut clock = Stopwatch::default();
    log(&format!("seed {seed}: preparing the drive (maps only)"));
    let drive = clock.time("drive: simulation, preprocessing", || {
        Ok(prepare_frames(
            &config.work_dir,
            &DriveSpec::day(seed, config.minutes).on_campus(config.campus),
            &PreprocessParams::default(),
        )?)
    })?;
    let truth = Truth::load(&drive.gt_dir())?;
    if classes.is_empty() {
        *classes = truth.classes().to_vec();
    }
    let s = SeedData {
        config,
        drive,
        truth,
        held_out: None,
        classes,
        log,
    };
    let identity = identity_matching(classes.len());
    let mut stage = MapStage::run(&s, &mut clock)?;
    let (pairs, min_separation_m) = route_pairs(
        &stage.masks_map,
        &[],
        &s.truth.world,
        config.route_pairs,
        seed,
    );
    log_pairs(log, seed, &pairs, min_separation_m);
    let mut shortest = RungScores::new(Rung::Shortest);
    let reference = stage.masks_map.clone();
    clock.time("routes", || {
        let mut maps = stage.route_maps(&identity);
        score_routes(
            &s,
            &pairs,
            (&reference, &identity),
            &mut maps,
            &mut shortest,
        )
    })?;
    let MapStage {
        true_masks,
        true_poses,
        wary,
        true_map,
        ..
    } = stage;
    Ok(SeedResult {
        seed,
        drive: s.drive.spec.name(),
        clips: 0,
        triplets_per_epoch: 0,
        weak_frames: 0,
        cluster_names: Vec::new(),
        pairs: pairs.len(),
        route_ends: pairs,
        min_separation_m,
        rungs: vec![true_masks, true_poses, wary, true_map, shortest],
        stages: clock.stages,
    })
}

/// The rungs that fuse the simulator's true masks (3, 3b, 3c) and the true map (4), with
/// the maps they plan on: the full ladder and a maps-only run share them.
struct MapStage {
    true_masks: RungScores,
    masks_map: ClassGrid,
    true_poses: RungScores,
    true_poses_map: ClassGrid,
    wary: RungScores,
    wary_map: ClassGrid,
    true_map: RungScores,
}

impl MapStage {
    fn run(s: &SeedData, clock: &mut Stopwatch) -> Result<Self> {
        let (true_masks, masks_map) = true_masks_rung(s, clock)?;
        let (true_poses, true_poses_map) = true_poses_rung(s, clock)?;
        let (wary, wary_map) = wary_rung(s, &masks_map)?;
        Ok(Self {
            true_masks,
            masks_map,
            true_poses,
            true_poses_map,
            wary,
            wary_map,
            true_map: true_map_rung(s),
        })
    }

    /// The four rungs as route maps, in report order.
    fn route_maps<'a>(&'a mut self, identity: &'a Matching) -> Vec<RouteMap<'a>> {
        vec![
            RouteMap::new(&mut self.true_masks, Some(&self.masks_map), identity),
            RouteMap::new(&mut self.true_poses, Some(&self.true_poses_map), identity),
            RouteMap::new(&mut self.wary, Some(&self.wary_map), identity),
            RouteMap::new(&mut self.true_map, None, identity),
        ]
    }
}

fn log_pairs(log: &dyn Fn(&str), seed: u64, pairs: &[RoutePair], min_separation_m: f64) {
    log(&format!(
        "seed {seed}: {} route pairs at least {min_separation_m:.1} m apart",
        pairs.len()
    ));
}

/// "3. true masks → map": the simulator's dense masks of the drive's kept frames fused by the
/// bundle's (SLAM-noisy) poses, scored on the world; returns the rung and its map.
fn true_masks_rung(s: &SeedData, clock: &mut Stopwatch) -> Result<(RungScores, ClassGrid)> {
    let poses = trajectory(&s.drive)?;
    masks_by_poses_rung(s, clock, Rung::TrueMasks, &poses)
}

/// "3b. true masks by true poses → map": the same masks fused by the simulator's true poses,
/// which leaves the SLAM noise out; returns the rung and its map.
fn true_poses_rung(s: &SeedData, clock: &mut Stopwatch) -> Result<(RungScores, ClassGrid)> {
    let poses = s.drive.true_trajectory()?;
    masks_by_poses_rung(s, clock, Rung::TrueMasksTruePoses, &poses)
}

fn masks_by_poses_rung(
    s: &SeedData,
    clock: &mut Stopwatch,
    rung: Rung,
    poses: &Trajectory,
) -> Result<(RungScores, ClassGrid)> {
    let identity = identity_matching(s.classes.len());
    let stage = format!("{}: map", rung.label());
    let (masks_map, masks_variants) = clock.time(stage, || fuse_true_masks(s, poses))?;
    let mut rung = RungScores::new(rung);
    rung.map = Some(score_predicted_map(&s.truth, &masks_map.grid, &identity));
    rung.map_by_fusion = masks_variants
        .iter()
        .map(|m| score_predicted_map(&s.truth, &m.grid, &identity))
        .collect();
    Ok((rung, masks_map.grid))
}

/// "3c": the true masks' map with each cell priced at the costliest class within
/// [`WARY_RADIUS_CELLS`] (by the ground-truth costs); its map accuracy is not scored, since
/// it is a pricing of the rung-3 map, not a map of its own.
fn wary_rung(s: &SeedData, masks_map: &ClassGrid) -> Result<(RungScores, ClassGrid)> {
    let costs = class_costs(&identity_matching(s.classes.len()), s.classes, None)?;
    let grid = costliest_within(masks_map, &costs, WARY_RADIUS_CELLS)?;
    Ok((RungScores::new(Rung::TrueMasksWary), grid))
}

/// "4. true map": the world raster itself.
fn true_map_rung(s: &SeedData) -> RungScores {
    let mut rung = RungScores::new(Rung::TrueMap);
    let identity = identity_matching(s.classes.len());
    rung.map = Some(score_predicted_map(&s.truth, &s.truth.world, &identity));
    rung
}

/// A rung's map for the routes: the scores to fill in, its raster (`None`: the true map, which
/// within the mapped area knows that area only) and its clusters' names.
struct RouteMap<'a> {
    scores: &'a mut RungScores,
    grid: Option<&'a ClassGrid>,
    naming: &'a Matching,
}

impl<'a> RouteMap<'a> {
    fn new(scores: &'a mut RungScores, grid: Option<&'a ClassGrid>, naming: &'a Matching) -> Self {
        Self {
            scores,
            grid,
            naming,
        }
    }
}

/// Plans the pairs on every rung's map with the ground-truth costs of its (named) classes and
/// on the reference map (the learned one; the masks' in a maps-only run) with every cell 1,
/// scores each route on the true map, and fills in each rung's routes twice: crossing unknown
/// ground at the unknown cost, and kept to the ground the reference map knows ("the mapped
/// area"); `shortest` gets the reference routes' two summaries. Draws each rung's worst route
/// within the mapped area.
fn score_routes(
    s: &SeedData,
    pairs: &[RoutePair],
    reference: (&ClassGrid, &Matching),
    maps: &mut [RouteMap],
    shortest: &mut RungScores,
) -> Result<()> {
    let known_truth = restrict_to_known(&s.truth.world, reference.0)?;
    let anywhere = score_routes_on(
        s,
        pairs,
        reference.0,
        maps,
        Some(s.config.unknown_cost),
        &s.truth.world,
    )?;
    let known = score_routes_on(s, pairs, reference.0, maps, None, &known_truth)?;
    shortest.routes = Some(summarise(&scores_of(&anywhere), &scores_of(&anywhere)));
    shortest.routes_known = Some(summarise(&scores_of(&known), &scores_of(&known)));
    let mut reference_map = RouteMap::new(shortest, Some(reference.0), reference.1);
    draw_worst(s, &mut reference_map, reference.0, &known, &known_truth)?;
    Ok(())
}

/// One pass of [`score_routes`]: unknown cells cost `unknown` (`None`: impassable) on every
/// map, routes are scored on `truth`; fills `routes` or `routes_known` accordingly (drawing
/// each rung's worst route for the latter) and returns the reference's routes.
fn score_routes_on(
    s: &SeedData,
    pairs: &[RoutePair],
    reference: &ClassGrid,
    maps: &mut [RouteMap],
    unknown: Option<f64>,
    truth: &ClassGrid,
) -> Result<Vec<Option<PlannedRoute>>> {
    let truth_costs = class_costs(&identity_matching(s.classes.len()), s.classes, unknown)?;
    let mut unit = CostTable::default();
    unit.set(UNKNOWN_CLASS, unknown.map(|_| 1.0))?;
    let shortest = plan_all(reference, &unit, pairs, truth, &truth_costs)?;
    for map in maps.iter_mut() {
        // Within the mapped area every map keeps to the reference's known cells, so a map
        // fused by other poses (3b) knows no ground the truth there lacks.
        let restricted = match unknown {
            Some(_) => None,
            None => map
                .grid
                .map(|g| restrict_to_known(g, reference))
                .transpose()?,
        };
        let grid = restricted.as_ref().or(map.grid).unwrap_or(truth);
        let costs = class_costs(map.naming, s.classes, unknown)?;
        let planned = plan_all(grid, &costs, pairs, truth, &truth_costs)?;
        let summary = summarise(&scores_of(&planned), &scores_of(&shortest));
        match unknown {
            Some(_) => map.scores.routes = Some(summary),
            None => {
                map.scores.routes_known = Some(summary);
                draw_worst(s, map, grid, &planned, truth)?;
            }
        }
    }
    Ok(shortest)
}

/// Writes the picture of the rung's worst route within the mapped area (the highest ratio)
/// beside the optimum on `truth`, into `<work dir>/ladder-routes/`, and names it in the rung's
/// scores. A rung with no scored route gets none.
fn draw_worst(
    s: &SeedData,
    map: &mut RouteMap,
    grid: &ClassGrid,
    planned: &[Option<PlannedRoute>],
    truth: &ClassGrid,
) -> Result<()> {
    let worst = planned
        .iter()
        .flatten()
        .filter_map(|p| Some((p, p.scores.ratio?)))
        .max_by(|a, b| a.1.total_cmp(&b.1));
    let Some((worst, ratio)) = worst else {
        return Ok(());
    };
    let truth_costs = class_costs(&identity_matching(s.classes.len()), s.classes, None)?;
    let (start, goal) = (worst.path[0], worst.path[worst.path.len() - 1]);
    let Ok(optimum) = plan_route(truth, &truth_costs, start, goal, Algorithm::AStar) else {
        return Ok(());
    };
    let picture = RoutePicture {
        truth,
        map: grid,
        naming: map.naming,
        classes: s.classes,
        route: &worst.path,
        optimum: &optimum.path,
    };
    let path = picture_path(s, map.scores.rung);
    let written = picture
        .write(&path)
        .map_err(|source| LadderError::Picture {
            path: path.clone(),
            source,
        })?;
    map.scores.worst_known_picture = written.then_some(path.clone());
    let audit = |p: &[[f64; 2]]| RouteAudit::of(p, truth, grid, map.naming, &truth_costs);
    let record = RouteRecord {
        rung: map.scores.rung.label(),
        ratio,
        route: &worst.path,
        optimum: &optimum.path,
        route_audit: audit(&worst.path),
        optimum_audit: audit(&optimum.path),
        map_georef: *grid.georef(),
    };
    map.scores.worst_known_audit = Some((record.route_audit, record.optimum_audit));
    write_record(&path, &record, grid)
}

/// The worst route's record (`.json`) and the rung's map raster (`-map.png`) beside its
/// picture, so the routes and the map can be studied cell by cell.
fn write_record(picture: &Path, record: &RouteRecord, grid: &ClassGrid) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LadderError::Io { path, source }
    };
    let json = picture.with_extension("json");
    let text = serde_json::to_vec(record).map_err(|e| LadderError::Io {
        path: json.clone(),
        source: e.into(),
    })?;
    std::fs::write(&json, text).map_err(io(&json))?;
    let raster = picture.with_extension("map.png");
    crate::mapping::export::classes_image(grid)
        .save(&raster)
        .map_err(|source| LadderError::Picture {
            path: raster.clone(),
            source,
        })
}

/// `<work dir>/ladder-routes/<drive>-<rung>-worst-within-mapped.png`.
fn picture_path(s: &SeedData, rung: Rung) -> PathBuf {
    s.config.work_dir.join("ladder-routes").join(format!(
        "{}-{}-worst-within-mapped.png",
        s.drive.spec.name(),
        rung.slug()
    ))
}

/// `truth` (or any map) with every cell the reference map does not know (by the cell centre's
/// world position) made unknown.
fn restrict_to_known(truth: &ClassGrid, learned: &ClassGrid) -> Result<ClassGrid> {
    let geo = *truth.georef();
    let cells = truth
        .cells()
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            let p = geo.cell_centre(GridCell {
                row: i / geo.width,
                col: i % geo.width,
            });
            match learned.class_at(p[0], p[1]) {
                Some(k) if k != UNKNOWN_CLASS => c,
                _ => UNKNOWN_CLASS,
            }
        })
        .collect();
    Ok(ClassGrid::new(geo, cells)?)
}

/// Per-epoch losses of the audio training, every tenth epoch.
struct AudioLog<'a>(&'a dyn Fn(&str));

impl TrainProgress<EpochLoss> for AudioLog<'_> {
    fn epoch_done(&self, done: usize, epochs: usize, loss: &EpochLoss) {
        if done.is_multiple_of(10) || done == epochs {
            (self.0)(&format!(
                "  epoch {done}/{epochs}: loss {:.4} (triplet {:.4}, reconstruction {:.4})",
                loss.total, loss.triplet, loss.reconstruction
            ));
        }
    }
    fn cancelled(&self) -> bool {
        false
    }
}

/// SE-R as the `train_audio` job trains it with empty parameters (src/jobs/learning.rs): the
/// default triplet mechanism on the patch features, one triplet per clip with a patch, the
/// visual k-means at the dataset's K, redrawn every epoch when the default says so. Returns the
/// model and the triplets per epoch.
fn train_audio(
    config: &LadderConfig,
    data: &DriveData,
    log: &dyn Fn(&str),
) -> Result<(TrainedEmbedding, usize)> {
    let params = TripletParams::for_clips(&data.visual, config.k);
    Ok(train_from_visual(
        &data.spectrograms,
        &data.visual,
        &data.times,
        &params,
        &config.embedding,
        config.device,
        &AudioLog(log),
    )?)
}

/// The embeddings clustered as the `cluster` job clusters them with empty parameters, and
/// which clips label the path as `train_segmentation` picks them by default.
fn cluster(
    config: &LadderConfig,
    model: &TrainedEmbedding,
    data: &DriveData,
) -> Result<(Vec<usize>, Vec<bool>)> {
    let embeddings = model.embed(&data.spectrograms)?;
    let params = TerrainClustering::with_method(config.clustering, config.k);
    let fit = if MERGE_BY_LOOK {
        cluster_terrains_by_look(&embeddings, &data.visual, &params)?
    } else {
        cluster_terrains(&embeddings, &params)?
    };
    let scored = fit.model.assign_with_confidence(&embeddings)?;
    let confident = most_confident(&scored, config.k, config.label_share);
    Ok((fit.assignments, confident))
}

/// The clustering as the report states it.
fn clustering_words(method: ClusteringMethod) -> String {
    let default = if method == ClusteringMethod::default() {
        "the `cluster` job's default, "
    } else {
        ""
    };
    match TerrainClustering::with_method(method, 2) {
        TerrainClustering::KMeans(p) if MERGE_BY_LOOK => format!(
            "{default}k-means (k-means++, {} restarts) at K + 1 to K + 3, merged back to K by \
             the look of the clusters' patches",
            p.n_runs
        ),
        TerrainClustering::KMeans(p) => {
            format!("{default}k-means (k-means++, {} restarts)", p.n_runs)
        }
        TerrainClustering::GaussianMixture(p) => format!(
            "{default}a Gaussian mixture on {} principal components ({} restarts)",
            p.components, p.n_runs
        ),
        TerrainClustering::Spectral(p) => format!(
            "{default}self-tuning spectral clustering, the consensus of the scales {:?}",
            p.scale_neighbours
        ),
    }
}

/// The clusters of the drive's kept clips in the contract's assignment form, which
/// `evaluate` scores.
fn clip_assignments(
    drive: &PreparedDrive,
    data: &DriveData,
    clusters: &[usize],
) -> Result<Vec<Assignment>> {
    let spans: HashMap<usize, (f64, f64)> = drive
        .artifacts()?
        .clips
        .iter()
        .map(|c| (c.index, (c.t_start, c.t_end)))
        .collect();
    Ok(data
        .clip_index
        .iter()
        .zip(clusters)
        .map(|(&clip_index, &cluster)| {
            let (t_start, t_end) = spans.get(&clip_index).copied().unwrap_or_default();
            Assignment {
                recording_id: drive.spec.name(),
                clip_index,
                t_start,
                t_end,
                cluster,
            }
        })
        .collect())
}

/// Every clip's true class as its cluster.
fn true_clip_assignments(s: &SeedData) -> Vec<Assignment> {
    s.truth
        .gt
        .clips
        .iter()
        .map(|c| Assignment {
            recording_id: s.drive.spec.name(),
            clip_index: c.clip_index,
            t_start: c.t_start,
            t_end: c.t_end,
            cluster: c.class as usize,
        })
        .collect()
}

fn identity_matching(classes: usize) -> Matching {
    Matching {
        cluster_to_class: (0..classes).map(Some).collect(),
        num_classes: classes,
    }
}

/// From clip clusters on: weak labels (from the clips `labelling` marks), segmentation,
/// held-out masks, the training drive's fused map. Returns the rung's scores (the clip scores
/// over every clip), its map, the clusters' naming and the frames trained on.
fn labels_to_map(
    s: &SeedData,
    rung: Rung,
    assignments: &[Assignment],
    labelling: &[bool],
    num_classes: usize,
    clock: &mut Stopwatch,
) -> Result<(RungScores, ClassGrid, Matching, usize)> {
    let name = match rung {
        Rung::Learned => "SE-R labels",
        _ => "true clip classes",
    };
    let clips = score_clips(&s.truth, assignments, None)?;
    let clusters = ClipClusters::from_pairs(
        assignments
            .iter()
            .zip(labelling)
            .map(|(a, &labels)| (a.clip_index, labels.then_some(a.cluster))),
    );
    let samples = weak_samples(&s.drive, &clusters)?;
    let frames = samples.len();
    (s.log)(&format!(
        "{}: segmentation on {name}, {frames} frames, {} epochs",
        s.drive.spec.name(),
        s.config.segmentation.epochs
    ));
    let model = clock.time(format!("{name}: segmentation training"), || {
        train_segmentation(s, &samples, num_classes, name)
    })?;
    drop(samples);
    let mut scores = RungScores::new(rung);
    clock.time(format!("{name}: held-out masks"), || {
        score_held_out(s, &model, false, &mut scores)
    })?;
    let (map, variants) = clock.time(format!("{name}: masks and map"), || {
        fuse_predictions(s, &model)
    })?;
    scores.map = Some(score_predicted_map(
        &s.truth,
        &map.grid,
        &clips.all.matching,
    ));
    scores.map_by_fusion = variants
        .iter()
        .map(|m| score_predicted_map(&s.truth, &m.grid, &clips.all.matching))
        .collect();
    let naming = clips.all.matching.clone();
    scores.clips = Some(clips.all);
    Ok((scores, map.grid, naming, frames))
}

/// The segmentation ceiling: the same net trained on the dense masks of the training drive.
fn dense_rung(s: &SeedData, clock: &mut Stopwatch) -> Result<RungScores> {
    let k = s.classes.len();
    let samples = samples(std::slice::from_ref(&s.drive), &LabelSource::Dense, k)?;
    (s.log)(&format!(
        "{}: dense-supervised segmentation, {} frames",
        s.drive.spec.name(),
        samples.len()
    ));
    let model = clock.time("dense masks: segmentation training", || {
        train_segmentation(s, &samples, k, "dense ground truth")
    })?;
    drop(samples);
    let mut scores = RungScores::new(Rung::DenseSupervised);
    clock.time("dense masks: held-out masks", || {
        score_held_out(s, &model, true, &mut scores)
    })?;
    let seg = scores.segmentation.as_ref();
    scores.of_dense = of_dense(seg, seg.map(|d| d.miou));
    Ok(scores)
}

fn of_dense(scores: Option<&SegmentationScores>, dense_miou: Option<f64>) -> Option<f64> {
    let (miou, dense) = (scores?.miou, dense_miou?);
    (dense > 0.0).then(|| miou / dense)
}

/// The training frames as the `train_segmentation` job forms them (src/jobs/segmentation.rs):
/// kept frames with at least one labelled path cell whose clip has a cluster, with their
/// poses from the bundle.
fn weak_samples(drive: &PreparedDrive, clusters: &ClipClusters) -> Result<Vec<SegSample>> {
    let artifacts = drive.artifacts()?;
    let visible = visibility(&artifacts)?;
    let trajectory = trajectory(drive)?;
    let mut out = Vec::new();
    for frame in artifacts
        .frames
        .iter()
        .filter(|f| f.kept && f.labelled_cells > 0)
    {
        let labels = weak_label_image(
            &artifacts
                .labels(frame.index)
                .map_err(ExperimentError::from)?,
            clusters,
        );
        if labels.iter().all(|&l| l == IGNORE) {
            continue;
        }
        out.push(SegSample {
            image: bev_image(&artifacts, frame.index)?,
            labels,
            visible: visible.clone(),
            recording: 0,
            pose: trajectory.pose_at(frame.timestamp),
        });
    }
    Ok(out)
}

/// The network and schedule of the `train_segmentation` job with empty parameters.
fn train_segmentation(
    s: &SeedData,
    samples: &[SegSample],
    num_classes: usize,
    labels: &str,
) -> Result<SegmentationModel> {
    let config = SegmentationConfig {
        net: SegNetConfig {
            num_classes: num_classes as i64,
            ..SegNetConfig::default()
        },
        train: s.config.segmentation.clone(),
        class_weights: Vec::new(),
        lineage: Lineage {
            labels: labels.to_string(),
            parent: None,
        },
        color_reference: None,
        class_colors: None,
    };
    let bev = s.drive.artifacts()?.manifest.bev;
    let mut labeller =
        self_training_labeller(&config.train.self_training, &bev, config.net.num_classes)?;
    Ok(seg::train_self_labelled(
        samples,
        &config,
        None,
        s.config.device,
        &Log(s.log),
        labeller.as_mut(),
    )?)
}

/// Scores on the held-out day drive and, when scored, at dusk, clusters matched on each drive's
/// pixels (identity for dense supervision).
fn held_out_scores(
    s: &SeedData,
    model: &SegmentationModel,
    identity: bool,
    colors: FrameColors,
) -> Result<HeldOutScores> {
    let on = |drive: &PreparedDrive| -> Result<SegmentationScores> {
        let eval = predict_drives(
            model,
            std::slice::from_ref(drive),
            None,
            s.config.eval_stride,
            colors,
        )?;
        let matching = pixel_matching(&eval, model.num_classes(), s.classes.len(), identity);
        Ok(score(&eval, &matching)?.0)
    };
    let held_out = s.held_out.ok_or(LadderError::NoHeldOut("scoring masks"))?;
    Ok(HeldOutScores {
        day: on(&held_out.day)?,
        dusk: held_out.dusk.as_ref().map(on).transpose()?,
    })
}

/// A rung's held-out scores as the service serves its masks and, for a model with color
/// constancy, with the frames as recorded too.
fn score_held_out(
    s: &SeedData,
    model: &SegmentationModel,
    identity: bool,
    scores: &mut RungScores,
) -> Result<()> {
    let served = held_out_scores(s, model, identity, FrameColors::AsServed)?;
    scores.segmentation = Some(served.day);
    scores.dusk_segmentation = served.dusk;
    if model.uses_color_constancy() {
        scores.as_recorded = Some(held_out_scores(
            s,
            model,
            identity,
            FrameColors::AsRecorded,
        )?);
    }
    Ok(())
}

/// A table cell: the mean of `values` and, over several seeds, the worst in brackets; "–"
/// when there is none.
fn mean_worst_cell(values: &[f64]) -> String {
    if values.is_empty() {
        return " – |".to_string();
    }
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let worst = values.iter().copied().fold(f64::INFINITY, f64::min);
    if values.len() > 1 {
        format!(" {mean:.1} ({worst:.1}) |")
    } else {
        format!(" {mean:.1} |")
    }
}

/// One frame's mask for the map, with class probabilities when the fusion is Bayesian.
struct FrameMask {
    classes: Vec<u8>,
    probabilities: Option<Vec<f32>>,
    /// Each pixel's max softmax (1 where the mask is the truth).
    confidence: Vec<f32>,
}

/// Fuses the kept frames of the training drive by its bundle's poses, as `build_map` does;
/// `masks` gives the masks of a batch of frame indices.
fn fuse(
    s: &SeedData,
    artifacts: &Artifacts,
    k: usize,
    trajectory: &Trajectory,
    masks: &mut dyn FnMut(&[usize]) -> Result<Vec<FrameMask>>,
) -> Result<(FusedMap, Vec<FusedMap>)> {
    let mut builder = MapBuilder::new(s.config.map, &artifacts.manifest.bev, k)?;
    let mut variants = MAP_VARIANTS
        .iter()
        .map(|&(fusion, range_weight_half_m)| {
            let params = MapParams {
                fusion,
                range_weight_half_m,
                ..s.config.map
            };
            MapBuilder::new(params, &artifacts.manifest.bev, k)
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let frames: Vec<(usize, f64)> = artifacts
        .frames
        .iter()
        .filter(|f| f.kept)
        .map(|f| (f.index, f.timestamp))
        .collect();
    for group in frames.chunks(BATCH) {
        let indices: Vec<usize> = group.iter().map(|f| f.0).collect();
        for (&(_, t), mask) in group.iter().zip(masks(&indices)?) {
            let labels = FrameLabels {
                mask: &mask.classes,
                probabilities: mask.probabilities.as_deref(),
                confidence: Some(&mask.confidence),
            };
            builder.add_frame_at(trajectory, t, labels)?;
            for variant in &mut variants {
                variant.add_frame_at(trajectory, t, labels)?;
            }
        }
    }
    let variants = variants
        .into_iter()
        .map(MapBuilder::finish)
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok((builder.finish()?, variants))
}

fn trajectory(drive: &PreparedDrive) -> Result<Trajectory> {
    Ok(drive.trajectory()?)
}

/// The model's masks of the training drive's frames, fused.
fn fuse_predictions(s: &SeedData, model: &SegmentationModel) -> Result<(FusedMap, Vec<FusedMap>)> {
    // Fused as `build_map` fuses: in the device's inference precision.
    let copy = model.inference_copy()?;
    let model = copy.as_ref().unwrap_or(model);
    let artifacts = s.drive.artifacts()?;
    let visible = visibility(&artifacts)?;
    let bayes = s.config.map.fusion == Fusion::Bayes;
    let gains = drive_gains(model, &s.drive)?;
    let mut masks = |frames: &[usize]| -> Result<Vec<FrameMask>> {
        let images = frames
            .iter()
            .map(|&f| bev_image(&artifacts, f).map(|image| gains.applied(&image)))
            .collect::<std::result::Result<Vec<RgbImage>, _>>()?;
        let inputs: Vec<(&RgbImage, &[bool])> = images.iter().map(|i| (i, &visible[..])).collect();
        let predictions = model.predict_batch(&inputs)?;
        predictions
            .into_iter()
            .zip(&images)
            .map(|(p, image)| -> Result<FrameMask> {
                let probabilities = if bayes {
                    Some(model.class_probabilities(image, &visible)?)
                } else {
                    None
                };
                Ok(FrameMask {
                    classes: p.classes,
                    probabilities,
                    confidence: p.confidence,
                })
            })
            .collect()
    };
    let trajectory = trajectory(&s.drive)?;
    fuse(s, &artifacts, model.num_classes(), &trajectory, &mut masks)
}

/// The simulator's dense masks of the same frames, fused by `trajectory` (one-hot
/// probabilities for Bayes).
fn fuse_true_masks(s: &SeedData, trajectory: &Trajectory) -> Result<(FusedMap, Vec<FusedMap>)> {
    let artifacts = s.drive.artifacts()?;
    let k = s.classes.len();
    let bayes = s.config.map.fusion == Fusion::Bayes;
    let gt = &s.truth.gt;
    let mut masks = |frames: &[usize]| -> Result<Vec<FrameMask>> {
        frames
            .iter()
            .map(|&frame| -> Result<FrameMask> {
                let classes = gt.mask(frame).map_err(TruthError::from)?.ok_or_else(|| {
                    LadderError::NoMask {
                        path: gt.dir.clone(),
                        frame,
                    }
                })?;
                let probabilities = bayes.then(|| one_hot(&classes, k));
                Ok(FrameMask {
                    confidence: vec![1.0; classes.len()],
                    classes,
                    probabilities,
                })
            })
            .collect()
    };
    fuse(s, &artifacts, k, trajectory, &mut masks)
}

/// K × H × W probabilities, 1 for each pixel's class.
fn one_hot(mask: &[u8], k: usize) -> Vec<f32> {
    let n = mask.len();
    let mut p = vec![0.0; k * n];
    for (i, &c) in mask.iter().enumerate().filter(|(_, &c)| (c as usize) < k) {
        p[c as usize * n + i] = 1.0;
    }
    p
}

/// Costs by the ground truth's table for a map whose classes are clusters named by
/// `matching`; an unnamed cluster keeps the contract's 1, as in the demo.
fn class_costs(matching: &Matching, classes: &[String], unknown: Option<f64>) -> Result<CostTable> {
    let mut table = CostTable::default();
    table.set(UNKNOWN_CLASS, unknown)?;
    for (cluster, class) in matching.cluster_to_class.iter().enumerate() {
        let Some(name) = class.and_then(|c| classes.get(c)) else {
            continue;
        };
        let cost = GROUND_TRUTH_COSTS
            .iter()
            .find(|(n, _)| n == name)
            .map(|&(_, c)| c)
            .ok_or_else(|| LadderError::NoCost(name.clone()))?;
        if let Ok(cluster) = u8::try_from(cluster) {
            table.set(cluster, Some(cost))?;
        }
    }
    Ok(table)
}

/// A route's start and goal, world metres.
type RoutePair = ([f64; 2], [f64; 2]);

/// Start/goal pairs: both ends at centres of cells that the learned map and every map in
/// `others` know and the true map has a class for (every class is traversable under the
/// ground-truth costs), at least a quarter of the diagonal of the known cells' bounding box
/// apart so that routes cross real ground; drawn by a ChaCha RNG seeded by the drive's seed.
/// Returns the pairs and the separation used.
fn route_pairs(
    learned: &ClassGrid,
    others: &[&ClassGrid],
    truth: &ClassGrid,
    n: usize,
    seed: u64,
) -> (Vec<RoutePair>, f64) {
    let known =
        |g: &ClassGrid, p: [f64; 2]| g.class_at(p[0], p[1]).is_some_and(|c| c != UNKNOWN_CLASS);
    let geo = *learned.georef();
    let candidates: Vec<[f64; 2]> = learned
        .cells()
        .iter()
        .enumerate()
        .filter(|(_, &c)| c != UNKNOWN_CLASS)
        .map(|(i, _)| {
            geo.cell_centre(GridCell {
                row: i / geo.width,
                col: i % geo.width,
            })
        })
        .filter(|&p| known(truth, p) && others.iter().all(|g| known(g, p)))
        .collect();
    if candidates.len() < 2 {
        return (Vec::new(), 0.0);
    }
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &candidates {
        for d in 0..2 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let min_separation = 0.25 * (hi[0] - lo[0]).hypot(hi[1] - lo[1]);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pairs = Vec::with_capacity(n);
    // Bounded, so a degenerate map ends the search instead of spinning.
    for _ in 0..1000 * n {
        if pairs.len() == n {
            break;
        }
        let a = candidates[rng.random_range(0..candidates.len())];
        let b = candidates[rng.random_range(0..candidates.len())];
        if (a[0] - b[0]).hypot(a[1] - b[1]) >= min_separation {
            pairs.push((a, b));
        }
    }
    (pairs, min_separation)
}

/// A planned route (cell centres) and its scores on the true map.
struct PlannedRoute {
    path: Vec<[f64; 2]>,
    scores: RouteScores,
}

/// Plans every pair on `grid` with `costs` and scores each route on the true map; `None` for a
/// pair the map cannot take (an end off its raster or unknown), which the summary counts as
/// failed.
fn plan_all(
    grid: &ClassGrid,
    costs: &CostTable,
    pairs: &[RoutePair],
    truth: &ClassGrid,
    truth_costs: &CostTable,
) -> Result<Vec<Option<PlannedRoute>>> {
    pairs
        .iter()
        .map(|&(start, goal)| {
            let Ok(route) = plan_route(grid, costs, start, goal, Algorithm::AStar) else {
                return Ok(None);
            };
            let scores = score_route(&route.path, truth, truth_costs)?;
            Ok(Some(PlannedRoute {
                path: route.path,
                scores,
            }))
        })
        .collect()
}

fn scores_of(planned: &[Option<PlannedRoute>]) -> Vec<Option<RouteScores>> {
    planned
        .iter()
        .map(|p| p.as_ref().map(|p| p.scores.clone()))
        .collect()
}

fn summarise(scores: &[Option<RouteScores>], shortest: &[Option<RouteScores>]) -> RouteSummary {
    let ratios: Vec<Option<f64>> = scores
        .iter()
        .map(|s| s.as_ref().and_then(|s| s.ratio))
        .collect();
    let ok: Vec<f64> = ratios.iter().flatten().copied().collect();
    let dearer: Vec<bool> = scores
        .iter()
        .zip(shortest)
        .filter_map(|(a, b)| {
            let (a, b) = (a.as_ref()?.route_cost?, b.as_ref()?.route_cost?);
            Some(a > DEARER_TOLERANCE * b)
        })
        .collect();
    RouteSummary {
        mean_ratio: mean(&ok),
        worst_ratio: ok.iter().copied().max_by(f64::total_cmp),
        dearer_than_shortest: mean(
            &dearer
                .iter()
                .map(|&d| if d { 1.0 } else { 0.0 })
                .collect::<Vec<_>>(),
        ),
        failed: ratios.iter().filter(|r| r.is_none()).count(),
        ratios,
    }
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

fn write_report(config: &LadderConfig, report: &LadderReport) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LadderError::Io { path, source }
    };
    if let Some(parent) = config.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    std::fs::write(&config.out, report.to_markdown(config)).map_err(io(&config.out))
}

/// A metric of a rung, read from its scores; `higher` says which way is better.
struct Metric {
    name: &'static str,
    higher: bool,
    percent: bool,
    get: fn(&RungScores) -> Option<f64>,
}

const CLIP_ACCURACY: Metric = Metric::new("clip accuracy (%)", true, true, |r| {
    r.clips.as_ref().map(|c| c.accuracy)
});
const CLIP_NMI: Metric = Metric::new("clip NMI", true, false, |r| r.clips.as_ref().map(|c| c.nmi));
const MIOU: Metric = Metric::new("held-out mIoU (%)", true, true, |r| {
    r.segmentation.as_ref().map(|s| s.miou)
});
const DUSK_MIOU: Metric = Metric::new("held-out dusk mIoU, no adaptation (%)", true, true, |r| {
    r.dusk_segmentation.as_ref().map(|s| s.miou)
});
const OF_DENSE: Metric = Metric::new("of dense mIoU (%)", true, true, |r| r.of_dense);
const MAP_ACCURACY: Metric = Metric::new("map accuracy (%)", true, true, |r| {
    r.map.as_ref().map(|m| m.accuracy)
});
const MAP_COVERAGE: Metric = Metric::new("map coverage (%)", true, true, |r| {
    r.map.as_ref().map(|m| m.coverage)
});
const ROUTE_MEAN: Metric = Metric::new("route cost / optimum, mean", false, false, |r| {
    r.routes.as_ref().and_then(|x| x.mean_ratio)
});
const ROUTE_WORST: Metric = Metric::new("route cost / optimum, worst", false, false, |r| {
    r.routes.as_ref().and_then(|x| x.worst_ratio)
});
const DEARER: Metric = Metric::new("dearer than shortest > 2 % (%)", false, true, |r| {
    r.routes.as_ref().and_then(|x| x.dearer_than_shortest)
});
const ROUTE_KNOWN_MEAN: Metric = Metric::new(
    "within the mapped area: route cost / optimum, mean",
    false,
    false,
    |r| r.routes_known.as_ref().and_then(|x| x.mean_ratio),
);
const ROUTE_KNOWN_WORST: Metric = Metric::new("within the mapped area: worst", false, false, |r| {
    r.routes_known.as_ref().and_then(|x| x.worst_ratio)
});
const DEARER_KNOWN: Metric = Metric::new(
    "within the mapped area: dearer than shortest > 2 % (%)",
    false,
    true,
    |r| r.routes_known.as_ref().and_then(|x| x.dearer_than_shortest),
);
const METRICS: [&Metric; 13] = [
    &CLIP_ACCURACY,
    &CLIP_NMI,
    &MIOU,
    &OF_DENSE,
    &DUSK_MIOU,
    &MAP_ACCURACY,
    &MAP_COVERAGE,
    &ROUTE_MEAN,
    &ROUTE_WORST,
    &DEARER,
    &ROUTE_KNOWN_MEAN,
    &ROUTE_KNOWN_WORST,
    &DEARER_KNOWN,
];
const RUNGS: [Rung; 8] = [
    Rung::Learned,
    Rung::TrueClipClasses,
    Rung::DenseSupervised,
    Rung::TrueMasks,
    Rung::TrueMasksTruePoses,
    Rung::TrueMasksWary,
    Rung::TrueMap,
    Rung::Shortest,
];

impl Metric {
    const fn new(
        name: &'static str,
        higher: bool,
        percent: bool,
        get: fn(&RungScores) -> Option<f64>,
    ) -> Self {
        Self {
            name,
            higher,
            percent,
            get,
        }
    }

    fn format(&self, v: f64) -> String {
        if self.percent {
            format!("{:.1}", 100.0 * v)
        } else {
            format!("{v:.3}")
        }
    }

    fn better_or_equal(&self, v: f64, bound: f64) -> bool {
        if self.higher {
            v >= bound
        } else {
            v <= bound
        }
    }

    /// The mean over seeds and the worst seed's value.
    fn over_seeds(&self, report: &LadderReport, rung: Rung) -> Option<(f64, f64)> {
        let values: Vec<f64> = report
            .seeds
            .iter()
            .filter_map(|s| s.rung(rung).and_then(self.get))
            .collect();
        let worst = if self.higher {
            values.iter().copied().min_by(f64::total_cmp)
        } else {
            values.iter().copied().max_by(f64::total_cmp)
        };
        Some((mean(&values)?, worst?))
    }

    fn summary_cell(&self, report: &LadderReport, rung: Rung) -> String {
        match self.over_seeds(report, rung) {
            None => "–".into(),
            Some((m, _)) if report.seeds.len() < 2 => self.format(m),
            Some((m, w)) => format!("{} ({})", self.format(m), self.format(w)),
        }
    }
}

/// A target of issue 11: a bound on the mean over seeds of one rung's metric and, for some,
/// a bound on the worst seed's value of a metric.
struct Target {
    what: &'static str,
    rung: Rung,
    mean: (&'static Metric, f64),
    worst: Option<(&'static Metric, f64)>,
}

const TARGETS: [Target; 9] = [
    Target::new(
        "audio clustering accuracy ≥ 95 % (worst seed ≥ 92 %)",
        Rung::Learned,
        (&CLIP_ACCURACY, 0.95),
        Some((&CLIP_ACCURACY, 0.92)),
    ),
    Target::new(
        "audio clustering NMI ≥ 0.88",
        Rung::Learned,
        (&CLIP_NMI, 0.88),
        None,
    ),
    Target::new(
        "segmentation, true clip labels ≥ 95 % of dense",
        Rung::TrueClipClasses,
        (&OF_DENSE, 0.95),
        None,
    ),
    Target::new(
        "segmentation, SE-R labels ≥ 90 % of dense",
        Rung::Learned,
        (&OF_DENSE, 0.90),
        None,
    ),
    Target::new(
        "map accuracy on known cells ≥ 92 %",
        Rung::Learned,
        (&MAP_ACCURACY, 0.92),
        None,
    ),
    Target::new(
        "routes ≤ 1.05 × optimum on average, ≤ 1.10 × worst",
        Rung::Learned,
        (&ROUTE_MEAN, 1.05),
        Some((&ROUTE_WORST, 1.10)),
    ),
    Target::new(
        "never dearer than the shortest route by more than 2 %",
        Rung::Learned,
        (&DEARER, 0.0),
        None,
    ),
    Target::new(
        "within the mapped area: routes ≤ 1.05 × optimum on average, ≤ 1.10 × worst",
        Rung::Learned,
        (&ROUTE_KNOWN_MEAN, 1.05),
        Some((&ROUTE_KNOWN_WORST, 1.10)),
    ),
    Target::new(
        "within the mapped area: never dearer than the shortest by more than 2 %",
        Rung::Learned,
        (&DEARER_KNOWN, 0.0),
        None,
    ),
];

impl Target {
    const fn new(
        what: &'static str,
        rung: Rung,
        mean: (&'static Metric, f64),
        worst: Option<(&'static Metric, f64)>,
    ) -> Self {
        Self {
            what,
            rung,
            mean,
            worst,
        }
    }

    /// Whether the mean (and the worst seed, where bounded) meet the target.
    fn met(&self, report: &LadderReport) -> Option<bool> {
        let (metric, bound) = self.mean;
        let (m, _) = metric.over_seeds(report, self.rung)?;
        let worst_ok = match self.worst {
            None => true,
            Some((metric, bound)) => {
                let (_, w) = metric.over_seeds(report, self.rung)?;
                metric.better_or_equal(w, bound)
            }
        };
        Some(metric.better_or_equal(m, bound) && worst_ok)
    }
}

impl LadderReport {
    /// The Markdown of docs/results/ladder.md.
    pub fn to_markdown(&self, config: &LadderConfig) -> String {
        let mut md = String::new();
        let mut line = |text: &str| {
            md.push_str(text);
            md.push('\n');
        };
        line("# The ladder: where the method loses quality (issue 11)\n");
        line(&format!(
            "Written by `{}` (`src/experiment/ladder.rs`) in {:.1} min on {:?}; {} of {} seeds done{}.\n",
            config.command,
            self.seconds / 60.0,
            config.device,
            self.seeds.len(),
            config.seeds.len(),
            if self.seeds.len() < config.seeds.len() {
                " (partial: the report is written after every seed)"
            } else {
                ""
            }
        ));
        let run: Vec<&str> = self.rungs_run().iter().map(|r| r.label()).collect();
        let skipped: Vec<&str> = RUNGS
            .iter()
            .filter(|r| !self.rungs_run().contains(r))
            .map(|r| r.label())
            .collect();
        line(&format!("Rungs run: {}.", run.join("; ")));
        if !skipped.is_empty() {
            line(&format!(
                "Not run{}: {}.\n",
                if config.maps_only {
                    " (`--maps-only`)"
                } else {
                    ""
                },
                skipped.join("; ")
            ));
        }
        line(&self.configuration(config));
        line("## Summary: mean over seeds (worst seed)\n");
        line(&self.table(|metric, rung| metric.summary_cell(self, rung)));
        line("\n## Map accuracy by fusion: mean over seeds (worst seed)\n");
        line(&self.fusion_table(&self.seeds.iter().collect::<Vec<_>>()));
        if let Some(table) = self.color_constancy_table(&self.seeds.iter().collect::<Vec<_>>()) {
            line("\n## Color constancy: held-out mIoU as served and as recorded, mean over seeds (worst seed)\n");
            line(&table);
        }
        if config.maps_only {
            line("\nThe targets of issue 11 are on the learned rung, which a maps-only run does not run.");
            for s in &self.seeds {
                line(&self.seed_section(s));
            }
            return md;
        }
        line("\n## Against the targets of issue 11 (mean over the seeds run)\n");
        line("| target | rung | measured | met |");
        line("| --- | --- | --- | --- |");
        for t in &TARGETS {
            let met = match t.met(self) {
                Some(true) => "yes",
                Some(false) => "no",
                None => "–",
            };
            line(&format!(
                "| {} | {} | {} | {met} |",
                t.what,
                t.rung.label(),
                t.mean.0.summary_cell(self, t.rung)
            ));
        }
        for s in &self.seeds {
            line(&self.seed_section(s));
        }
        md
    }

    fn configuration(&self, config: &LadderConfig) -> String {
        let e = &config.embedding;
        let t = &config.segmentation;
        let defaults = TripletParams::default();
        let mut out = String::from("## Configuration\n\n");
        let mut item = |text: String| {
            out.push_str("- ");
            out.push_str(&text);
            out.push('\n');
        };
        let Some(held_out) = &self.held_out else {
            item(format!(
                "Drives: day, {} min, seeds {:?}, {}; the simulator draws the world and the \
                 drive from one seed, so every seed is its own world. Maps only (`--maps-only`): no \
                 training and no held-out drives; the rungs run are {}.",
                config.minutes,
                config.seeds,
                campus_words(config.campus),
                self.rungs_run()
                    .iter()
                    .map(|r| format!("\"{}\"", r.label()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
            item(self.map_item(config));
            item(self.routes_item(config));
            item(format!("Exact parameters: map `{:?}`.", config.map));
            return out;
        };
        item(format!(
            "Drives: day, {} min, training seeds {:?}, {}; the simulator draws the world and \
             the drive from one seed, so every seed is its own world, and none of these was used \
             while tuning. Held-out day drive `{}` (seed {}, never trained on): the masks are \
             scored there{}. Maps and routes: the training drive's own world.",
            config.minutes,
            config.seeds,
            campus_words(config.campus),
            held_out,
            config.held_out_seed,
            self.held_out_dusk
                .as_ref()
                .map_or(String::new(), |d| format!(
                    ", and on `{d}`, the same world and path at dusk, by the day model with no \
                 adaptation"
                ))
        ));
        item(format!(
            "Audio (as `train_audio` with empty params): SE-R, {} epochs, β = {}, margin {}, \
             batch {}, net input {:?}, channels {:?}, embedding {}; triplets {:?}, one per clip \
             with a patch per epoch{}, positives at least {} s from their anchors; K = {}. \
             Clusters: {}.",
            e.train.epochs,
            e.train.beta,
            e.train.margin,
            e.train.batch_size,
            e.net.input,
            e.net.channels,
            e.net.embedding_dim,
            defaults.mechanism,
            if defaults.redraw_each_epoch {
                ", redrawn every epoch"
            } else {
                ", one fixed set"
            },
            defaults.positive_min_gap_s,
            config.k,
            clustering_words(config.clustering)
        ));
        item(format!(
            "Segmentation (as `train_segmentation` with empty params, weak samples as it forms \
             them: kept frames with a labelled path cell, the learned rung's path labelled by \
             each cluster's {} most confident clips): EfficientNet-Lite0 + skip decoder, \
             {} epochs, batch {}, Adam lr {}, frozen encoder blocks {}, crops {}. The \
             dense-supervised row: the same net and schedule on every kept frame's dense mask. \
             Held-out masks: one kept frame in {}, clusters matched to classes by the Hungarian \
             algorithm on the held-out pixels (identity for dense supervision).",
            config.label_share,
            t.epochs,
            t.batch_size,
            t.lr,
            t.frozen_blocks,
            t.augment
                .crop_side
                .map_or("none (whole frames)".to_string(), |c| format!("{c} × {c}")),
            config.eval_stride
        ));
        item(self.map_item(config));
        item(
            "Naming: the learned map's clusters get class names by the Hungarian matching of \
             the training drive's clips (`evaluate`), standing in for the person who names \
             clusters."
                .to_string(),
        );
        item(self.routes_item(config));
        item(format!(
            "Exact parameters: embedding `{:?}`; segmentation `{:?}`; map `{:?}`.",
            config.embedding, config.segmentation, config.map
        ));
        out
    }

    fn map_item(&self, config: &LadderConfig) -> String {
        format!(
            "Map (as `build_map` with empty params): every kept frame of the training drive, \
             {} m cells, {} fusion, by the bundle's (SLAM-noisy) poses; the true-masks rung \
             fuses the simulator's dense masks of the same frames by the same poses, rung 3b by \
             the simulator's true poses (`gt/poses_true.tum`). Accuracy on the map's known \
             cells; coverage: their area over the true map's.",
            config.map.resolution_m,
            config.map.fusion.as_str()
        )
    }

    fn routes_item(&self, config: &LadderConfig) -> String {
        let (maps, reference) = match config.maps_only {
            true => ("the true-masks map and the true map", "the true-masks map"),
            false => (
                "the learned, true-clip and true-masks maps and the true map",
                "the learned map",
            ),
        };
        format!(
            "Routes: {} start/goal pairs per seed, drawn by a ChaCha RNG seeded by the drive's \
             seed among the centres of cells known to {maps}, at least a quarter of the known \
             area's diagonal apart; A* on each rung's map with the demo's ground-truth costs \
             ({}), unknown cells {} (the contract's default, as in the demo); each route's cost \
             on the true map over the true optimum (`evaluate::metrics::score_route`). The \
             reference map is {reference}: \"within the mapped area\" keeps every map's routes \
             to the cells both it and {reference} know (unknown cells impassable) and scores \
             them on the truth restricted to the cells {reference} knows, and the shortest \
             route is planned on {reference} with every cell 1. Rung 3c plans on the \
             true-masks map with each cell at the costliest class within {WARY_RADIUS_CELLS} \
             cell(s). \"Dearer\": true cost above {} × the shortest route's.",
            config.route_pairs,
            GROUND_TRUTH_COSTS
                .iter()
                .map(|(n, c)| format!("{n} {c}"))
                .collect::<Vec<_>>()
                .join(", "),
            config.unknown_cost,
            DEARER_TOLERANCE
        )
    }

    /// The rungs some seed has scores for, in the ladder's order.
    fn rungs_run(&self) -> Vec<Rung> {
        RUNGS
            .into_iter()
            .filter(|&r| self.seeds.iter().any(|s| s.rung(r).is_some()))
            .collect()
    }

    /// A table with a row per rung and a column per metric.
    fn table(&self, cell: impl Fn(&Metric, Rung) -> String) -> String {
        let mut out = String::from("| rung |");
        for m in METRICS {
            out.push_str(&format!(" {} |", m.name));
        }
        out.push_str("\n| --- |");
        out.push_str(&" --- |".repeat(METRICS.len()));
        for rung in self.rungs_run() {
            out.push_str(&format!("\n| {} |", rung.label()));
            for m in METRICS {
                out.push_str(&format!(" {} |", cell(m, rung)));
            }
        }
        out
    }

    /// Map accuracy (%) per rung with masks and per [`MAP_VARIANTS`] fusion: the mean over
    /// `seeds`, the worst seed in brackets when there are several.
    /// A confusion matrix as row shares: one row per true class, one column per predicted
    /// class and one for unmatched clusters.
    fn confusion_table(&self, seg: &SegmentationScores) -> String {
        let mut out = String::from("| truth \\ predicted |");
        for c in &self.classes {
            out.push_str(&format!(" {c} |"));
        }
        out.push_str(" unmatched |\n| --- |");
        out.push_str(&" --- |".repeat(self.classes.len() + 1));
        for (t, class) in self.classes.iter().enumerate() {
            out.push_str(&format!("\n| {class} |"));
            match seg.confusion_row_shares(t) {
                Some(shares) => {
                    for share in shares {
                        out.push_str(&format!(" {:.1} |", 100.0 * share));
                    }
                }
                None => out.push_str(&" – |".repeat(self.classes.len() + 1)),
            }
        }
        out
    }

    /// A maps-only seed: the drive, the rungs run, the routes and the time per stage.
    fn maps_seed_section(&self, s: &SeedResult) -> String {
        let mut out = format!(
            "\n## Seed {} (`{}`)\n\nMaps only; {} route pairs at least {:.1} m apart.\n\n",
            s.seed, s.drive, s.pairs, s.min_separation_m
        );
        out.push_str(&self.table(|metric, rung| {
            s.rung(rung)
                .and_then(metric.get)
                .map_or("–".into(), |v| metric.format(v))
        }));
        out.push_str(&self.route_details(s));
        out.push_str("\n\nMap accuracy by fusion (%):\n\n");
        out.push_str(&self.fusion_table(&[s]));
        out.push_str(&stage_table(&s.stages));
        out
    }

    /// Each pair's route cost / optimum within the mapped area per rung, the pairs that
    /// failed, and the pictures of the worst routes.
    fn route_details(&self, s: &SeedResult) -> String {
        let rungs: Vec<&RungScores> = s
            .rungs
            .iter()
            .filter(|r| r.routes_known.is_some())
            .collect();
        let mut out = String::from(
            "\n\nWithin the mapped area, route cost / optimum per pair (start and goal in world \
             metres; – where the rung planned no route or it left the mapped area):\n\n| pair | start | goal |",
        );
        for r in &rungs {
            out.push_str(&format!(" {} |", r.rung.label()));
        }
        out.push_str("\n| --- | --- | --- |");
        out.push_str(&" --- |".repeat(rungs.len()));
        for (i, (a, b)) in s.route_ends.iter().enumerate() {
            out.push_str(&format!(
                "\n| {i} | ({:.2}, {:.2}) | ({:.2}, {:.2}) |",
                a[0], a[1], b[0], b[1]
            ));
            for r in &rungs {
                let ratio = r.routes_known.as_ref().and_then(|k| *k.ratios.get(i)?);
                out.push_str(&ratio.map_or(" – |".into(), |v| format!(" {v:.3} |")));
            }
        }
        let pictures: Vec<String> = rungs
            .iter()
            .filter_map(|r| {
                let path = r.worst_known_picture.as_ref()?;
                let audit = r
                    .worst_known_audit
                    .map_or(String::new(), |(route, optimum)| {
                        format!(
                            "; route: {}; optimum: {}",
                            route.describe(),
                            optimum.describe()
                        )
                    });
                Some(format!("- {}: `{}`{audit}", r.rung.label(), path.display()))
            })
            .collect();
        if !pictures.is_empty() {
            out.push_str(&format!(
                "\n\nThe worst route within the mapped area of each rung ({}):\n\n{}",
                route_picture::legend(),
                pictures.join("\n")
            ));
        }
        out
    }

    fn fusion_table(&self, seeds: &[&SeedResult]) -> String {
        let mut out = String::from("| rung |");
        for (fusion, half) in MAP_VARIANTS {
            let weighting = half.map_or("equal votes".to_string(), |h| format!("range {h} m"));
            out.push_str(&format!(" {}, {weighting} |", fusion.as_str()));
        }
        out.push_str("\n| --- |");
        out.push_str(&" --- |".repeat(MAP_VARIANTS.len()));
        for rung in RUNGS {
            let per_seed: Vec<&[MapScores]> = seeds
                .iter()
                .filter_map(|s| s.rung(rung))
                .map(|r| r.map_by_fusion.as_slice())
                .filter(|v| v.len() == MAP_VARIANTS.len())
                .collect();
            if per_seed.is_empty() {
                continue;
            }
            out.push_str(&format!("\n| {} |", rung.label()));
            for v in 0..MAP_VARIANTS.len() {
                let values: Vec<f64> = per_seed.iter().map(|m| 100.0 * m[v].accuracy).collect();
                out.push_str(&mean_worst_cell(&values));
            }
        }
        out
    }

    /// Held-out mIoU (%) per rung whose model has color constancy: as served (frames scaled
    /// per drive) and as recorded, by day and at dusk; `None` when no rung has it.
    fn color_constancy_table(&self, seeds: &[&SeedResult]) -> Option<String> {
        type Pick = fn(&RungScores) -> Option<f64>;
        const COLUMNS: [(&str, Pick); 4] = [
            ("day, as served", |r| {
                r.segmentation.as_ref().map(|x| x.miou)
            }),
            ("day, as recorded", |r| {
                r.as_recorded.as_ref().map(|x| x.day.miou)
            }),
            ("dusk, as served", |r| {
                r.dusk_segmentation.as_ref().map(|x| x.miou)
            }),
            ("dusk, as recorded", |r| {
                r.as_recorded.as_ref()?.dusk.as_ref().map(|x| x.miou)
            }),
        ];
        let mut out = String::from("| rung |");
        for (name, _) in COLUMNS {
            out.push_str(&format!(" {name} |"));
        }
        out.push_str("\n| --- |");
        out.push_str(&" --- |".repeat(COLUMNS.len()));
        let mut any = false;
        for rung in RUNGS {
            let per_seed: Vec<&RungScores> = seeds
                .iter()
                .filter_map(|s| s.rung(rung))
                .filter(|r| r.as_recorded.is_some())
                .collect();
            if per_seed.is_empty() {
                continue;
            }
            any = true;
            out.push_str(&format!("\n| {} |", rung.label()));
            for (_, pick) in COLUMNS {
                let values: Vec<f64> = per_seed
                    .iter()
                    .filter_map(|r| pick(r))
                    .map(|v| 100.0 * v)
                    .collect();
                out.push_str(&mean_worst_cell(&values));
            }
        }
        any.then_some(out)
    }

    fn seed_section(&self, s: &SeedResult) -> String {
        if s.rung(Rung::Learned).is_none() {
            return self.maps_seed_section(s);
        }
        let mut out = format!(
            "\n## Seed {} (`{}`)\n\n{} clips, {} triplets per epoch, {} weakly labelled frames; \
             clusters named {}; {} route pairs at least {:.1} m apart.\n\n",
            s.seed,
            s.drive,
            s.clips,
            s.triplets_per_epoch,
            s.weak_frames,
            s.cluster_names
                .iter()
                .enumerate()
                .map(|(i, n)| format!("{i} = {}", n.as_deref().unwrap_or("–")))
                .collect::<Vec<_>>()
                .join(", "),
            s.pairs,
            s.min_separation_m
        );
        out.push_str(&self.table(|metric, rung| {
            s.rung(rung)
                .and_then(metric.get)
                .map_or("–".into(), |v| metric.format(v))
        }));
        let failed: Vec<String> = s
            .rungs
            .iter()
            .filter_map(|r| {
                let f = r.routes.as_ref()?.failed;
                (f > 0).then(|| format!("{}: {f}", r.rung.label()))
            })
            .collect();
        if !failed.is_empty() {
            out.push_str(&format!(
                "\n\nPairs with no scored route (left out of the route figures): {}.",
                failed.join("; ")
            ));
        }
        out.push_str(&self.route_details(s));
        out.push_str("\n\nMap accuracy by fusion (%):\n\n");
        out.push_str(&self.fusion_table(&[s]));
        if let Some(table) = self.color_constancy_table(&[s]) {
            out.push_str("\n\nColor constancy, held-out mIoU (%):\n\n");
            out.push_str(&table);
        }
        out.push_str("\n\nHeld-out IoU per class (%):\n\n| rung |");
        for c in &self.classes {
            out.push_str(&format!(" {c} |"));
        }
        out.push_str("\n| --- |");
        out.push_str(&" --- |".repeat(self.classes.len()));
        let scored = s.rungs.iter().flat_map(|r| {
            [
                r.segmentation
                    .as_ref()
                    .map(|seg| (r.rung.label().to_string(), seg)),
                r.dusk_segmentation
                    .as_ref()
                    .map(|seg| (format!("{}, dusk", r.rung.label()), seg)),
            ]
            .into_iter()
            .flatten()
        });
        for (label, seg) in scored {
            out.push_str(&format!("\n| {label} |"));
            for iou in &seg.per_class_iou {
                out.push_str(&format!(
                    " {} |",
                    iou.map_or("–".into(), |v| format!("{:.1}", 100.0 * v))
                ));
            }
        }
        for r in &s.rungs {
            if let Some(seg) = &r.segmentation {
                out.push_str(&format!(
                    "\n\nHeld-out day confusion, {} (% of each true class's pixels; rows: truth, columns: predicted):\n\n",
                    r.rung.label()
                ));
                out.push_str(&self.confusion_table(seg));
            }
        }
        out.push_str(&stage_table(&s.stages));
        out
    }
}

/// Wall time per stage, as a Markdown table after a heading line.
fn stage_table(stages: &[(String, f64)]) -> String {
    let mut out = String::from("\n\nWall time per stage:\n\n| stage | seconds |\n| --- | --- |");
    for (stage, seconds) in stages {
        out.push_str(&format!("\n| {stage} | {seconds:.0} |"));
    }
    let total: f64 = stages.iter().map(|(_, t)| t).sum();
    out.push_str(&format!("\n| total | {total:.0} |\n"));
    out
}

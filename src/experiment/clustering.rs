//! The clustering experiment (paper Table I and its ablations) on simulated drives: SE-R, SE
//! and the unsupervised baselines — k-means on the patch image features, a plain CNN
//! autoencoder, DEC, IDEC and DCEC on the same encoder — each clustered by the same k-means
//! into the drive's K classes and scored against the simulator's clip classes (Hungarian
//! accuracy and NMI). Then, on the first seed's drive: the triplet-mechanism ablation, accuracy
//! against the number of triplets and against added white noise, for SE and SE-R.
//!
//! Scoring covers the clips the ground truth gives a class that also have a spectrogram and a
//! terrain patch (so every method is scored on the same clips). Each drive's SE-R and DEC
//! clusters are written as `assignments/se-r.json` and `assignments/dec.json`; held-out
//! drives get the clusters of the first seed's models (embedding, then nearest k-means
//! centroid).

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp1};
use tch::Device;

use super::drives::{
    prepare_drive, write_assignments, ClipAssignment, DriveSpec, ExperimentError, PreparedDrive,
};
use crate::audio::Spectrogram;
use crate::clustering::k_choice::{self, choose_k, KChoice, KCriterion, K_RANGE};
use crate::clustering::look::{MERGE_BY_LOOK, MIN_MERGE_MIXING};
use crate::clustering::{
    cluster_terrains, cluster_terrains_by_look, fit_kmeans, most_confident, ClusteringError,
    KMeansFit, KMeansParams, MixtureParams, SpectralParams, TerrainClustering, TerrainFit,
    TerrainModel, AUDIO_KMEANS_RUNS, LABEL_SHARE,
};
use crate::embedding::triplets::{
    correct_share, unit_rows, ClipTime, PositiveGap, TripletError, TripletFormer, TripletMechanism,
    TripletParams,
};
use crate::embedding::{
    fine_tune, train, DeepClusteringConfig, DeepClusteringMethod, EmbeddingConfig, EmbeddingError,
    EpochTriplets, NetConfig, NoProgress, Reconstruct, SpectrumAugment, TrainConfig,
    TrainedEmbedding, Triplet,
};
use crate::evaluate::metrics::{score_clustering, MetricError};
use crate::preprocess::{PreprocessError, PreprocessParams};
use crate::simulate::gt::{GroundTruth, GtError};

#[derive(Debug, thiserror::Error)]
pub enum ClusteringExperimentError {
    #[error(transparent)]
    Drive(#[from] ExperimentError),
    #[error("embedding: {0}")]
    Embedding(#[from] EmbeddingError),
    #[error("k-means: {0}")]
    Clustering(#[from] ClusteringError),
    #[error("triplets: {0}")]
    Triplets(#[from] TripletError),
    #[error("scoring: {0}")]
    Metric(#[from] MetricError),
    #[error("ground truth: {0}")]
    Gt(#[from] GtError),
    #[error("preprocessing artifacts: {0}")]
    Preprocess(#[from] PreprocessError),
    #[error("{}: no clip has a spectrogram, a patch and a ground-truth class", path.display())]
    NothingToScore { path: PathBuf },
    #[error("parameter {field}: {message}")]
    Param {
        field: &'static str,
        message: String,
    },
}

type Result<T> = std::result::Result<T, ClusteringExperimentError>;

/// What to run. [`ClusteringExperiment::full`] is the issue's configuration,
/// [`ClusteringExperiment::quick`] a smoke test.
#[derive(Debug, Clone)]
pub struct ClusteringExperiment {
    pub work_dir: PathBuf,
    pub minutes: f64,
    /// Seeds of the world, the drive and the training (one drive per seed).
    pub seeds: Vec<u64>,
    pub epochs: usize,
    pub net: NetConfig,
    /// Triplets per epoch, per scored clip.
    pub triplets_per_clip: f64,
    /// The number of terrain classes.
    pub k: usize,
    /// Fine-tuning iterations at most for DEC, IDEC and DCEC.
    pub dec_iterations: usize,
    /// Run the baselines and SE (false: image k-means and SE-R only, for timing runs).
    pub baselines: bool,
    /// Fresh triplets every epoch, as the `train_audio` job does by default; `false` trains
    /// on one fixed set (the earlier behaviour).
    pub redraw_triplets: bool,
    /// With `baselines`: also the AE, DEC, IDEC and DCEC (else image k-means, SE and SE-R).
    pub deep_baselines: bool,
    /// With `baselines`: the triplet-count and noise sweeps.
    pub sweeps: bool,
    /// Margin α of the triplet loss.
    pub margin: f64,
    /// Seconds a nearest-neighbour positive lies at least from its anchor.
    pub positive_min_gap_s: f64,
    /// Speed difference (m/s) a nearest-neighbour positive has at least from its anchor.
    pub positive_min_speed_diff_m_s: f64,
    /// L2-normalise the patch features before forming triplets.
    pub normalize_visual: bool,
    /// How Table I's SE and SE-R triplets are formed (the pipeline's by default).
    pub mechanism: TripletMechanism,
    /// Random frequency scale and gain of the training views (the pipeline's by default).
    pub spectrum_augment: SpectrumAugment,
    /// Which triplet members SE-R reconstructs (the pipeline's by default).
    pub reconstruct: Reconstruct,
    /// Cluster the audio embeddings by the Gaussian mixture instead of the pipeline's k-means.
    pub mixture_audio: bool,
    /// Run the triplet-mechanism ablation.
    pub ablation: bool,
    /// Triplet counts of the sweep, as fractions of the default count.
    pub triplet_fractions: Vec<f64>,
    /// Added white-noise SNRs of the noise sweep, dB.
    pub snr_db: Vec<f64>,
    /// Shares of correct triplets of the "ratio of correct triplets" sweep (triplets from the
    /// ground truth, SE-R only); empty skips it.
    pub correct_ratios: Vec<f64>,
    /// Held-out drives labelled by the first seed's SE-R and DEC.
    pub label_drives: Vec<DriveSpec>,
    /// The campus of the training drives (`simulate::campus`; 0 is home).
    pub campus: u64,
    /// Terrain classes in their worlds (`SimParams::terrains`).
    pub terrains: usize,
    pub preprocess: PreprocessParams,
    pub device: Device,
}

impl ClusteringExperiment {
    pub fn full(work_dir: PathBuf) -> Self {
        Self {
            work_dir,
            minutes: 15.0,
            seeds: vec![101, 102, 103],
            epochs: 100,
            net: NetConfig::default(),
            triplets_per_clip: 1.0,
            k: 5,
            dec_iterations: 2000,
            baselines: true,
            redraw_triplets: true,
            deep_baselines: true,
            sweeps: true,
            margin: TrainConfig::default().margin,
            positive_min_gap_s: TripletParams::default().positive_min_gap_s,
            positive_min_speed_diff_m_s: TripletParams::default().positive_min_speed_diff_m_s,
            normalize_visual: TripletParams::default().normalize_visual,
            mechanism: TripletParams::default().mechanism,
            spectrum_augment: TrainConfig::default().augment,
            reconstruct: TrainConfig::default().reconstruct,
            mixture_audio: false,
            ablation: true,
            triplet_fractions: vec![0.1, 0.25, 0.5, 1.0],
            snr_db: vec![10.0, 0.0, -10.0],
            correct_ratios: Vec::new(),
            label_drives: Vec::new(),
            campus: 0,
            terrains: 5,
            preprocess: PreprocessParams::default(),
            device: Device::Cpu,
        }
    }

    /// Tiny drives and nets for a smoke test (a minute or two on this machine).
    pub fn quick(work_dir: PathBuf) -> Self {
        Self {
            minutes: 1.0,
            seeds: vec![101],
            epochs: 4,
            net: NetConfig {
                input: crate::embedding::InputFeatures::Mel { bands: 16 },
                channels: vec![4, 8, 16],
                embedding_dim: 16,
                ..NetConfig::default()
            },
            dec_iterations: 20,
            triplet_fractions: vec![0.5, 1.0],
            snr_db: vec![0.0],
            ..Self::full(work_dir)
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |field, message: &str| {
            Err(ClusteringExperimentError::Param {
                field,
                message: message.into(),
            })
        };
        if self.seeds.is_empty() {
            return bad("seeds", "list at least one seed");
        }
        if self.triplets_per_clip.is_nan() || self.triplets_per_clip <= 0.0 {
            return bad("triplets_per_clip", "must be positive");
        }
        if self
            .triplet_fractions
            .iter()
            .any(|f| f.is_nan() || *f <= 0.0)
        {
            return bad("triplet_fractions", "must be positive");
        }
        if self.k < 2 {
            return bad("k", "must be at least 2");
        }
        if self
            .correct_ratios
            .iter()
            .any(|r| !(r.is_finite() && (0.0..=1.0).contains(r)))
        {
            return bad("correct_ratios", "must be shares in [0, 1]");
        }
        Ok(())
    }

    fn train_config(&self, beta: f64, seed: u64) -> EmbeddingConfig {
        EmbeddingConfig {
            // The autoencoder baselines (β = 0) keep their unnormalised embedding, as the
            // methods they reproduce define it.
            net: NetConfig {
                l2_normalize: self.net.l2_normalize && beta > 0.0,
                ..self.net.clone()
            },
            train: TrainConfig {
                epochs: self.epochs,
                beta,
                margin: self.margin,
                seed,
                // The autoencoder baselines train as the methods they reproduce define them.
                augment: if beta > 0.0 {
                    self.spectrum_augment.clone()
                } else {
                    SpectrumAugment::none()
                },
                reconstruct: self.reconstruct,
                ..TrainConfig::default()
            },
        }
    }

    fn kmeans(&self, seed: u64) -> KMeansParams {
        KMeansParams {
            k: self.k,
            seed,
            ..KMeansParams::default()
        }
    }

    /// How every method's audio embedding is clustered: as the `cluster` job does by default
    /// (k-means with more restarts than the visual side's), or by the Gaussian mixture.
    fn audio_clustering(&self, seed: u64) -> TerrainClustering {
        if self.mixture_audio {
            TerrainClustering::GaussianMixture(MixtureParams {
                k: self.k,
                seed,
                ..MixtureParams::default()
            })
        } else {
            TerrainClustering::KMeans(KMeansParams {
                n_runs: AUDIO_KMEANS_RUNS,
                ..self.kmeans(seed)
            })
        }
    }
}

/// One drive's clips as the methods see them, indexed by spectrogram slot.
pub struct DriveData {
    pub drive: PreparedDrive,
    pub spectrograms: Vec<Spectrogram>,
    /// Clip index of each slot.
    pub clip_index: Vec<usize>,
    /// Patch features of each slot that has one.
    pub visual: Vec<Option<Vec<f32>>>,
    /// Ground-truth class of each slot.
    pub truth: Vec<Option<usize>>,
    /// Every clip of the drive (kept or not), for the assignments files.
    pub all_clips: Vec<usize>,
    /// The robot's ground speed over each slot's clip, m/s.
    pub speed_m_s: Vec<Option<f64>>,
    /// When each slot's clip was heard.
    pub times: Vec<ClipTime>,
}

impl DriveData {
    pub fn load(drive: PreparedDrive) -> Result<Self> {
        let artifacts = drive.artifacts()?;
        let spectrograms = artifacts.spectrograms()?;
        let mut clip_index = vec![usize::MAX; spectrograms.len()];
        let mut speed_m_s = vec![None; spectrograms.len()];
        let mut times = vec![
            ClipTime {
                recording: 0,
                t_mid_s: f64::NAN,
                speed_m_s: None,
            };
            spectrograms.len()
        ];
        for clip in &artifacts.clips {
            if let Some(slot) = clip.spectrogram.filter(|&s| s < spectrograms.len()) {
                clip_index[slot] = clip.index;
                speed_m_s[slot] = clip.speed_m_s;
                times[slot].t_mid_s = 0.5 * (clip.t_start + clip.t_end);
                times[slot].speed_m_s = clip.speed_m_s;
            }
        }
        let features = drive.patch_features()?;
        let mut by_clip = std::collections::HashMap::new();
        for (clip, row) in features.clips.iter().zip(features.rows) {
            by_clip.insert(*clip, row);
        }
        let gt = GroundTruth::load(&drive.gt_dir())?;
        let classes: std::collections::HashMap<usize, usize> = gt
            .clips
            .iter()
            .map(|c| (c.clip_index, c.class as usize))
            .collect();
        let visual = clip_index.iter().map(|c| by_clip.remove(c)).collect();
        let truth = clip_index.iter().map(|c| classes.get(c).copied()).collect();
        Ok(Self {
            all_clips: artifacts.clips.iter().map(|c| c.index).collect(),
            drive,
            spectrograms,
            clip_index,
            visual,
            truth,
            speed_m_s,
            times,
        })
    }

    /// The pipeline's separation of positives from their anchors: `min_gap_s` apart in time,
    /// `min_speed_diff_m_s` in speed.
    pub fn positive_gap(&self, min_gap_s: f64, min_speed_diff_m_s: f64) -> PositiveGap {
        PositiveGap {
            times: self.times.clone(),
            min_gap_s,
            min_speed_diff_m_s,
        }
    }

    /// Slots every method is scored on: with a class and a patch.
    pub fn scored(&self) -> Vec<usize> {
        (0..self.spectrograms.len())
            .filter(|&s| self.truth[s].is_some() && self.visual[s].is_some())
            .collect()
    }

    /// Visual features of the scored slots only, so triplets are drawn among them; unit
    /// length when `normalize`.
    fn triplet_points(&self, normalize: bool) -> Vec<Option<Vec<f32>>> {
        let points: Vec<Option<Vec<f32>>> = (0..self.spectrograms.len())
            .map(|s| self.truth[s].and(self.visual[s].clone()))
            .collect();
        if normalize {
            unit_rows(&points)
        } else {
            points
        }
    }

    /// Class of each slot (0 where unknown: such slots are never drawn into triplets).
    fn labels(&self) -> Vec<usize> {
        self.truth.iter().map(|t| t.unwrap_or(0)).collect()
    }

    fn score(&self, assignments: &[usize], k: usize) -> Result<Score> {
        self.score_slots(assignments, &self.scored(), k)
    }

    /// The score of the clips that would label the path (see [`MethodRun::labelling`]).
    fn labelling_score(
        &self,
        model: &TerrainModel,
        embeddings: &[Vec<f32>],
        k: usize,
    ) -> Result<Score> {
        let assigned = model.assign_with_confidence(embeddings)?;
        let confident = most_confident(&assigned, k, LABEL_SHARE);
        let clusters: Vec<usize> = assigned.iter().map(|a| a.cluster).collect();
        let kept: Vec<usize> = self
            .scored()
            .into_iter()
            .filter(|&s| confident[s])
            .collect();
        self.score_slots(&clusters, &kept, k)
    }

    fn score_slots(&self, assignments: &[usize], scored: &[usize], k: usize) -> Result<Score> {
        if scored.is_empty() {
            return Err(ClusteringExperimentError::NothingToScore {
                path: self.drive.dir.clone(),
            });
        }
        let predicted: Vec<usize> = scored.iter().map(|&s| assignments[s]).collect();
        let truth: Vec<usize> = scored.iter().filter_map(|&s| self.truth[s]).collect();
        let scores = score_clustering(&predicted, &truth, k)?;
        Ok(Score {
            accuracy: scores.accuracy,
            nmi: scores.nmi,
        })
    }

    /// The spectrograms with white noise added at `snr_db` (see [`add_white_noise`]).
    fn noisy(&self, snr_db: f64, seed: u64) -> Vec<Spectrogram> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.spectrograms
            .iter()
            .map(|s| add_white_noise(s, snr_db, &mut rng))
            .collect()
    }

    fn write(&self, method: &str, clusters: &[usize]) -> Result<PathBuf> {
        let mut per_clip = std::collections::HashMap::new();
        for (slot, &cluster) in clusters.iter().enumerate() {
            per_clip.insert(self.clip_index[slot], cluster);
        }
        let assignments: Vec<ClipAssignment> = self
            .all_clips
            .iter()
            .map(|&clip_index| ClipAssignment {
                clip_index,
                cluster: per_clip.get(&clip_index).copied(),
            })
            .collect();
        Ok(write_assignments(&self.drive, method, &assignments)?)
    }

    /// Writes each slot's embedding with its clip, class and speed (for plots and analysis)
    /// next to the assignments, as `METHOD-embeddings.json`.
    fn write_embeddings(&self, method: &str, embeddings: &[Vec<f32>]) -> Result<PathBuf> {
        #[derive(serde::Serialize)]
        struct Row<'a> {
            clip_index: usize,
            class: Option<usize>,
            speed_m_s: Option<f64>,
            embedding: &'a [f32],
        }
        let rows: Vec<Row> = embeddings
            .iter()
            .enumerate()
            .map(|(slot, e)| Row {
                clip_index: self.clip_index[slot],
                class: self.truth[slot],
                speed_m_s: self.speed_m_s[slot],
                embedding: e,
            })
            .collect();
        let path = self.drive.assignments_path(&format!("{method}-embeddings"));
        let text = serde_json::to_vec(&rows).map_err(|e| ExperimentError::Data {
            path: path.clone(),
            message: e.to_string(),
        })?;
        std::fs::write(&path, text).map_err(|e| ExperimentError::Io {
            path: path.clone(),
            source: e,
        })?;
        Ok(path)
    }
}

/// Adds white noise to a stored log-power spectrogram at `snr_db` below the clip's mean
/// power: each bin gains noise power drawn from an exponential distribution (the periodogram
/// of white Gaussian noise) with the mean that gives the SNR. Signal and noise add in power,
/// which is their expectation (the cross term averages out).
pub fn add_white_noise(stored: &Spectrogram, snr_db: f64, rng: &mut ChaCha8Rng) -> Spectrogram {
    let power: Vec<f64> = stored.data.iter().map(|&x| (x as f64).exp()).collect();
    let mean = power.iter().sum::<f64>() / power.len().max(1) as f64;
    let noise = mean * 10f64.powf(-snr_db / 10.0);
    let data = power
        .iter()
        .map(|&p| {
            let n: f64 = Exp1.sample(rng);
            ((p + noise * n).max(1e-30)).ln() as f32
        })
        .collect();
    Spectrogram {
        data,
        ..stored.clone()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Score {
    pub accuracy: f64,
    pub nmi: f64,
}

/// One method on one drive.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodRun {
    pub method: &'static str,
    pub seed: u64,
    /// k-means on the method's embedding.
    pub score: Score,
    /// DEC, IDEC, DCEC: their own hard assignment (argmax of Q).
    pub own_head: Option<Score>,
    /// SE and SE-R: the clips that would label the path, each cluster's [`LABEL_SHARE`] most
    /// confident (`most_confident`), scored alone: what segmentation learns from.
    pub labelling: Option<Score>,
    /// Training (pretraining + fine-tuning) wall time, seconds.
    pub train_s: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct AblationRow {
    pub mechanism: TripletMechanism,
    pub correct_share: f64,
    pub score: Score,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    /// Number of triplets, or the added SNR in dB.
    pub x: f64,
    pub se: Score,
    pub se_r: Score,
}

/// Everything the experiment measured.
#[derive(Debug, Clone, Default)]
pub struct ClusteringReport {
    pub runs: Vec<MethodRun>,
    pub ablation: Vec<AblationRow>,
    pub triplet_sweep: Vec<SweepRow>,
    pub noise_sweep: Vec<SweepRow>,
    /// SE-R on ground-truth triplets of which a given share is correct.
    pub correct_ratio_sweep: Vec<(f64, Score)>,
    /// Scored clips per seed's drive, and the majority class's share (the accuracy of
    /// putting every clip in one cluster).
    pub drives: Vec<(u64, usize, f64)>,
    pub assignments_written: Vec<PathBuf>,
    pub triplets_per_epoch: Vec<usize>,
    /// K chosen from each seed's SE-R embeddings by each criterion, beside the drive's true
    /// number of terrains.
    pub k_choices: Vec<KChoiceRow>,
}

/// Automatic K on one drive (issue 17).
#[derive(Debug, Clone, PartialEq)]
pub struct KChoiceRow {
    pub seed: u64,
    /// Classes among the drive's scored clips.
    pub true_k: usize,
    pub choices: Vec<KChoice>,
}

const IMAGE_KMEANS: &str = "image k-means";
const SE_R_KMEANS_AT_K: &str = "SE-R, k-means at K (no merging by look)";
const SE_R_MERGED_BY_LOOK: &str = "SE-R, k-means beyond K merged by look";
const SE_R_KMEANS_10: &str = "SE-R, k-means with 10 restarts";
const SE_R_MIXTURE: &str = "SE-R, Gaussian mixture";
const SE_R_SPECTRAL: &str = "SE-R, self-tuning spectral";
pub const METHODS: [&str; 12] = [
    IMAGE_KMEANS,
    "AE",
    "DEC",
    "IDEC",
    "DCEC",
    "SE",
    "SE-R",
    SE_R_KMEANS_AT_K,
    SE_R_MERGED_BY_LOOK,
    SE_R_KMEANS_10,
    SE_R_MIXTURE,
    SE_R_SPECTRAL,
];

fn log(message: &str) {
    tracing::info!("{message}");
    eprintln!("[experiment clustering] {message}");
}

fn kmeans_on(embeddings: &[Vec<f32>], params: &KMeansParams) -> Result<KMeansFit> {
    Ok(fit_kmeans(embeddings, params)?)
}

/// The embeddings clustered as the `cluster` job clusters them by default: k-means merged by
/// the look of the clips' patches ([`MERGE_BY_LOOK`]).
fn cluster_on(
    data: &DriveData,
    embeddings: &[Vec<f32>],
    params: &TerrainClustering,
) -> Result<TerrainFit> {
    cluster_looking(data, embeddings, params, Look::default())
}

fn cluster_looking(
    data: &DriveData,
    embeddings: &[Vec<f32>],
    params: &TerrainClustering,
    look: Look,
) -> Result<TerrainFit> {
    Ok(match look {
        Look::Merges => cluster_terrains_by_look(embeddings, &data.visual, params)?,
        Look::Ignored => cluster_terrains(embeddings, params)?,
    })
}

/// A method's model kept to label the held-out drives: embedding and its clustering.
struct Labeller {
    method: &'static str,
    file: &'static str,
    model: TrainedEmbedding,
    terrains: TerrainModel,
}

/// The triplets of every epoch: `count` fresh draws from `former` when the experiment
/// redraws (as the pipeline does), else the one set `fixed`.
fn schedule<'a>(
    exp: &ClusteringExperiment,
    former: &'a TripletFormer,
    fixed: &'a [Triplet],
    seed: u64,
) -> EpochTriplets<'a> {
    if exp.redraw_triplets {
        EpochTriplets::Redrawn {
            former,
            count: fixed.len(),
            seed,
        }
    } else {
        EpochTriplets::Fixed(fixed)
    }
}

/// Trains, embeds and clusters (as the `cluster` job does): the clustering of all slots and
/// the training time.
fn train_and_cluster(
    exp: &ClusteringExperiment,
    data: &DriveData,
    spectrograms: &[Spectrogram],
    triplets: EpochTriplets<'_>,
    beta: f64,
    seed: u64,
) -> Result<(TrainedEmbedding, TerrainFit, f64)> {
    let start = Instant::now();
    let model = train(
        spectrograms,
        triplets,
        &exp.train_config(beta, seed),
        exp.device,
        &NoProgress,
    )?;
    let train_s = start.elapsed().as_secs_f64();
    let fit = cluster_on(
        data,
        &model.embed(spectrograms)?,
        &exp.audio_clustering(seed),
    )?;
    Ok((model, fit, train_s))
}

fn default_triplet_count(exp: &ClusteringExperiment, data: &DriveData) -> usize {
    ((data.scored().len() as f64 * exp.triplets_per_clip).round() as usize).max(1)
}

fn prepare(exp: &ClusteringExperiment, spec: &DriveSpec) -> Result<DriveData> {
    let started = Instant::now();
    let device = exp.device;
    let drive = prepare_drive(&exp.work_dir, spec, &exp.preprocess, device)?;
    let data = DriveData::load(drive)?;
    log(&format!(
        "drive {} ready: {} clips with spectrograms, {} scored ({:.0} s)",
        spec.name(),
        data.spectrograms.len(),
        data.scored().len(),
        started.elapsed().as_secs_f64()
    ));
    Ok(data)
}

/// The deep-clustering baselines from pretrained autoencoders.
fn deep_clustering_runs(
    exp: &ClusteringExperiment,
    data: &DriveData,
    seed: u64,
    ae_dir: &Path,
    ae_train_s: f64,
    labellers: &mut Vec<Labeller>,
) -> Result<Vec<MethodRun>> {
    let mut runs = Vec::new();
    for method in [
        DeepClusteringMethod::Dec,
        DeepClusteringMethod::Idec,
        DeepClusteringMethod::Dcec,
    ] {
        let start = Instant::now();
        let (pretrained, pretrain_s) = if method == DeepClusteringMethod::Dcec {
            // DCEC's own autoencoder: a 10-d embedded layer.
            let mut config = exp.train_config(0.0, seed);
            config.net.embedding_dim = method.embedding_dim(config.net.embedding_dim);
            let t = Instant::now();
            let model = train(
                &data.spectrograms,
                EpochTriplets::Fixed(&[]),
                &config,
                exp.device,
                &NoProgress,
            )?;
            (model, t.elapsed().as_secs_f64())
        } else {
            (TrainedEmbedding::load(ae_dir, exp.device)?, ae_train_s)
        };
        let tune_start = Instant::now();
        let mut config = DeepClusteringConfig::for_method(method, exp.k, seed);
        config.max_iterations = exp.dec_iterations;
        let tuned = fine_tune(pretrained, &data.spectrograms, &config)?;
        let tune_s = tune_start.elapsed().as_secs_f64();
        let own_head = data.score(&tuned.assignments, exp.k)?;
        let fit = cluster_on(
            data,
            &tuned.embedding.embed(&data.spectrograms)?,
            &exp.audio_clustering(seed),
        )?;
        let score = data.score(&fit.assignments, exp.k)?;
        let name = match method {
            DeepClusteringMethod::Dec => "DEC",
            DeepClusteringMethod::Idec => "IDEC",
            DeepClusteringMethod::Dcec => "DCEC",
        };
        log(&format!(
            "seed {seed} {name}: accuracy {:.3} NMI {:.3} (argmax q {:.3}), {} iterations, {:.0} s",
            score.accuracy,
            score.nmi,
            own_head.accuracy,
            tuned.iterations,
            start.elapsed().as_secs_f64()
        ));
        if method == DeepClusteringMethod::Dec {
            labellers.push(Labeller {
                method: "DEC",
                file: "dec",
                model: tuned.embedding,
                terrains: fit.model.clone(),
            });
            data.write("dec", &fit.assignments)?;
        }
        runs.push(MethodRun {
            method: name,
            seed,
            score,
            own_head: Some(own_head),
            labelling: None,
            train_s: pretrain_s + tune_s,
        });
    }
    Ok(runs)
}

/// The plain autoencoder (β = 0), saved for DEC and IDEC to start from, and the deep
/// clustering baselines.
fn autoencoder_runs(
    exp: &ClusteringExperiment,
    data: &DriveData,
    seed: u64,
    labellers: &mut Vec<Labeller>,
) -> Result<Vec<MethodRun>> {
    let mut runs = Vec::new();
    let (ae, ae_fit, ae_s) = train_and_cluster(
        exp,
        data,
        &data.spectrograms,
        EpochTriplets::Fixed(&[]),
        0.0,
        seed,
    )?;
    let ae_dir = exp
        .work_dir
        .join("models")
        .join(format!("{}-ae", data.drive.spec.name()));
    ae.save(&ae_dir)?;
    runs.push(MethodRun {
        method: "AE",
        seed,
        score: data.score(&ae_fit.assignments, exp.k)?,
        own_head: None,
        labelling: None,
        train_s: ae_s,
    });
    log(&format!(
        "seed {seed} AE: {:?} ({ae_s:.0} s)",
        runs[0].score
    ));
    drop(ae);
    runs.extend(deep_clustering_runs(
        exp, data, seed, &ae_dir, ae_s, labellers,
    )?);

    Ok(runs)
}

/// Table I on one seed's drive; returns the runs and (for the first seed) the models that
/// label the held-out drives.
/// Table I's runs on one seed, the labelling models, the paper's triplets (the first epoch's
/// when redrawn) and their former.
type TableOne = (Vec<MethodRun>, Vec<Labeller>, Vec<Triplet>, TripletFormer);

fn table_one(
    exp: &ClusteringExperiment,
    data: &DriveData,
    seed: u64,
    report: &mut ClusteringReport,
) -> Result<TableOne> {
    let mut runs = Vec::new();
    let mut labellers = Vec::new();
    let kmeans = exp.kmeans(seed);

    // Image k-means on the patch features (slots without a patch get cluster 0; they are not
    // scored).
    let with_patch: Vec<usize> = (0..data.spectrograms.len())
        .filter(|&s| data.visual[s].is_some())
        .collect();
    let rows: Vec<Vec<f32>> = with_patch
        .iter()
        .filter_map(|&s| data.visual[s].clone())
        .collect();
    let start = Instant::now();
    let fit = kmeans_on(&rows, &kmeans)?;
    let mut image = vec![0; data.spectrograms.len()];
    for (&slot, &a) in with_patch.iter().zip(&fit.assignments) {
        image[slot] = a;
    }
    runs.push(MethodRun {
        method: IMAGE_KMEANS,
        seed,
        score: data.score(&image, exp.k)?,
        own_head: None,
        labelling: None,
        train_s: start.elapsed().as_secs_f64(),
    });

    if exp.baselines && exp.deep_baselines {
        runs.extend(autoencoder_runs(exp, data, seed, &mut labellers)?);
    }

    // SE and SE-R on the paper's triplets.
    let former = TripletFormer::apart(
        &data.triplet_points(exp.normalize_visual),
        None,
        exp.mechanism,
        &kmeans,
        &data.positive_gap(exp.positive_min_gap_s, exp.positive_min_speed_diff_m_s),
    )?;
    let count = default_triplet_count(exp, data);
    report.triplets_per_epoch.push(count);
    let triplets = former.form(count, seed)?;
    let methods: &[(&'static str, f64)] = if exp.baselines {
        &[("SE", 1.0), ("SE-R", 0.5)]
    } else {
        &[("SE-R", 0.5)]
    };
    for &(name, beta) in methods {
        let (model, fit, train_s) = train_and_cluster(
            exp,
            data,
            &data.spectrograms,
            schedule(exp, &former, &triplets, seed),
            beta,
            seed,
        )?;
        let score = data.score(&fit.assignments, exp.k)?;
        let embeddings = model.embed(&data.spectrograms)?;
        let labelling = data.labelling_score(&fit.model, &embeddings, exp.k)?;
        log(&format!(
            "seed {seed} {name}: accuracy {:.3} NMI {:.3}, labelling clips {:.3} ({train_s:.0} s for {} epochs of {count} triplets)",
            score.accuracy, score.nmi, labelling.accuracy, exp.epochs
        ));
        if name == "SE-R" {
            report
                .assignments_written
                .push(data.write("se-r", &fit.assignments)?);
            data.write_embeddings("se-r", &embeddings)?;
            report
                .k_choices
                .push(k_choice_row(data, &embeddings, seed)?);
            runs.extend(other_clusterings(exp, data, &embeddings, seed, train_s)?);
            labellers.push(Labeller {
                method: "SE-R",
                file: "se-r",
                model,
                terrains: fit.model,
            });
        }
        runs.push(MethodRun {
            method: name,
            seed,
            score,
            own_head: None,
            labelling: Some(labelling),
            train_s,
        });
    }
    if exp.baselines && exp.deep_baselines {
        report
            .assignments_written
            .push(data.drive.assignments_path("dec"));
    }
    Ok((runs, labellers, triplets, former))
}

/// K chosen from the scored clips' embeddings by every criterion.
fn k_choice_row(data: &DriveData, embeddings: &[Vec<f32>], seed: u64) -> Result<KChoiceRow> {
    let scored = data.scored();
    let rows: Vec<Vec<f32>> = scored.iter().map(|&s| embeddings[s].clone()).collect();
    let classes: std::collections::BTreeSet<usize> =
        scored.iter().filter_map(|&s| data.truth[s]).collect();
    let choices = KCriterion::ALL
        .into_iter()
        .map(|criterion| choose_k(&rows, K_RANGE, criterion, seed))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    for choice in &choices {
        log(&format!(
            "seed {seed} automatic K by {}: {} ({} terrains on the drive)",
            choice.criterion.name(),
            choice.chosen,
            classes.len()
        ));
    }
    Ok(KChoiceRow {
        seed,
        true_k: classes.len(),
        choices,
    })
}

/// Whether the clusters' look merges two of them.
#[derive(Clone, Copy, PartialEq)]
enum Look {
    /// k-means at K + 1 to K + 3, merged back to K by look (`clustering::look`).
    Merges,
    /// k-means at K: the `cluster` job before the seventeenth session.
    Ignored,
}

impl Default for Look {
    /// As the `cluster` job does by default.
    fn default() -> Self {
        if MERGE_BY_LOOK {
            Self::Merges
        } else {
            Self::Ignored
        }
    }
}

impl Look {
    /// The other choice: the row beside the default.
    fn other(self) -> Self {
        match self {
            Self::Merges => Self::Ignored,
            Self::Ignored => Self::Merges,
        }
    }
}

/// The SE-R embedding clustered the other ways: k-means with linfa's 10 restarts (the earlier
/// default), the Gaussian mixture and self-tuning spectral clustering, side by side with the
/// default on the same embedding.
fn other_clusterings(
    exp: &ClusteringExperiment,
    data: &DriveData,
    embeddings: &[Vec<f32>],
    seed: u64,
    train_s: f64,
) -> Result<Vec<MethodRun>> {
    let alternatives = [
        (
            if Look::default() == Look::Merges {
                SE_R_KMEANS_AT_K
            } else {
                SE_R_MERGED_BY_LOOK
            },
            exp.audio_clustering(seed),
            Look::default().other(),
        ),
        (
            SE_R_KMEANS_10,
            TerrainClustering::KMeans(KMeansParams {
                n_runs: 10,
                ..exp.kmeans(seed)
            }),
            Look::default(),
        ),
        (
            SE_R_MIXTURE,
            TerrainClustering::GaussianMixture(MixtureParams {
                k: exp.k,
                seed,
                ..MixtureParams::default()
            }),
            Look::default(),
        ),
        (
            SE_R_SPECTRAL,
            TerrainClustering::Spectral(SpectralParams {
                seed,
                ..SpectralParams::with_k(exp.k)
            }),
            Look::default(),
        ),
    ];
    alternatives
        .into_iter()
        .map(|(method, params, look)| {
            let fit = cluster_looking(data, embeddings, &params, look)?;
            let score = data.score(&fit.assignments, exp.k)?;
            let labelling = data.labelling_score(&fit.model, embeddings, exp.k)?;
            log(&format!(
                "seed {seed} {method}: accuracy {:.3} NMI {:.3}, labelling clips {:.3}",
                score.accuracy, score.nmi, labelling.accuracy
            ));
            Ok(MethodRun {
                method,
                seed,
                score,
                own_head: None,
                labelling: Some(labelling),
                train_s,
            })
        })
        .collect()
}

/// The triplet mechanisms side by side on one drive; Table I's own mechanism reuses its SE-R run.
fn ablation(
    exp: &ClusteringExperiment,
    data: &DriveData,
    seed: u64,
    table_one_score: Score,
    table_one_triplets: &[Triplet],
) -> Result<Vec<AblationRow>> {
    let labels = data.labels();
    let count = table_one_triplets.len();
    let mut rows = Vec::new();
    for mechanism in TripletMechanism::ALL {
        let (triplets, score) = if mechanism == exp.mechanism {
            (table_one_triplets.to_vec(), table_one_score)
        } else {
            let former = TripletFormer::apart(
                &data.triplet_points(exp.normalize_visual),
                Some(&labels),
                mechanism,
                &exp.kmeans(seed),
                &data.positive_gap(exp.positive_min_gap_s, exp.positive_min_speed_diff_m_s),
            )?;
            let triplets = former.form(count, seed)?;
            let (_, fit, _) = train_and_cluster(
                exp,
                data,
                &data.spectrograms,
                schedule(exp, &former, &triplets, seed),
                0.5,
                seed,
            )?;
            (triplets, data.score(&fit.assignments, exp.k)?)
        };
        let share = correct_share(&triplets, &labels)?;
        log(&format!(
            "ablation {}: correct triplets {share:.3}, accuracy {:.3} NMI {:.3}",
            mechanism.name(),
            score.accuracy,
            score.nmi
        ));
        rows.push(AblationRow {
            mechanism,
            correct_share: share,
            score,
        });
    }
    Ok(rows)
}

fn se_pair(
    exp: &ClusteringExperiment,
    data: &DriveData,
    spectrograms: &[Spectrogram],
    triplets: EpochTriplets<'_>,
    seed: u64,
) -> Result<(Score, Score)> {
    let (_, se, _) = train_and_cluster(exp, data, spectrograms, triplets, 1.0, seed)?;
    let (_, se_r, _) = train_and_cluster(exp, data, spectrograms, triplets, 0.5, seed)?;
    Ok((
        data.score(&se.assignments, exp.k)?,
        data.score(&se_r.assignments, exp.k)?,
    ))
}

fn find(runs: &[MethodRun], method: &str) -> Score {
    runs.iter()
        .find(|r| r.method == method)
        .map_or(Score::default(), |r| r.score)
}

/// The first seed's drive, labelling models, paper triplets and Table I runs, which the
/// held-out drives, the ablation and the sweeps reuse.
type FirstSeed = (
    DriveData,
    Vec<Labeller>,
    Vec<Triplet>,
    Vec<MethodRun>,
    TripletFormer,
);

/// Runs the whole experiment; `checkpoint` sees the report after every stage (so a long run
/// leaves its results so far behind).
pub fn run(
    exp: &ClusteringExperiment,
    checkpoint: &mut dyn FnMut(&ClusteringReport),
) -> Result<ClusteringReport> {
    exp.validate()?;
    let mut report = ClusteringReport::default();
    let mut first: Option<FirstSeed> = None;
    for &seed in &exp.seeds {
        let data = prepare(
            exp,
            &DriveSpec::day(seed, exp.minutes)
                .on_campus(exp.campus)
                .with_terrains(exp.terrains),
        )?;
        let scored = data.scored();
        let mut counts = vec![0usize; exp.k.max(1)];
        for &s in &scored {
            if let Some(c) = data.truth[s] {
                if c >= counts.len() {
                    counts.resize(c + 1, 0);
                }
                counts[c] += 1;
            }
        }
        let majority =
            counts.iter().copied().max().unwrap_or(0) as f64 / scored.len().max(1) as f64;
        report.drives.push((seed, scored.len(), majority));
        let (runs, labellers, triplets, former) = table_one(exp, &data, seed, &mut report)?;
        report.runs.extend(runs.iter().cloned());
        checkpoint(&report);
        if first.is_none() {
            first = Some((data, labellers, triplets, runs, former));
        }
    }
    let Some((data, labellers, triplets, runs, former)) = first else {
        return Ok(report);
    };
    let seed = exp.seeds[0];

    for spec in &exp.label_drives {
        let held_out = prepare(exp, spec)?;
        for labeller in &labellers {
            let clusters = labeller
                .terrains
                .assign_all(&labeller.model.embed(&held_out.spectrograms)?)?;
            let path = held_out.write(labeller.file, &clusters)?;
            let score = held_out.score(&clusters, exp.k)?;
            log(&format!(
                "held-out {} by {}: accuracy {:.3} NMI {:.3}",
                spec.name(),
                labeller.method,
                score.accuracy,
                score.nmi
            ));
            report.assignments_written.push(path);
        }
    }
    drop(labellers);
    checkpoint(&report);

    for &ratio in &exp.correct_ratios {
        let sweep = truth_triplets(&data.truth, triplets.len(), ratio, seed);
        let (_, fit, _) = train_and_cluster(
            exp,
            &data,
            &data.spectrograms,
            EpochTriplets::Fixed(&sweep),
            0.5,
            seed,
        )?;
        let score = data.score(&fit.assignments, exp.k)?;
        log(&format!(
            "{:.0} % correct triplets: SE-R accuracy {:.3} NMI {:.3}",
            ratio * 100.0,
            score.accuracy,
            score.nmi
        ));
        report.correct_ratio_sweep.push((ratio, score));
        checkpoint(&report);
    }

    if !exp.baselines {
        // A timing run: no SE to compare against in the sweeps.
        return Ok(report);
    }

    if exp.ablation {
        report.ablation = ablation(exp, &data, seed, find(&runs, "SE-R"), &triplets)?;
        checkpoint(&report);
    }
    if !exp.sweeps {
        return Ok(report);
    }

    for &fraction in &exp.triplet_fractions {
        let count = ((triplets.len() as f64 * fraction).round() as usize).max(1);
        let (se, se_r) = if count == triplets.len() {
            (find(&runs, "SE"), find(&runs, "SE-R"))
        } else {
            let sub = former.form(count, seed)?;
            se_pair(
                exp,
                &data,
                &data.spectrograms,
                schedule(exp, &former, &sub, seed),
                seed,
            )?
        };
        log(&format!(
            "{count} triplets: SE {:.3} SE-R {:.3}",
            se.accuracy, se_r.accuracy
        ));
        report.triplet_sweep.push(SweepRow {
            x: count as f64,
            se,
            se_r,
        });
    }
    checkpoint(&report);

    for &snr in &exp.snr_db {
        let noisy = data.noisy(snr, seed);
        let (se, se_r) = se_pair(
            exp,
            &data,
            &noisy,
            schedule(exp, &former, &triplets, seed),
            seed,
        )?;
        log(&format!(
            "added noise at {snr} dB: SE {:.3} SE-R {:.3}",
            se.accuracy, se_r.accuracy
        ));
        report.noise_sweep.push(SweepRow { x: snr, se, se_r });
    }
    Ok(report)
}

/// `count` triplets from the ground truth of which the share `ratio` (rounded) is correct: a
/// positive of the anchor's class and a negative of another; the rest are wrong the other way
/// round (a positive of another class, a negative of the anchor's). The paper's "ratio of
/// correct triplets": how much SE-R leans on the vision side forming triplets right.
pub fn truth_triplets(
    truth: &[Option<usize>],
    count: usize,
    ratio: f64,
    seed: u64,
) -> Vec<Triplet> {
    use rand::seq::{IndexedRandom, SliceRandom};
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5241_5449_4f00);
    let mut by_class: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (slot, class) in truth.iter().enumerate() {
        if let Some(c) = class {
            by_class.entry(*c).or_default().push(slot);
        }
    }
    let labelled: Vec<(usize, usize)> = by_class
        .iter()
        .flat_map(|(&c, slots)| slots.iter().map(move |&s| (s, c)))
        .collect();
    if by_class.len() < 2 {
        return Vec::new();
    }
    let correct = (ratio * count as f64).round() as usize;
    let mut out: Vec<Triplet> = (0..count)
        .filter_map(|i| {
            let &(anchor, class) = labelled.choose(&mut rng)?;
            let same = by_class[&class].choose(&mut rng)?;
            let other_class = loop {
                let &(_, c) = labelled.choose(&mut rng)?;
                if c != class {
                    break c;
                }
            };
            let other = by_class[&other_class].choose(&mut rng)?;
            let (positive, negative) = if i < correct {
                (*same, *other)
            } else {
                (*other, *same)
            };
            Some(Triplet {
                anchor,
                positive,
                negative,
            })
        })
        .collect();
    out.shuffle(&mut rng);
    out
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

fn pm(values: &[f64], scale: f64) -> String {
    let (m, s) = mean_std(values);
    if values.len() > 1 {
        format!("{:.1} ± {:.1}", m * scale, s * scale)
    } else {
        format!("{:.1}", m * scale)
    }
}

fn pm3(values: &[f64]) -> String {
    let (m, s) = mean_std(values);
    if values.len() > 1 {
        format!("{m:.3} ± {s:.3}")
    } else {
        format!("{m:.3}")
    }
}

impl ClusteringReport {
    /// The Markdown of docs/results/clustering.md; `setup` describes the configuration and
    /// the command that ran.
    pub fn to_markdown(&self, exp: &ClusteringExperiment, command: &str, total_s: f64) -> String {
        let mut md = String::new();
        let push = |md: &mut String, line: &str| {
            md.push_str(line);
            md.push('\n');
        };
        push(
            &mut md,
            "# Clustering: SE-R, SE and the unsupervised baselines (Table I analogue)\n",
        );
        push(&mut md, &format!("Written by `{command}` in {:.0} min on this 2-core machine (CPU, 1 torch thread).\n", total_s / 60.0));
        push(&mut md, &format!(
            "Configuration: day drives of {} min on the {} ({} terrains), seeds {:?} (world, drive and training; one drive per seed; none of them used while tuning), {} epochs, {} triplets per epoch (one per scored clip × {}, mechanism {}), {}, positives at least {} s and {} m/s from their anchors, patch features {}, K = {}, net input {:?}, channels {:?}, embedding {} ({}), triplet margin {}, spectrum augmentation {:?}, SE-R reconstructs {:?}; DEC/IDEC/DCEC fine-tuning at most {} iterations.\n",
            exp.minutes, super::drives::campus_words(exp.campus), exp.terrains, exp.seeds, exp.epochs,
            self.triplets_per_epoch.iter().map(|c| c.to_string()).collect::<Vec<_>>().join("/"),
            exp.triplets_per_clip,
            exp.mechanism.name(),
            if exp.redraw_triplets { "drawn afresh every epoch" } else { "one fixed set" },
            exp.positive_min_gap_s,
            exp.positive_min_speed_diff_m_s,
            if exp.normalize_visual { "L2-normalised" } else { "raw" },
            exp.k, exp.net.input, exp.net.channels, exp.net.embedding_dim,
            if exp.net.l2_normalize { "L2-normalised for SE and SE-R" } else { "not normalised" },
            exp.margin, exp.spectrum_augment, exp.reconstruct, exp.dec_iterations));
        let audio_clustering = if exp.mixture_audio {
            "Gaussian mixture (full covariances on principal components, restarts from k-means starts)".to_string()
        } else {
            let merge = if MERGE_BY_LOOK {
                format!(" at K + 1 to K + 3 merged back to K by look (the clusters whose patches mix most joined, the most extra clusters whose every merge mixes at least {MIN_MERGE_MIXING} kept), as the `cluster` job does (row \"{SE_R_KMEANS_AT_K}\": the job before the seventeenth session)")
            } else {
                format!(" at K, as the `cluster` job does (row \"{SE_R_MERGED_BY_LOOK}\": merged by look, `kmeans.merge_by_look`)")
            };
            format!("k-means (k-means++, {AUDIO_KMEANS_RUNS} restarts; image k-means 10){merge}")
        };
        push(&mut md, &format!("Scoring: Hungarian accuracy and NMI over the clips the ground truth gives a class that also have a spectrogram and a terrain patch (the same clips for every method). Every method's embedding is clustered by the same {audio_clustering}; for DEC, IDEC and DCEC their own argmax-q assignment is shown too.\n"));
        push(
            &mut md,
            "| drive seed | scored clips | majority class share (one-cluster accuracy) |",
        );
        push(&mut md, "| --- | --- | --- |");
        for (seed, clips, majority) in &self.drives {
            push(
                &mut md,
                &format!("| {seed} | {clips} | {:.1}% |", majority * 100.0),
            );
        }
        push(
            &mut md,
            "\n## Table I: accuracy and NMI per method (mean ± std over seeds)\n",
        );
        push(&mut md, &format!("| method | accuracy (%) | NMI | own head accuracy (%) | own head NMI | accuracy of the labelling clips, the {LABEL_SHARE} most confident per cluster (%) | training time (s, mean; DEC/IDEC include the shared AE pretraining) |"));
        push(&mut md, "| --- | --- | --- | --- | --- | --- | --- |");
        for method in METHODS {
            let runs: Vec<&MethodRun> = self.runs.iter().filter(|r| r.method == method).collect();
            if runs.is_empty() {
                continue;
            }
            let acc: Vec<f64> = runs.iter().map(|r| r.score.accuracy).collect();
            let nmi: Vec<f64> = runs.iter().map(|r| r.score.nmi).collect();
            let heads: Vec<Score> = runs.iter().filter_map(|r| r.own_head).collect();
            let (ha, hn) = if heads.is_empty() {
                ("–".to_string(), "–".to_string())
            } else {
                (
                    pm(&heads.iter().map(|s| s.accuracy).collect::<Vec<_>>(), 100.0),
                    pm3(&heads.iter().map(|s| s.nmi).collect::<Vec<_>>()),
                )
            };
            let labelling: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.labelling.map(|s| s.accuracy))
                .collect();
            let labelling = if labelling.is_empty() {
                "–".to_string()
            } else {
                pm(&labelling, 100.0)
            };
            let time = mean_std(&runs.iter().map(|r| r.train_s).collect::<Vec<_>>()).0;
            push(
                &mut md,
                &format!(
                    "| {method} | {} | {} | {ha} | {hn} | {labelling} | {time:.0} |",
                    pm(&acc, 100.0),
                    pm3(&nmi)
                ),
            );
        }
        push(&mut md, "\nPer seed (accuracy % / NMI):\n");
        let mut header = "| method |".to_string();
        let mut rule = "| --- |".to_string();
        for seed in &exp.seeds {
            header.push_str(&format!(" seed {seed} |"));
            rule.push_str(" --- |");
        }
        push(&mut md, &header);
        push(&mut md, &rule);
        for method in METHODS {
            let mut line = format!("| {method} |");
            for seed in &exp.seeds {
                match self
                    .runs
                    .iter()
                    .find(|r| r.method == method && r.seed == *seed)
                {
                    Some(r) => line.push_str(&format!(
                        " {:.1} / {:.3} |",
                        r.score.accuracy * 100.0,
                        r.score.nmi
                    )),
                    None => line.push_str(" – |"),
                }
            }
            push(&mut md, &line);
        }
        if !self.ablation.is_empty() {
            push(
                &mut md,
                &format!(
                    "\n## Triplet-forming mechanisms (SE-R, seed {})\n",
                    exp.seeds[0]
                ),
            );
            push(
                &mut md,
                "| mechanism | correct triplets (%) | accuracy (%) | NMI |",
            );
            push(&mut md, "| --- | --- | --- | --- |");
            for row in &self.ablation {
                push(
                    &mut md,
                    &format!(
                        "| {} | {:.1} | {:.1} | {:.3} |",
                        row.mechanism.name(),
                        row.correct_share * 100.0,
                        row.score.accuracy * 100.0,
                        row.score.nmi
                    ),
                );
            }
        }
        if !self.triplet_sweep.is_empty() {
            push(&mut md, &format!("\n## Accuracy against the number of triplets (seed {}, nearest / different cluster)\n", exp.seeds[0]));
            push(&mut md, "Fewer triplets also means fewer optimiser steps per epoch (the epochs stay the same).\n");
            push(
                &mut md,
                "| triplets | SE accuracy (%) | SE NMI | SE-R accuracy (%) | SE-R NMI |",
            );
            push(&mut md, "| --- | --- | --- | --- | --- |");
            for row in &self.triplet_sweep {
                push(
                    &mut md,
                    &format!(
                        "| {:.0} | {:.1} | {:.3} | {:.1} | {:.3} |",
                        row.x,
                        row.se.accuracy * 100.0,
                        row.se.nmi,
                        row.se_r.accuracy * 100.0,
                        row.se_r.nmi
                    ),
                );
            }
        }
        if !self.noise_sweep.is_empty() {
            push(
                &mut md,
                &format!(
                    "\n## Accuracy against added white noise (seed {})\n",
                    exp.seeds[0]
                ),
            );
            push(&mut md, "White noise added to every clip in the power-spectrogram domain, at the given SNR below the clip's mean power (exponentially distributed power per bin, the periodogram of white Gaussian noise), on top of the simulator's own 20 dB background; trained and scored on the noisy clips, triplets unchanged (vision is unaffected). \"clean\" is Table I's seed.\n");
            push(
                &mut md,
                "| added SNR (dB) | SE accuracy (%) | SE NMI | SE-R accuracy (%) | SE-R NMI |",
            );
            push(&mut md, "| --- | --- | --- | --- | --- |");
            let se = self
                .runs
                .iter()
                .find(|r| r.method == "SE" && r.seed == exp.seeds[0]);
            let se_r = self
                .runs
                .iter()
                .find(|r| r.method == "SE-R" && r.seed == exp.seeds[0]);
            if let (Some(se), Some(se_r)) = (se, se_r) {
                push(
                    &mut md,
                    &format!(
                        "| clean | {:.1} | {:.3} | {:.1} | {:.3} |",
                        se.score.accuracy * 100.0,
                        se.score.nmi,
                        se_r.score.accuracy * 100.0,
                        se_r.score.nmi
                    ),
                );
            }
            for row in &self.noise_sweep {
                push(
                    &mut md,
                    &format!(
                        "| {:.0} | {:.1} | {:.3} | {:.1} | {:.3} |",
                        row.x,
                        row.se.accuracy * 100.0,
                        row.se.nmi,
                        row.se_r.accuracy * 100.0,
                        row.se_r.nmi
                    ),
                );
            }
        }
        if !self.correct_ratio_sweep.is_empty() {
            push(
                &mut md,
                &format!(
                    "\n## Ratio of correct triplets (seed {}, SE-R)\n",
                    exp.seeds[0]
                ),
            );
            push(&mut md, "Triplets drawn from the ground truth instead of the camera, as many as Table I's per epoch, one fixed set: the given share correct (a positive of the anchor's class, a negative of another), the rest wrong the other way round (a positive of another class, a negative of the anchor's); `experiment::clustering::truth_triplets`. The paper: 93.3 % at 0.8, 32 % at 0.2.\n");
            push(
                &mut md,
                "| share of correct triplets | SE-R accuracy (%) | SE-R NMI |",
            );
            push(&mut md, "| --- | --- | --- |");
            for (ratio, score) in &self.correct_ratio_sweep {
                push(
                    &mut md,
                    &format!(
                        "| {ratio:.1} | {:.1} | {:.3} |",
                        score.accuracy * 100.0,
                        score.nmi
                    ),
                );
            }
        }
        if !self.k_choices.is_empty() {
            push(&mut md, "\n## Automatic K (SE-R embeddings)\n");
            push(&mut md, &format!("K chosen from each drive's SE-R embeddings of its scored clips, K = {}..={}, by the criteria of `clustering::k_choice`: the largest mean silhouette of k-means, and the largest K whose prediction strength (the weakest cluster's, over {} random halvings) is at least {}. Neither sees the classes; Table I above clusters at the K given.\n", K_RANGE.start(), K_RANGE.end(), k_choice::HALVINGS, k_choice::PREDICTION_STRENGTH_THRESHOLD));
            push(&mut md, "| seed | true K | K by silhouette | K by prediction strength | silhouette at K = 2.. | prediction strength at K = 2.. |");
            push(&mut md, "| --- | --- | --- | --- | --- | --- |");
            for row in &self.k_choices {
                let chosen = |c: &KChoice| {
                    if c.chosen == row.true_k {
                        format!("**{}**", c.chosen)
                    } else {
                        c.chosen.to_string()
                    }
                };
                let curve = |c: &KChoice| {
                    c.curve
                        .iter()
                        .map(|s| format!("{:.2}", s.score))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                let [silhouette, strength] = &row.choices[..] else {
                    continue;
                };
                push(
                    &mut md,
                    &format!(
                        "| {} | {} | {} | {} | {} | {} |",
                        row.seed,
                        row.true_k,
                        chosen(silhouette),
                        chosen(strength),
                        curve(silhouette),
                        curve(strength)
                    ),
                );
            }
        }
        push(&mut md, "\n## Assignments written\n");
        for path in &self.assignments_written {
            push(&mut md, &format!("- `{}`", path.display()));
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_triplets_are_correct_in_the_share_asked_and_wrong_the_other_way_round() {
        let truth: Vec<Option<usize>> = (0..60).map(|i| (i % 7 != 0).then_some(i % 3)).collect();
        for ratio in [0.0, 0.2, 0.8, 1.0] {
            let triplets = truth_triplets(&truth, 500, ratio, 4);
            assert_eq!(triplets.len(), 500);
            let class = |s: usize| truth[s].expect("only labelled slots are drawn");
            let correct = triplets
                .iter()
                .filter(|t| class(t.positive) == class(t.anchor))
                .count();
            assert_eq!(correct, (ratio * 500.0).round() as usize);
            for t in &triplets {
                let (a, p, n) = (class(t.anchor), class(t.positive), class(t.negative));
                // Exactly one of positive and negative shares the anchor's class.
                assert!((p == a) != (n == a), "{t:?}");
            }
        }
        assert!(truth_triplets(&[Some(1), Some(1), None], 10, 0.5, 0).is_empty());
    }
}

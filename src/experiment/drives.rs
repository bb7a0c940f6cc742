//! Simulated drives prepared once per work folder: `<work>/drives/<name>/` holds the
//! simulator's `bundle/` and `gt/`, the preprocessing `artifacts/` and the EfficientNet patch
//! features `features/` (the same files the `embed_patches` job writes). Each step is skipped
//! when its last-written file exists, so experiments rerun in seconds.
//!
//! Clip labels produced by a method (the clustering experiment's SE-R, DEC, …) are written as
//! `assignments/<method>.json` so the segmentation experiment can read them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Device;

use crate::device::Precision;
use crate::geometry::Trajectory;
use crate::preprocess::{self, Artifacts, FrameFile, PreprocessParams, RecordingInput, Silent};
use crate::recording::frames_index::parse_frames_csv;
use crate::recording::Manifest;
use crate::simulate::{self, Condition, SimParams};
use crate::vision::efficientnet::{weights_path, EfficientNetLite0, FEATURE_DIM};

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Data { path: PathBuf, message: String },
    #[error("simulator: {0}")]
    Sim(#[from] simulate::SimError),
    #[error("preprocessing: {0}")]
    Preprocess(#[from] preprocess::PreprocessError),
    #[error("patch features: {0}")]
    Vision(#[from] crate::vision::efficientnet::VisionError),
    #[error("{0}")]
    Other(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExperimentError + '_ {
    move |source| ExperimentError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn data(path: &Path, message: impl std::fmt::Display) -> ExperimentError {
    ExperimentError::Data {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// One simulated drive of an experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSpec {
    /// Seeds the world, the drive and the sound.
    pub seed: u64,
    pub minutes: f64,
    pub condition: Condition,
    pub snr_db: f64,
    /// Dense ground-truth masks for every frame (segmentation scoring needs them).
    pub dense_gt: bool,
    /// The look and sound of the terrain (`simulate::campus`); 0 is the home campus.
    pub campus: u64,
    /// Terrain classes in the world (`SimParams::terrains`), 5 unless asked.
    pub terrains: usize,
}

impl DriveSpec {
    /// A day drive with the simulator's default SNR (20 dB).
    pub fn day(seed: u64, minutes: f64) -> Self {
        Self {
            seed,
            minutes,
            condition: Condition::Day,
            snr_db: 20.0,
            dense_gt: true,
            campus: 0,
            terrains: 5,
        }
    }

    /// The same drive on another campus.
    pub fn on_campus(self, campus: u64) -> Self {
        Self { campus, ..self }
    }

    /// The same layout with `terrains` classes.
    pub fn with_terrains(self, terrains: usize) -> Self {
        Self { terrains, ..self }
    }

    /// The same world and drive as [`DriveSpec::day`] of `seed`, in dusk light.
    pub fn dusk(seed: u64, minutes: f64) -> Self {
        Self {
            condition: Condition::Dusk,
            ..Self::day(seed, minutes)
        }
    }

    /// The folder name: every field that changes the data (the home campus and five terrains
    /// unnamed, as before either could change).
    pub fn name(&self) -> String {
        format!(
            "{}-s{}{}{}-{}min-snr{}{}",
            self.condition.name(),
            self.seed,
            match self.campus {
                0 => String::new(),
                c => format!("-c{c}"),
            },
            match self.terrains {
                5 => String::new(),
                t => format!("-t{t}"),
            },
            self.minutes,
            self.snr_db,
            if self.dense_gt { "-dense" } else { "" }
        )
    }

    fn sim_params(&self) -> SimParams {
        SimParams {
            seed: self.seed,
            minutes: self.minutes,
            condition: self.condition,
            dense_gt: self.dense_gt,
            snr_db: self.snr_db,
            campus: self.campus,
            terrains: self.terrains,
        }
    }
}

/// The campus of a report's drives, in words.
pub fn campus_words(campus: u64) -> String {
    match campus {
        0 => "home campus".into(),
        c => format!("campus {c} (`simulate::campus`: its own colours, sizes and sounds)"),
    }
}

/// A drive's folders, all present once [`prepare_drive`] returns.
#[derive(Debug, Clone)]
pub struct PreparedDrive {
    pub spec: DriveSpec,
    pub dir: PathBuf,
}

impl PreparedDrive {
    /// The bundle's poses (`poses.tum`).
    pub fn trajectory(&self) -> Result<Trajectory, ExperimentError> {
        let path = bundle_input(&self.bundle_dir())?.poses_path;
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        Trajectory::parse_tum(&text).map_err(|e| data(&path, e))
    }

    /// The simulator's true poses (`gt/poses_true.tum`): the ground truth of the SLAM stage,
    /// for the ladder's rung that fuses by them.
    pub fn true_trajectory(&self) -> Result<Trajectory, ExperimentError> {
        let path = self.gt_dir().join("poses_true.tum");
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        Trajectory::parse_tum(&text).map_err(|e| data(&path, e))
    }

    pub fn bundle_dir(&self) -> PathBuf {
        self.dir.join("bundle")
    }
    pub fn gt_dir(&self) -> PathBuf {
        self.dir.join("gt")
    }
    pub fn artifacts_dir(&self) -> PathBuf {
        self.dir.join("artifacts")
    }
    pub fn features_dir(&self) -> PathBuf {
        self.dir.join("features")
    }
    pub fn assignments_path(&self, method: &str) -> PathBuf {
        self.dir.join("assignments").join(format!("{method}.json"))
    }

    pub fn artifacts(&self) -> Result<Artifacts, ExperimentError> {
        Ok(Artifacts::open(&self.artifacts_dir())?)
    }

    pub fn patch_features(&self) -> Result<PatchFeatures, ExperimentError> {
        PatchFeatures::read(&self.features_dir())
    }
}

/// Simulates, preprocesses and embeds the patches of one drive under `work/drives/`, skipping
/// the steps already done. The patch features are computed on `device` in its inference
/// precision, as the `embed_patches` job computes them; stored features of another precision
/// are computed again.
pub fn prepare_drive(
    work: &Path,
    spec: &DriveSpec,
    params: &PreprocessParams,
    device: Device,
) -> Result<PreparedDrive, ExperimentError> {
    let drive = prepare_frames(work, spec, params)?;
    let precision = Precision::for_inference(device);
    if PatchFeatures::stored_precision(&drive.features_dir()) != Some(precision) {
        let net = EfficientNetLite0::load_in(weights_path(), device, precision)?;
        let features = PatchFeatures::compute(&drive.artifacts()?, &net)?;
        features.write(&drive.features_dir())?;
    }
    Ok(drive)
}

/// Simulates and preprocesses one drive under `work/drives/` without the patch features,
/// which only the audio stage reads: what mapping needs (frames, poses, ground truth).
/// [`prepare_drive`] on the same folder later adds the features.
pub fn prepare_frames(
    work: &Path,
    spec: &DriveSpec,
    params: &PreprocessParams,
) -> Result<PreparedDrive, ExperimentError> {
    let drive = PreparedDrive {
        spec: spec.clone(),
        dir: work.join("drives").join(spec.name()),
    };
    if !drive.dir.join("bundle.tar").is_file() {
        simulate::simulate(&spec.sim_params(), &drive.dir)?;
    }
    let artifacts = drive.artifacts_dir();
    if !artifacts.join("manifest.json").is_file() {
        let tmp = drive.dir.join("artifacts.tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        let input = bundle_input(&drive.bundle_dir())?;
        preprocess::preprocess(&input, params, &tmp, &Silent)?;
        let _ = std::fs::remove_dir_all(&artifacts);
        std::fs::rename(&tmp, &artifacts).map_err(io(&artifacts))?;
    }
    Ok(drive)
}

/// Reads an unpacked bundle folder (as the simulator writes it) as the preprocessing input.
pub fn bundle_input(dir: &Path) -> Result<RecordingInput, ExperimentError> {
    let manifest_path = dir.join("recording.json");
    let manifest = Manifest::parse(&std::fs::read(&manifest_path).map_err(io(&manifest_path))?)
        .map_err(|e| data(&manifest_path, e))?;
    let bev = manifest.bev.ok_or_else(|| {
        data(
            &manifest_path,
            "bev: missing (the simulator always writes it)",
        )
    })?;
    let index_path = dir.join(&manifest.frames.index);
    let rows = parse_frames_csv(&std::fs::read(&index_path).map_err(io(&index_path))?)
        .map_err(|e| data(&index_path, e))?;
    let frames = rows
        .iter()
        .map(|r| FrameFile {
            index: r.index,
            timestamp: r.timestamp,
            path: dir.join(&r.file),
        })
        .collect();
    Ok(RecordingInput {
        bev,
        audio_path: dir.join(&manifest.audio.file),
        poses_path: dir.join(&manifest.poses.file),
        manifest,
        frames,
    })
}

/// The 1280-d EfficientNet-Lite0 features of every clip that has a terrain patch, in the
/// layout of the `embed_patches` job: `features.f32` (little-endian rows) and `clips.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchFeatures {
    /// Clip index of each row.
    pub clips: Vec<usize>,
    pub dim: usize,
    pub rows: Vec<Vec<f32>>,
    /// The precision the network inferred them in.
    pub precision: Precision,
}

#[derive(Serialize, Deserialize)]
struct ClipsFile {
    dim: usize,
    clips: Vec<usize>,
    /// `bf16` or `f32`; files written before it was recorded are f32.
    #[serde(default = "f32_name")]
    precision: String,
}

fn f32_name() -> String {
    "f32".into()
}

impl PatchFeatures {
    pub const CLIPS_FILE: &'static str = "clips.json";
    pub const FEATURES_FILE: &'static str = "features.f32";

    pub fn compute(
        artifacts: &Artifacts,
        net: &EfficientNetLite0,
    ) -> Result<Self, ExperimentError> {
        let clips: Vec<usize> = artifacts
            .clips
            .iter()
            .filter(|c| c.patch.is_some())
            .map(|c| c.index)
            .collect();
        let mut rows = Vec::with_capacity(clips.len());
        for group in clips.chunks(128) {
            let patches = group
                .iter()
                .map(|&clip| {
                    let path = artifacts.patch_path(clip);
                    image::open(&path)
                        .map(|i| i.into_rgb8())
                        .map_err(|e| data(&path, e))
                })
                .collect::<Result<Vec<_>, _>>()?;
            rows.extend(net.embed_patches(&patches, 32)?.iter().map(|r| r.to_vec()));
        }
        Ok(Self {
            clips,
            dim: FEATURE_DIM,
            rows,
            precision: net.precision(),
        })
    }

    /// The precision of the features stored in `dir`; `None` when there are none (or their
    /// index does not read).
    pub fn stored_precision(dir: &Path) -> Option<Precision> {
        let bytes = std::fs::read(dir.join(Self::CLIPS_FILE)).ok()?;
        let file: ClipsFile = serde_json::from_slice(&bytes).ok()?;
        Precision::parse(&file.precision).ok().flatten()
    }

    pub fn write(&self, dir: &Path) -> Result<(), ExperimentError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let bytes: Vec<u8> = self
            .rows
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let features = dir.join(Self::FEATURES_FILE);
        std::fs::write(&features, bytes).map_err(io(&features))?;
        let clips = dir.join(Self::CLIPS_FILE);
        let text = serde_json::to_vec(&ClipsFile {
            dim: self.dim,
            clips: self.clips.clone(),
            precision: self.precision.name().into(),
        })
        .map_err(|e| data(&clips, e))?;
        std::fs::write(&clips, text).map_err(io(&clips))
    }

    pub fn read(dir: &Path) -> Result<Self, ExperimentError> {
        let clips_path = dir.join(Self::CLIPS_FILE);
        let file: ClipsFile =
            serde_json::from_slice(&std::fs::read(&clips_path).map_err(io(&clips_path))?)
                .map_err(|e| data(&clips_path, e))?;
        let features_path = dir.join(Self::FEATURES_FILE);
        let bytes = std::fs::read(&features_path).map_err(io(&features_path))?;
        if file.dim == 0 || bytes.len() != file.clips.len() * file.dim * 4 {
            return Err(data(
                &features_path,
                format!(
                    "{} bytes, expected {} clips × {} × 4",
                    bytes.len(),
                    file.clips.len(),
                    file.dim
                ),
            ));
        }
        let precision = match Precision::parse(&file.precision) {
            Ok(Some(p)) => p,
            _ => {
                return Err(data(
                    &clips_path,
                    format!("precision {:?}: expected f32 or bf16", file.precision),
                ))
            }
        };
        let values: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok(Self {
            rows: values.chunks(file.dim).map(<[f32]>::to_vec).collect(),
            clips: file.clips,
            dim: file.dim,
            precision,
        })
    }
}

/// One clip's cluster as a method assigned it (`None`: the method gave it none).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClipAssignment {
    pub clip_index: usize,
    pub cluster: Option<usize>,
}

#[derive(Serialize, Deserialize)]
struct AssignmentsFile {
    method: String,
    assignments: Vec<ClipAssignment>,
}

/// Writes a method's clip clusters for a drive (`assignments/<method>.json`).
pub fn write_assignments(
    drive: &PreparedDrive,
    method: &str,
    assignments: &[ClipAssignment],
) -> Result<PathBuf, ExperimentError> {
    let path = drive.assignments_path(method);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    let text = serde_json::to_vec(&AssignmentsFile {
        method: method.to_string(),
        assignments: assignments.to_vec(),
    })
    .map_err(|e| data(&path, e))?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(path)
}

/// Reads what [`write_assignments`] wrote.
pub fn read_assignments(
    drive: &PreparedDrive,
    method: &str,
) -> Result<Vec<ClipAssignment>, ExperimentError> {
    let path = drive.assignments_path(method);
    let file: AssignmentsFile = serde_json::from_slice(&std::fs::read(&path).map_err(io(&path))?)
        .map_err(|e| data(&path, e))?;
    Ok(file.assignments)
}

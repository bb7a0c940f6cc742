//! The drive simulator: the project's default data and its yardstick. With no Freiburg
//! recordings at hand, it writes a recording bundle that follows the public contract to the
//! letter (manifest, 44.1 kHz wheel audio, 2 Hz camera frames, TUM poses) and, beside it, the
//! ground truth the service never sees: the world's class raster, each clip's class and each
//! frame's dense BEV mask. Output depends only on the parameters: every random choice comes from
//! a ChaCha stream keyed by the seed and its purpose, and frames are seeded by their index.
//!
//! ```no_run
//! use terrasense::simulate::{simulate, Condition, SimParams};
//! let params = SimParams { seed: 1, minutes: 0.2, condition: Condition::Day, dense_gt: true, snr_db: 20.0, campus: 0, terrains: 5 };
//! let summary = simulate(&params, std::path::Path::new("/tmp/sim")).unwrap();
//! println!("{} frames, {} clips", summary.frames, summary.clips);
//! ```

pub mod campus;
pub mod doc_images;
pub mod drive;
pub mod gt;
pub mod render;
pub mod rng;
pub mod sound;
pub mod texture;
pub mod world;

use std::io::Write;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use crate::geometry::pose::TumError;
use crate::recording::clips::clip_spans;
use crate::recording::manifest::{
    AudioRef, CameraSpec, FramesRef, Manifest, PosesRef, RigidTransform, RobotSpec, FORMAT,
};

/// The five Freiburg terrain classes, by their ground-truth index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TerrainClass {
    Asphalt = 0,
    Grass = 1,
    Cobblestone = 2,
    ParkingLot = 3,
    Gravel = 4,
}

impl TerrainClass {
    pub const COUNT: usize = 5;
    pub const ALL: [TerrainClass; 5] = [
        TerrainClass::Asphalt,
        TerrainClass::Grass,
        TerrainClass::Cobblestone,
        TerrainClass::ParkingLot,
        TerrainClass::Gravel,
    ];

    pub fn from_index(index: u8) -> Option<Self> {
        Self::ALL.get(index as usize).copied()
    }

    pub fn name(self) -> &'static str {
        match self {
            TerrainClass::Asphalt => "asphalt",
            TerrainClass::Grass => "grass",
            TerrainClass::Cobblestone => "cobblestone",
            TerrainClass::ParkingLot => "parking_lot",
            TerrainClass::Gravel => "gravel",
        }
    }
}

/// Lighting of the drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Condition {
    Day,
    Dusk,
}

impl Condition {
    pub fn name(self) -> &'static str {
        match self {
            Condition::Day => "day",
            Condition::Dusk => "dusk",
        }
    }
}

/// What to simulate. Check with [`SimParams::validate`]; [`simulate`] does.
#[derive(Debug, Clone, PartialEq)]
pub struct SimParams {
    pub seed: u64,
    /// Length of the drive (of the audio), minutes.
    pub minutes: f64,
    pub condition: Condition,
    /// Write the dense BEV class mask of every frame.
    pub dense_gt: bool,
    /// Power of the wheel sound over the power of background and disturbances, dB.
    pub snr_db: f64,
    /// The look and sound of the terrain ([`campus::Campus::new`]); 0 is the home campus.
    pub campus: u64,
    /// How many terrain classes the world has, 3 to 5 ([`world::WorldMap::keep_terrains`]):
    /// fewer merge parking lots into asphalt, then gravel into cobblestone.
    pub terrains: usize,
}

/// Longest drive accepted: 2 hours.
pub const MAX_MINUTES: f64 = 120.0;
/// Camera frame rate.
pub const FRAME_RATE_HZ: f64 = 2.0;
/// Rate of the bundle's poses.
pub const POSE_RATE_HZ: f64 = 30.0;
/// Poses reach this far beyond the audio at both ends.
const POSE_MARGIN_S: f64 = 1.0;
/// Clip length of the contract's default dataset.
pub const CLIP_SECONDS: f64 = 0.5;

impl SimParams {
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.minutes.is_finite() && self.minutes > 0.0 && self.minutes <= MAX_MINUTES) {
            return Err(SimError::Param {
                field: "minutes",
                message: format!("must be in (0, {MAX_MINUTES}], found {}", self.minutes),
            });
        }
        // At least one frame and one clip.
        if self.minutes * 60.0 < CLIP_SECONDS.max(1.0 / FRAME_RATE_HZ) {
            return Err(SimError::Param {
                field: "minutes",
                message: "the drive must last at least 0.5 s".into(),
            });
        }
        if !world::TERRAIN_COUNTS.contains(&self.terrains) {
            return Err(SimError::Param {
                field: "terrains",
                message: format!(
                    "must be in {}..={}, found {}",
                    world::TERRAIN_COUNTS.start(),
                    world::TERRAIN_COUNTS.end(),
                    self.terrains
                ),
            });
        }
        if !(self.snr_db.is_finite() && (-40.0..=80.0).contains(&self.snr_db)) {
            return Err(SimError::Param {
                field: "snr_db",
                message: format!("must be between -40 and 80 dB, found {}", self.snr_db),
            });
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("invalid {field}: {message}")]
    Param {
        field: &'static str,
        message: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}: {source}")]
    Wav { path: PathBuf, source: hound::Error },
    #[error("trajectory: {0}")]
    Trajectory(#[from] TumError),
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("ground truth: {0}")]
    Gt(#[from] gt::GtError),
}

/// What a run wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SimSummary {
    pub start_time: f64,
    pub duration_s: f64,
    pub frames: usize,
    pub clips: usize,
    pub audio_samples: usize,
    pub poses: usize,
    /// Share of the drive's time on each class (under the contact point), by class index.
    pub class_time_share: [f64; TerrainClass::COUNT],
    /// Clips whose majority class differs from the previous clip's.
    pub clip_transitions: usize,
    pub bundle_dir: PathBuf,
    pub bundle_tar: PathBuf,
    pub gt_dir: PathBuf,
}

/// The contract's example calibration and robot, written into every bundle.
pub fn example_manifest(start_time: f64) -> Manifest {
    Manifest {
        format: FORMAT.to_string(),
        robot_id: "sim-obelix".to_string(),
        name: Some("terrasense simulated campus drive".to_string()),
        audio: AudioRef {
            file: "audio.wav".to_string(),
            start_time,
        },
        frames: FramesRef {
            index: "frames.csv".to_string(),
        },
        poses: PosesRef {
            file: "poses.tum".to_string(),
        },
        camera: CameraSpec {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
            distortion: Some([0.0; 5]),
            base_to_camera: RigidTransform {
                translation: [0.3, 0.0, 0.8],
                rotation_xyzw: [-0.612372, 0.612372, -0.353553, 0.353553],
            },
        },
        robot: RobotSpec {
            footprint_radius_m: Some(0.4),
            audio_contact_point: Some([0.0, 0.0]),
        },
        bev: Some(gt::CONTRACT_BEV),
    }
}

/// A realistic absolute clock: 1700000000 s plus up to a day, from the seed, in whole ms.
pub fn start_time(seed: u64) -> f64 {
    1_700_000_000.0 + (rng::sub_seed(seed, "clock", 0) % 86_400_000) as f64 / 1000.0
}

/// A timestamp as written in the bundle (microseconds), and read back, so that every file
/// carries the same value.
fn stamp(t: f64) -> f64 {
    format!("{t:.6}").parse().unwrap_or(t)
}

/// Frame timestamps (middle of exposure) at 2 Hz within the audio's span.
pub fn frame_times(start: f64, duration_s: f64) -> Vec<f64> {
    let n = (duration_s * FRAME_RATE_HZ).floor() as usize;
    (0..n)
        .map(|k| stamp(start + (k as f64 + 0.5) / FRAME_RATE_HZ))
        .collect()
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    std::fs::write(path, bytes).map_err(|source| SimError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn create_dir(path: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(path).map_err(|source| SimError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Removes a folder this simulator owns (frames, masks) so no file of an earlier run remains.
fn clear_dir(path: &Path) -> Result<(), SimError> {
    match std::fs::remove_dir_all(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(SimError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// Runs the simulation and writes `out_dir/bundle/`, `out_dir/bundle.tar` and `out_dir/gt/`.
pub fn simulate(params: &SimParams, out_dir: &Path) -> Result<SimSummary, SimError> {
    params.validate()?;
    let bundle_dir = out_dir.join("bundle");
    let gt_dir = out_dir.join("gt");
    clear_dir(&bundle_dir.join("frames"))?;
    clear_dir(&gt_dir.join("masks"))?;
    create_dir(&bundle_dir.join("frames"))?;
    create_dir(&gt_dir)?;

    let t0 = start_time(params.seed);
    let duration_s = params.minutes * 60.0;
    let n_samples = (duration_s * sound::SAMPLE_RATE_HZ as f64).round() as usize;
    let manifest = example_manifest(t0);
    let camera = manifest.camera_model();
    let contact_point = manifest.robot.audio_contact_point();

    let world = world::generate(params.seed).keep_terrains(params.terrains);
    let drive = drive::simulate_drive(
        &world,
        params.seed,
        t0 - POSE_MARGIN_S,
        t0 + duration_s + POSE_MARGIN_S,
    );
    let poses = drive::slam_trajectory(
        &drive,
        params.seed,
        POSE_RATE_HZ,
        t0 - POSE_MARGIN_S,
        t0 + duration_s + POSE_MARGIN_S,
    )?;
    let times = frame_times(t0, duration_s);

    // Frames and audio are independent: render on the pool while the audio is synthesised.
    let setup = render::RenderSetup::new(&camera);
    let fields = render::fields_for(&world);
    let campus = campus::Campus::new(params.campus);
    let (frames_result, samples) = rayon::join(
        || {
            times.par_iter().enumerate().try_for_each(|(k, &t)| {
                let state = drive.state_at(t);
                let salt = rng::sub_seed(params.seed, "frame", k as u64) as u32;
                let img = render::render_frame(
                    &world,
                    &fields,
                    &setup,
                    &state,
                    params.condition,
                    render::Shading::Textured(campus),
                    salt,
                );
                let path = bundle_dir.join(frame_file(k));
                let jpeg = render::encode_jpeg(&img).map_err(|source| SimError::Image {
                    path: path.clone(),
                    source,
                })?;
                write_file(&path, &jpeg)
            })
        },
        || sound::synthesize(&world, &drive, params, t0, n_samples, contact_point),
    );
    frames_result?;
    write_wav(&bundle_dir.join("audio.wav"), &samples)?;
    drop(samples);

    let mut frames_csv = String::from("timestamp,file\n");
    for (k, t) in times.iter().enumerate() {
        frames_csv.push_str(&format!("{t:.6},{}\n", frame_file(k)));
    }
    write_file(&bundle_dir.join("frames.csv"), frames_csv.as_bytes())?;
    write_file(&bundle_dir.join("poses.tum"), poses.to_tum().as_bytes())?;
    write_json(&bundle_dir.join("recording.json"), &manifest)?;

    let bundle_tar = out_dir.join("bundle.tar");
    let mut tar_files = vec![
        "audio.wav".to_string(),
        "frames.csv".to_string(),
        "poses.tum".to_string(),
        "recording.json".to_string(),
    ];
    tar_files.extend((0..times.len()).map(frame_file));
    tar_files.sort();
    write_tar(&bundle_dir, &tar_files, &bundle_tar)?;

    let spans = clip_spans(t0, sound::SAMPLE_RATE_HZ, n_samples, CLIP_SECONDS);
    let clips: Vec<gt::GtClip> = spans
        .iter()
        .map(|s| gt::clip_truth(&world, &drive, contact_point, s))
        .collect();
    write_ground_truth(params, &manifest, &world, &drive, &times, &clips, &gt_dir)?;

    let mut class_time = [0.0f64; TerrainClass::COUNT];
    for s in drive
        .states
        .iter()
        .filter(|s| s.t >= t0 && s.t < t0 + duration_s)
    {
        let (x, y) = s.base_to_world(contact_point[0], contact_point[1]);
        class_time[world.class_at(x, y) as usize] += 1.0;
    }
    let total: f64 = class_time.iter().sum::<f64>().max(1.0);
    Ok(SimSummary {
        start_time: t0,
        duration_s,
        frames: times.len(),
        clips: clips.len(),
        audio_samples: n_samples,
        poses: poses.poses().len(),
        class_time_share: class_time.map(|c| c / total),
        clip_transitions: clips
            .windows(2)
            .filter(|w| w[0].class != w[1].class)
            .count(),
        bundle_dir,
        bundle_tar,
        gt_dir,
    })
}

/// `frames/000123.jpg`.
pub fn frame_file(index: usize) -> String {
    format!("frames/{index:06}.jpg")
}

fn write_wav(path: &Path, samples: &[i16]) -> Result<(), SimError> {
    let wav_err = |source| SimError::Wav {
        path: path.to_path_buf(),
        source,
    };
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: sound::SAMPLE_RATE_HZ,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut writer = hound::WavWriter::create(path, spec).map_err(wav_err)?;
    let mut i16_writer = writer.get_i16_writer(samples.len() as u32);
    for &s in samples {
        i16_writer.write_sample(s);
    }
    i16_writer.flush().map_err(wav_err)?;
    writer.finalize().map_err(wav_err)
}

/// A tar of `files` (paths relative to `root`, in the given order) with fixed metadata, so
/// that the archive is byte-identical for identical files.
fn write_tar(root: &Path, files: &[String], out: &Path) -> Result<(), SimError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SimError::Io { path, source }
    };
    let file = std::fs::File::create(out).map_err(io(out))?;
    let mut builder = tar::Builder::new(std::io::BufWriter::new(file));
    builder.mode(tar::HeaderMode::Deterministic);
    for name in files {
        let path = root.join(name);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        let mut header = tar::Header::new_ustar();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_mtime(1_700_000_000);
        header.set_uid(0);
        header.set_gid(0);
        header.set_entry_type(tar::EntryType::Regular);
        builder
            .append_data(&mut header, name, bytes.as_slice())
            .map_err(io(out))?;
    }
    let mut writer = builder.into_inner().map_err(io(out))?;
    writer.flush().map_err(io(out))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), SimError> {
    let bytes = serde_json::to_vec_pretty(value).map_err(|source| SimError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    write_file(path, &bytes)
}

fn write_ground_truth(
    params: &SimParams,
    manifest: &Manifest,
    world: &world::WorldMap,
    drive: &drive::Drive,
    times: &[f64],
    clips: &[gt::GtClip],
    gt_dir: &Path,
) -> Result<(), SimError> {
    let bev = manifest.bev.unwrap_or(gt::CONTRACT_BEV);
    write_json(
        &gt_dir.join("meta.json"),
        &gt::GtMeta {
            format: gt::GT_FORMAT.to_string(),
            seed: params.seed,
            minutes: params.minutes,
            condition: params.condition.name().to_string(),
            snr_db: params.snr_db,
            campus: params.campus,
            terrains: params.terrains,
            classes: TerrainClass::ALL
                .iter()
                .map(|c| c.name().to_string())
                .collect(),
            clip_seconds: CLIP_SECONDS,
            bev,
            dense_gt: params.dense_gt,
        },
    )?;
    write_json(
        &gt_dir.join("world.json"),
        &gt::GtWorld {
            resolution: world.resolution,
            origin: world.origin,
            width: world.width,
            height: world.height,
        },
    )?;
    let png_path = gt_dir.join("world.png");
    let png = gt::grey_png(world.width, world.height, &world.cells).map_err(|source| {
        SimError::Image {
            path: png_path.clone(),
            source,
        }
    })?;
    write_file(&png_path, &png)?;

    let csv_path = gt_dir.join("clips.csv");
    let csv = gt::to_csv(clips).map_err(|source| SimError::Csv {
        path: csv_path.clone(),
        source,
    })?;
    write_file(&csv_path, &csv)?;

    let frames: Vec<gt::GtFrame> = times
        .iter()
        .enumerate()
        .map(|(k, &t)| gt::GtFrame {
            frame_index: k,
            timestamp: t,
            mask: if params.dense_gt {
                format!("masks/{k:06}.png")
            } else {
                String::new()
            },
        })
        .collect();
    let csv_path = gt_dir.join("frames.csv");
    let csv = gt::to_csv(&frames).map_err(|source| SimError::Csv {
        path: csv_path.clone(),
        source,
    })?;
    write_file(&csv_path, &csv)?;

    if params.dense_gt {
        create_dir(&gt_dir.join("masks"))?;
        let visible = bev.pixel_lookup(&manifest.camera_model());
        frames.par_iter().try_for_each(|f| {
            let mask = gt::dense_mask(world, &bev, &visible, &drive.state_at(f.timestamp));
            let path = gt_dir.join(&f.mask);
            let png = gt::grey_png(bev.width(), bev.height(), &mask).map_err(|source| {
                SimError::Image {
                    path: path.clone(),
                    source,
                }
            })?;
            write_file(&path, &png)
        })?;
    }
    // The true motion, for evaluations that need the robot's real path.
    let true_path = drive.true_trajectory(POSE_RATE_HZ)?;
    write_file(
        &gt_dir.join("poses_true.tum"),
        true_path.to_tum().as_bytes(),
    )
}

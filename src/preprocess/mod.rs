//! Preprocessing: everything the learning stages read from one stored recording (paper
//! §III-B to §III-D): clips and their log-power spectrograms, each clip's ground point, the
//! frames warped to bird's-eye views, the robot path in each view with the clip of every path
//! cell (the weak labels), and the terrain patch under each clip.
//!
//! It reads the bundle's files from disk and writes an artifact folder (layout in
//! [`artifacts`]); it knows nothing of the store or the queue.

pub mod artifacts;
pub mod views;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use image::RgbImage;
use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::audio::{decode_wav, Spectrogram, Stft, StftParams, StftParamsError, WavError};
use crate::geometry::path::{rasterise_path, ClipTimeline, ContactSample};
use crate::geometry::{BevGrid, Pose, Trajectory, TumError};
use crate::recording::{clip_spans, Manifest};
use crate::vision::patches::VisibilityIndex;
use crate::vision::{choose_patch, BevWarp, PatchWindow};

pub use artifacts::{ArtifactManifest, Artifacts, ClipRecord, FrameRecord, ARTIFACT_FORMAT};

/// Parameters of the stage; their JSON (canonical, with defaults filled) keys reuse.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreprocessParams {
    /// Clip length L of the contract's clip rule, seconds.
    pub clip_seconds: f64,
    pub stft: StftParams,
    /// Side of the square terrain patch under each clip's ground point, metres.
    pub patch_side_m: f64,
    /// Rate at which the contact point's trajectory is sampled for the path, Hz.
    pub path_sample_hz: f64,
}

impl Default for PreprocessParams {
    fn default() -> Self {
        Self {
            clip_seconds: 0.5,
            stft: StftParams::default(),
            patch_side_m: 1.0,
            path_sample_hz: 20.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamsError {
    #[error("clip_seconds must be between 0.05 and 10 s, found {0}")]
    ClipSeconds(f64),
    #[error("patch_side_m must be between 0.1 and 5 m, found {0}")]
    PatchSide(f64),
    #[error("path_sample_hz must be between 1 and 1000, found {0}")]
    PathSampleHz(f64),
    #[error("stft: {0}")]
    Stft(#[from] StftParamsError),
}

impl PreprocessParams {
    pub fn validate(&self) -> Result<(), ParamsError> {
        if !(0.05..=10.0).contains(&self.clip_seconds) {
            return Err(ParamsError::ClipSeconds(self.clip_seconds));
        }
        if !(0.1..=5.0).contains(&self.patch_side_m) {
            return Err(ParamsError::PatchSide(self.patch_side_m));
        }
        if !(1.0..=1000.0).contains(&self.path_sample_hz) {
            return Err(ParamsError::PathSampleHz(self.path_sample_hz));
        }
        self.stft.validate()?;
        Ok(())
    }
}

/// One camera frame of the bundle.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFile {
    pub index: usize,
    pub timestamp: f64,
    pub path: PathBuf,
}

/// A stored recording's files on disk, as the stage reads them.
#[derive(Debug, Clone)]
pub struct RecordingInput {
    pub manifest: Manifest,
    /// The grid in force (the manifest's or the derived one).
    pub bev: BevGrid,
    pub audio_path: PathBuf,
    pub poses_path: PathBuf,
    pub frames: Vec<FrameFile>,
}

#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    #[error("invalid parameters: {0}")]
    Params(#[from] ParamsError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Wav { path: String, source: WavError },
    #[error("{path}: {source}")]
    Poses { path: String, source: TumError },
    #[error("{path}: cannot decode image: {message}")]
    Image { path: String, message: String },
    #[error("{path}: cannot encode image: {message}")]
    Encode { path: String, message: String },
    #[error("frame {index}: {message}")]
    Frame { index: usize, message: String },
    #[error("cancelled")]
    Cancelled,
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> PreprocessError + '_ {
    move |source| PreprocessError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Progress and cancellation, as the job runner provides them.
pub trait Progress: Sync {
    /// `fraction` in [0, 1] of the whole stage; `stage` a short name.
    fn report(&self, fraction: f64, stage: &str);
    fn cancelled(&self) -> bool;
}

/// For callers that need neither.
pub struct Silent;

impl Progress for Silent {
    fn report(&self, _: f64, _: &str) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// Runs the stage on one recording and writes the artifact folder `out_dir` (created; should
/// be empty). Returns the artifact manifest it wrote.
pub fn preprocess(
    input: &RecordingInput,
    params: &PreprocessParams,
    out_dir: &Path,
    progress: &dyn Progress,
) -> Result<ArtifactManifest, PreprocessError> {
    params.validate()?;
    let poses_text =
        std::fs::read_to_string(&input.poses_path).map_err(io_error(&input.poses_path))?;
    let trajectory =
        Trajectory::parse_tum(&poses_text).map_err(|source| PreprocessError::Poses {
            path: input.poses_path.display().to_string(),
            source,
        })?;
    let writer = artifacts::ArtifactWriter::create(out_dir)?;

    progress.report(0.0, "audio");
    let audio = AudioStage::run(input, params, &trajectory)?;
    writer.write_spectrograms(&audio.spectrograms)?;
    let mut clips = audio.clips;
    check_cancel(progress)?;

    progress.report(0.1, "geometry");
    let camera = input.manifest.camera_model();
    let warp = BevWarp::new(&input.bev, &camera);
    let visible = warp.visibility();
    let mut frames: Vec<FrameRecord> = input
        .frames
        .iter()
        .map(|f| FrameRecord {
            index: f.index,
            timestamp: f.timestamp,
            kept: trajectory.covers(f.timestamp),
            labelled_cells: 0,
            patches: Vec::new(),
        })
        .collect();
    let kept_frames: Vec<KeptFrame> = frames
        .iter()
        .filter(|f| f.kept)
        .filter_map(|f| {
            trajectory.pose_at(f.timestamp).map(|pose| KeptFrame {
                index: f.index,
                t: f.timestamp,
                pose,
            })
        })
        .collect();
    let camera_xy = (
        camera.base_to_camera.translation.x,
        camera.base_to_camera.translation.y,
    );
    assign_patches(
        &mut clips,
        &kept_frames,
        &input.bev,
        &VisibilityIndex::new(&visible, warp.width(), warp.height()),
        camera_xy,
        params.patch_side_m,
    );
    let path = PathContext {
        grid: input.bev,
        samples: contact_samples(
            &trajectory,
            input.manifest.robot.audio_contact_point(),
            params.path_sample_hz,
        ),
        timeline: ClipTimeline {
            start_time: input.manifest.audio.start_time,
            clip_seconds: params.clip_seconds,
            kept: clips.iter().map(|c| c.kept).collect(),
        },
        radius_m: input.manifest.robot.footprint_radius_m(),
        visible,
    };
    check_cancel(progress)?;

    progress.report(0.15, "frames");
    let done = AtomicUsize::new(0);
    let total = kept_frames.len().max(1);
    let outcomes: Vec<Result<FrameOutcome, PreprocessError>> = kept_frames
        .par_iter()
        .map(|kept| {
            check_cancel(progress)?;
            let outcome = process_frame(input, kept, &warp, &path, &clips, &writer)?;
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress.report(0.15 + 0.85 * n as f64 / total as f64, "frames");
            Ok(outcome)
        })
        .collect();
    for outcome in outcomes {
        let outcome = outcome?;
        frames[outcome.index].labelled_cells = outcome.labelled_cells;
        frames[outcome.index].patches = outcome.patch_clips;
    }
    writer.write_visibility(&path.visible, warp.width(), warp.height())?;
    let manifest = ArtifactManifest::new(
        params,
        input.bev,
        audio.shape,
        audio.sample_rate,
        &clips,
        &frames,
    );
    writer.finish(&manifest, &clips, &frames)?;
    progress.report(1.0, "done");
    Ok(manifest)
}

fn check_cancel(progress: &dyn Progress) -> Result<(), PreprocessError> {
    if progress.cancelled() {
        Err(PreprocessError::Cancelled)
    } else {
        Ok(())
    }
}

/// Clips by the contract's rule, kept when inside the trajectory, with their spectrograms.
struct AudioStage {
    clips: Vec<ClipRecord>,
    spectrograms: Vec<Spectrogram>,
    shape: (usize, usize),
    sample_rate: u32,
}

impl AudioStage {
    fn run(
        input: &RecordingInput,
        params: &PreprocessParams,
        trajectory: &Trajectory,
    ) -> Result<Self, PreprocessError> {
        let audio_file =
            std::fs::File::open(&input.audio_path).map_err(io_error(&input.audio_path))?;
        let audio = decode_wav(std::io::BufReader::new(audio_file)).map_err(|source| {
            PreprocessError::Wav {
                path: input.audio_path.display().to_string(),
                source,
            }
        })?;
        let contact = input.manifest.robot.audio_contact_point();
        let spans = clip_spans(
            input.manifest.audio.start_time,
            audio.sample_rate,
            audio.samples.len(),
            params.clip_seconds,
        );
        let (t_first, t_last) = (trajectory.start_time(), trajectory.end_time());
        let stft = Stft::new(&params.stft, audio.sample_rate).map_err(ParamsError::from)?;
        let kept_spans: Vec<_> = spans.iter().filter(|s| s.within(t_first, t_last)).collect();
        let spectrograms: Vec<Spectrogram> = kept_spans
            .par_iter()
            .map(|span| {
                stft.log_power(
                    &audio.samples[span.first_sample..span.first_sample + span.num_samples],
                )
            })
            .collect();
        let mut clips: Vec<ClipRecord> = spans
            .iter()
            .map(|span| ClipRecord {
                index: span.index,
                t_start: span.t_start,
                t_end: span.t_end,
                kept: false,
                ground: None,
                patch: None,
                spectrogram: None,
                speed_m_s: None,
            })
            .collect();
        for (slot, span) in kept_spans.iter().enumerate() {
            let clip = &mut clips[span.index];
            clip.kept = true;
            clip.spectrogram = Some(slot);
            clip.ground = contact_in_world(trajectory, span.t_mid(), contact);
            clip.speed_m_s = mean_speed_m_s(trajectory, span.t_start, span.t_end);
        }
        let shape = spectrograms
            .first()
            .map(|s| (s.bands, s.frames))
            .unwrap_or((params.stft.num_bands(), 0));
        Ok(Self {
            clips,
            spectrograms,
            shape,
            sample_rate: audio.sample_rate,
        })
    }
}

/// A frame inside the trajectory's span, with its pose.
struct KeptFrame {
    index: usize,
    t: f64,
    pose: Pose,
}

/// What every frame's path rasterisation shares.
struct PathContext {
    grid: BevGrid,
    samples: Vec<ContactSample>,
    timeline: ClipTimeline,
    radius_m: f64,
    visible: Vec<bool>,
}

struct FrameOutcome {
    index: usize,
    labelled_cells: usize,
    patch_clips: Vec<usize>,
}

/// Picks each kept clip's patch window (geometry only; the pixels are cut per frame).
fn assign_patches(
    clips: &mut [ClipRecord],
    frames: &[KeptFrame],
    grid: &BevGrid,
    visibility: &VisibilityIndex,
    camera_xy: (f64, f64),
    side_m: f64,
) {
    let frame_poses: Vec<(f64, Pose)> = frames.iter().map(|f| (f.t, f.pose)).collect();
    for clip in clips.iter_mut() {
        if let Some([x, y]) = clip.ground {
            let t_mid = 0.5 * (clip.t_start + clip.t_end);
            clip.patch = choose_patch(
                grid,
                visibility,
                camera_xy,
                &frame_poses,
                (x, y),
                t_mid,
                side_m,
            )
            .map(|w| PatchWindow {
                frame: frames[w.frame].index,
                ..w
            });
        }
    }
}

/// Warps one frame, rasterises its path labels and cuts the patches it was chosen for.
fn process_frame(
    input: &RecordingInput,
    kept: &KeptFrame,
    warp: &BevWarp,
    path: &PathContext,
    clips: &[ClipRecord],
    writer: &artifacts::ArtifactWriter,
) -> Result<FrameOutcome, PreprocessError> {
    let camera = &input.manifest.camera;
    let image = decode_frame(&input.frames[kept.index].path, camera.width, camera.height)?;
    let bev = warp.warp(&image).map_err(|e| PreprocessError::Frame {
        index: kept.index,
        message: e.to_string(),
    })?;
    let labels = rasterise_path(
        &path.grid,
        kept.t,
        &kept.pose,
        &path.samples,
        &path.timeline,
        path.radius_m,
        &path.visible,
    );
    writer.write_frame(kept.index, &bev.rgb, &labels)?;
    let mut patch_clips = Vec::new();
    for clip in clips {
        if let Some(window) = clip.patch.filter(|w| w.frame == kept.index) {
            writer.write_patch(clip.index, &bev.rgb, &window)?;
            patch_clips.push(clip.index);
        }
    }
    Ok(FrameOutcome {
        index: kept.index,
        labelled_cells: labels.labelled_cells(),
        patch_clips,
    })
}

/// The contact point in `world` at time t.
fn contact_in_world(trajectory: &Trajectory, t: f64, contact: [f64; 2]) -> Option<[f64; 2]> {
    let p = trajectory
        .pose_at(t)?
        .transform_point(&Point3::new(contact[0], contact[1], 0.0));
    Some([p.x, p.y])
}

/// Distance the base travelled from `t0` to `t1` over the time taken, sampled every
/// 0.1 s so that a turn within the clip is not cut short.
fn mean_speed_m_s(trajectory: &Trajectory, t0: f64, t1: f64) -> Option<f64> {
    const STEP_S: f64 = 0.1;
    let duration = t1 - t0;
    if duration <= 0.0 {
        return None;
    }
    let steps = (duration / STEP_S).ceil().max(1.0) as usize;
    let mut previous = trajectory.pose_at(t0)?.translation.vector;
    let mut distance = 0.0;
    for k in 1..=steps {
        let here = trajectory
            .pose_at(t0 + duration * k as f64 / steps as f64)?
            .translation
            .vector;
        distance += (here - previous).xy().norm();
        previous = here;
    }
    Some(distance / duration)
}

/// The contact point's trajectory at `rate_hz` over the trajectory's span (and its last pose).
fn contact_samples(trajectory: &Trajectory, contact: [f64; 2], rate_hz: f64) -> Vec<ContactSample> {
    let (t0, t1) = (trajectory.start_time(), trajectory.end_time());
    let n = ((t1 - t0) * rate_hz).floor() as usize;
    (0..=n)
        .map(|k| t0 + k as f64 / rate_hz)
        .chain(std::iter::once(t1))
        .filter_map(|t| {
            contact_in_world(trajectory, t, contact).map(|[x, y]| ContactSample { t, x, y })
        })
        .collect()
}

/// Decodes a frame with explicit size limits and checks it against the camera.
/// Decodes a camera image, refusing one larger than the camera's `width` × `height` before
/// allocating it.
pub fn decode_frame(path: &Path, width: u32, height: u32) -> Result<RgbImage, PreprocessError> {
    let image_error = |message: String| PreprocessError::Image {
        path: path.display().to_string(),
        message,
    };
    let mut reader = image::ImageReader::open(path)
        .map_err(io_error(path))?
        .with_guessed_format()
        .map_err(io_error(path))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| image_error(e.to_string()))?
        .into_rgb8();
    if image.dimensions() != (width, height) {
        return Err(image_error(format!(
            "is {}x{}, the camera is {width}x{height}",
            image.width(),
            image.height()
        )));
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::pose_from_xyzw;
    use crate::geometry::BevCell;
    use crate::recording::manifest::tests::EXAMPLE;

    /// A 6 s straight drive along world x at 1 m/s: poses at 20 Hz from t = 0, 8 kHz audio
    /// from t = 0, frames at 2 Hz painted by the ground they see (red where world x < 3 m).
    fn fixture(dir: &Path) -> RecordingInput {
        let mut manifest = Manifest::parse(EXAMPLE.as_bytes()).unwrap();
        manifest.audio.start_time = 0.0;
        manifest.camera.width = 64;
        manifest.camera.height = 48;
        (
            manifest.camera.fx,
            manifest.camera.fy,
            manifest.camera.cx,
            manifest.camera.cy,
        ) = (50.0, 50.0, 31.5, 23.5);
        let bev = BevGrid {
            x_min_m: 1.0,
            x_max_m: 4.0,
            y_min_m: -1.0,
            y_max_m: 1.0,
            resolution_m: 0.05,
        };
        let pose_at = |t: f64| pose_from_xyzw([t, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).unwrap();
        let tum: String = (0..=120)
            .map(|k| format!("{} {} 0 0 0 0 0 1\n", k as f64 * 0.05, k as f64 * 0.05))
            .collect();
        std::fs::write(dir.join("poses.tum"), tum).unwrap();
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 8_000,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let mut wav = hound::WavWriter::create(dir.join("audio.wav"), spec).unwrap();
        for i in 0..48_000u32 {
            wav.write_sample(((i.wrapping_mul(2_654_435_761) >> 20) as i16).wrapping_sub(2048))
                .unwrap();
        }
        wav.finalize().unwrap();
        let camera = manifest.camera_model();
        let frames = (0..12)
            .map(|k| {
                let t = k as f64 * 0.5;
                let pose = pose_at(t);
                let img = RgbImage::from_fn(64, 48, |u, v| {
                    match camera.pixel_to_ground(u as f64, v as f64) {
                        Some(g) if (pose * g).x < 3.0 => image::Rgb([255, 0, 0]),
                        _ => image::Rgb([0, 0, 255]),
                    }
                });
                let path = dir.join(format!("{k:06}.png"));
                img.save(&path).unwrap();
                FrameFile {
                    index: k,
                    timestamp: t,
                    path,
                }
            })
            .collect();
        RecordingInput {
            manifest,
            bev,
            audio_path: dir.join("audio.wav"),
            poses_path: dir.join("poses.tum"),
            frames,
        }
    }

    #[test]
    fn a_straight_drive_preprocesses_consistently() {
        let dir = tempfile::tempdir().unwrap();
        let input = fixture(dir.path());
        let out = dir.path().join("artifacts");
        let manifest = preprocess(&input, &PreprocessParams::default(), &out, &Silent).unwrap();
        assert_eq!(
            (manifest.clips, manifest.clips_kept, manifest.frames_kept),
            (12, 12, 12)
        );
        assert_eq!(
            (manifest.spectrogram_bands, manifest.spectrogram_frames),
            (513, 42)
        );
        let artifacts = Artifacts::open(&out).unwrap();
        let spectrograms = artifacts.spectrograms().unwrap();
        assert_eq!(spectrograms.len(), 12);
        let stored = artifacts.band_moments().unwrap().stats().unwrap();
        assert_eq!(stored, crate::audio::NormStats::fit(&spectrograms).unwrap());
        // Clip 9's ground is x = 4.75; a patch 1 m wide must lie in x ∈ [1, 4] of an earlier frame.
        let clip = &artifacts.clips[9];
        assert!((clip.ground.unwrap()[0] - 4.75).abs() < 1e-9);
        let window = clip.patch.expect("a patch for clip 9");
        let frame_t = artifacts.frames[window.frame].timestamp;
        assert!(
            frame_t < 4.75 && 4.75 - frame_t >= 1.5 && 4.75 - frame_t <= 3.5,
            "frame at {frame_t}"
        );
        // The first clips' ground was never seen before the wheel reached it.
        assert!(artifacts.clips[0].patch.is_none());
        // Frame 0 (t = 0 at x = 0): the path cell at x = 2.475 was driven over during clip 4.
        let labels = artifacts.labels(0).unwrap();
        let grid = input.bev;
        let cell = grid.cell_at(2.475, 0.0).unwrap();
        assert_eq!(labels[cell.row * grid.width() + cell.col], 4);
        assert_eq!(
            labels[BevCell { row: 0, col: 0 }.row],
            crate::geometry::path::NO_CLIP,
            "off the path"
        );
        // The BEV image shows red before x = 3 m and blue after, as painted.
        let bev = image::open(artifacts.bev_path(0)).unwrap().into_rgb8();
        let near = grid.cell_at(2.0, 0.0).unwrap();
        let far = grid.cell_at(3.5, 0.0).unwrap();
        assert_eq!(
            bev.get_pixel(near.col as u32, near.row as u32).0,
            [255, 0, 0]
        );
        assert_eq!(bev.get_pixel(far.col as u32, far.row as u32).0, [0, 0, 255]);
    }

    #[test]
    fn views_draw_the_path_and_the_spectrogram() {
        let dir = tempfile::tempdir().unwrap();
        let input = fixture(dir.path());
        let plain = views::frame_bev(&input, 0, 0.5, false).unwrap();
        let overlay = views::frame_bev(&input, 0, 0.5, true).unwrap();
        let grid = input.bev;
        let on_path = grid.cell_at(2.0, 0.0).unwrap();
        let off_path = grid.cell_at(2.0, 0.8).unwrap();
        let px = |img: &RgbImage, c: crate::geometry::BevCell| {
            img.get_pixel(c.col as u32, c.row as u32).0
        };
        assert_ne!(px(&plain, on_path), px(&overlay, on_path));
        assert_eq!(px(&plain, off_path), px(&overlay, off_path));
        assert!(matches!(
            views::frame_bev(&input, 99, 0.5, false),
            Err(views::ViewError::NoSuchFrame {
                index: 99,
                count: 12
            })
        ));
        let s = views::clip_spectrogram(&input, 3, 0.5, &StftParams::default()).unwrap();
        assert_eq!((s.bands, s.frames), (513, 42));
        // The same clip as the full stage computes it.
        let out = dir.path().join("a");
        preprocess(&input, &PreprocessParams::default(), &out, &Silent).unwrap();
        let all = Artifacts::open(&out).unwrap().spectrograms().unwrap();
        assert!(all[3]
            .data
            .iter()
            .zip(&s.data)
            .all(|(a, b)| (a - b).abs() < 1e-4));
        assert_eq!(views::spectrogram_image(&s).dimensions(), (42, 513));
        assert!(matches!(
            views::clip_spectrogram(&input, 12, 0.5, &StftParams::default()),
            Err(views::ViewError::NoSuchClip {
                index: 12,
                count: 12
            })
        ));
    }
}

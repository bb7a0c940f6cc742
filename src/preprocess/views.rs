//! Pictures for people: a frame's bird's-eye view with the robot path colored by clip, a
//! clip's spectrogram and its terrain patch. Computed on demand from the recording's files
//! (cheap: one frame, one clip), so they work before or without a preprocessing job.

use image::{Rgb, RgbImage};

use super::{
    contact_in_world, contact_samples, decode_frame, io_error, ParamsError, PreprocessError,
    RecordingInput,
};
use crate::audio::{
    wav::{check_spec, read_mono},
    Spectrogram, Stft, StftParams,
};
use crate::geometry::path::{rasterise_path, ClipTimeline, NO_CLIP};
use crate::geometry::{Pose, Trajectory};
use crate::recording::{clip_spans, ClipSpan};
use crate::vision::{choose_patch, BevImage, BevWarp, GroundColor, PatchWindow, VisibilityIndex};

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("frame {index} does not exist (the recording has {count})")]
    NoSuchFrame { index: usize, count: usize },
    #[error("frame {0} lies outside the trajectory's time span")]
    FrameSkipped(usize),
    #[error("clip {index} does not exist (the recording has {count})")]
    NoSuchClip { index: usize, count: usize },
    #[error("no frame saw the ground of clip {0} whole before the wheel reached it")]
    NoPatch(usize),
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
}

fn load_trajectory(input: &RecordingInput) -> Result<Trajectory, PreprocessError> {
    let text = std::fs::read_to_string(&input.poses_path).map_err(io_error(&input.poses_path))?;
    Trajectory::parse_tum(&text).map_err(|source| PreprocessError::Poses {
        path: input.poses_path.display().to_string(),
        source,
    })
}

fn wav_reader(
    input: &RecordingInput,
) -> Result<hound::WavReader<std::io::BufReader<std::fs::File>>, PreprocessError> {
    let path = &input.audio_path;
    let wav_error = |source| PreprocessError::Wav {
        path: path.display().to_string(),
        source,
    };
    let reader = hound::WavReader::open(path)
        .map_err(|e| wav_error(crate::audio::WavError::Header(e.to_string())))?;
    check_spec(reader.spec()).map_err(wav_error)?;
    Ok(reader)
}

/// The robot's path in `world`: (t, x, y) of `base_link` at most `max_points` poses of the
/// trajectory, evenly spread and always with both ends, for drawing it on a map.
pub fn robot_path(input: &RecordingInput, max_points: usize) -> Result<Vec<[f64; 3]>, ViewError> {
    let trajectory = load_trajectory(input)?;
    let poses = trajectory.poses();
    let step = poses.len().div_ceil(max_points.max(2) - 1).max(1);
    let mut path: Vec<[f64; 3]> = poses
        .iter()
        .step_by(step)
        .map(|p| [p.t, p.pose.translation.x, p.pose.translation.y])
        .collect();
    if let Some(last) = poses.last() {
        if (poses.len() - 1) % step != 0 {
            path.push([last.t, last.pose.translation.x, last.pose.translation.y]);
        }
    }
    Ok(path)
}

/// A frame warped into its recording's BEV grid, with the cells it sees; needs no pose, so
/// it works for frames outside the trajectory's span too.
pub fn warp_frame(input: &RecordingInput, frame_index: usize) -> Result<BevImage, ViewError> {
    let frame = input
        .frames
        .get(frame_index)
        .ok_or(ViewError::NoSuchFrame {
            index: frame_index,
            count: input.frames.len(),
        })?;
    let camera = input.manifest.camera_model();
    let image = decode_frame(&frame.path, camera.width, camera.height)?;
    BevWarp::new(&input.bev, &camera).warp(&image).map_err(|e| {
        ViewError::Preprocess(PreprocessError::Frame {
            index: frame_index,
            message: e.to_string(),
        })
    })
}

/// Frames a recording's ground color is measured on: evenly spaced over the drive, enough
/// for a stable mean (the ground of 64 frames is over a million pixels) and cheap to warp.
pub const GROUND_COLOR_FRAMES: usize = 64;

/// Up to `max_frames` evenly spaced frames of a recording warped into its BEV grid: the
/// ground its color constancy is measured on ([`crate::vision::color`]).
pub fn recording_ground_sample(
    input: &RecordingInput,
    max_frames: usize,
) -> Result<Vec<BevImage>, ViewError> {
    let n = input.frames.len();
    let take = max_frames.min(n);
    let camera = input.manifest.camera_model();
    let warp = BevWarp::new(&input.bev, &camera);
    (0..take)
        .map(|k| {
            let index = k * n / take;
            let image = decode_frame(&input.frames[index].path, camera.width, camera.height)?;
            warp.warp(&image).map_err(|e| {
                ViewError::Preprocess(PreprocessError::Frame {
                    index,
                    message: e.to_string(),
                })
            })
        })
        .collect()
}

/// The mean color of the ground a recording sees, over up to `max_frames` evenly spaced
/// frames (gray-world color constancy, [`crate::vision::color`]).
pub fn recording_ground_color(
    input: &RecordingInput,
    max_frames: usize,
) -> Result<GroundColor, ViewError> {
    let mut color = GroundColor::default();
    for bev in recording_ground_sample(input, max_frames)? {
        color.add(&bev.rgb, &bev.visible);
    }
    Ok(color)
}

/// The frame warped into its BEV grid; with `overlay_path`, path cells are tinted by the
/// color of their clip (consecutive clips get well-separated hues).
pub fn frame_bev(
    input: &RecordingInput,
    frame_index: usize,
    clip_seconds: f64,
    overlay_path: bool,
) -> Result<RgbImage, ViewError> {
    let frame = input
        .frames
        .get(frame_index)
        .ok_or(ViewError::NoSuchFrame {
            index: frame_index,
            count: input.frames.len(),
        })?;
    let trajectory = load_trajectory(input)?;
    let pose = trajectory
        .pose_at(frame.timestamp)
        .ok_or(ViewError::FrameSkipped(frame_index))?;
    let camera = input.manifest.camera_model();
    let image = decode_frame(&frame.path, camera.width, camera.height)?;
    let warp = BevWarp::new(&input.bev, &camera);
    let mut bev = warp.warp(&image).map_err(|e| PreprocessError::Frame {
        index: frame_index,
        message: e.to_string(),
    })?;
    if overlay_path {
        let reader = wav_reader(input)?;
        let spec = reader.spec();
        let total = reader.duration() as usize;
        let spans = clip_spans(
            input.manifest.audio.start_time,
            spec.sample_rate,
            total,
            clip_seconds,
        );
        let (t0, t1) = (trajectory.start_time(), trajectory.end_time());
        let timeline = ClipTimeline {
            start_time: input.manifest.audio.start_time,
            clip_seconds,
            kept: spans.iter().map(|s| s.within(t0, t1)).collect(),
        };
        let samples = contact_samples(
            &trajectory,
            input.manifest.robot.audio_contact_point(),
            super::PreprocessParams::default().path_sample_hz,
        );
        let labels = rasterise_path(
            &input.bev,
            frame.timestamp,
            &pose,
            &samples,
            &timeline,
            input.manifest.robot.footprint_radius_m(),
            &bev.visible,
        );
        for (index, &clip) in labels.clip.iter().enumerate() {
            if clip != NO_CLIP {
                let (x, y) = ((index % labels.width) as u32, (index / labels.width) as u32);
                let base = bev.rgb.get_pixel(x, y).0;
                let tint = clip_color(clip);
                bev.rgb.put_pixel(
                    x,
                    y,
                    Rgb(std::array::from_fn(|k| {
                        ((base[k] as u16 + tint[k] as u16) / 2) as u8
                    })),
                );
            }
        }
    }
    Ok(bev.rgb)
}

/// The log-power spectrogram of one clip, read from the WAV without decoding the rest.
pub fn clip_spectrogram(
    input: &RecordingInput,
    clip_index: usize,
    clip_seconds: f64,
    stft: &StftParams,
) -> Result<Spectrogram, ViewError> {
    let clip = clip_audio(input, clip_index, clip_seconds)?;
    let stft = Stft::new(stft, clip.sample_rate)
        .map_err(|e| PreprocessError::Params(ParamsError::Stft(e)))?;
    Ok(stft.log_power(&clip.samples))
}

/// One clip's sound: its samples as the mono mix the method hears, read from the WAV without
/// decoding the rest.
pub fn clip_audio(
    input: &RecordingInput,
    clip_index: usize,
    clip_seconds: f64,
) -> Result<ClipAudio, ViewError> {
    let mut reader = wav_reader(input)?;
    let spec = reader.spec();
    let spans = clip_spans(
        input.manifest.audio.start_time,
        spec.sample_rate,
        reader.duration() as usize,
        clip_seconds,
    );
    let span = spans.get(clip_index).ok_or(ViewError::NoSuchClip {
        index: clip_index,
        count: spans.len(),
    })?;
    let path = input.audio_path.display().to_string();
    let wav_error = |source| PreprocessError::Wav {
        path: path.clone(),
        source,
    };
    reader.seek(span.first_sample as u32).map_err(|e| {
        wav_error(crate::audio::WavError::Data {
            samples_read: 0,
            message: e.to_string(),
        })
    })?;
    let samples = read_mono(&mut reader, Some(span.num_samples)).map_err(wav_error)?;
    Ok(ClipAudio {
        sample_rate: spec.sample_rate,
        samples,
    })
}

/// A clip's mono samples in [-1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct ClipAudio {
    pub sample_rate: u32,
    pub samples: Vec<f32>,
}

/// A spectrogram as a picture: time to the right, low frequencies at the bottom, a
/// perceptually ordered dark-blue → yellow color map over the clip's own range.
pub fn spectrogram_image(s: &Spectrogram) -> RgbImage {
    let (lo, hi) = s
        .data
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let span = (hi - lo).max(1e-6);
    RgbImage::from_fn(s.frames as u32, s.bands as u32, |x, y| {
        let band = s.bands - 1 - y as usize;
        color_map((s.at(band, x as usize) - lo) / span)
    })
}

fn color_map(t: f32) -> Rgb<u8> {
    const STOPS: [[f32; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let k = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - k as f32;
    Rgb(std::array::from_fn(|c| {
        (STOPS[k][c] * (1.0 - f) + STOPS[k + 1][c] * f).round() as u8
    }))
}

/// A saturated color per clip; the golden-angle hue step keeps neighbours apart.
pub fn clip_color(clip: u32) -> [u8; 3] {
    let hue = (clip as f32 * 137.508) % 360.0;
    let x = 1.0 - ((hue / 60.0) % 2.0 - 1.0).abs();
    let (r, g, b) = match (hue / 60.0) as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// What choosing clips' terrain patches needs of a recording, computed once for all of them:
/// the same choice as preprocessing's ([`choose_patch`] over the frames in the trajectory's
/// span), so the patch shown is the one the method learns from.
pub struct PatchFinder {
    trajectory: Trajectory,
    spans: Vec<ClipSpan>,
    /// The frames inside the trajectory's span: their indices, and (timestamp, pose).
    frame_indices: Vec<usize>,
    poses: Vec<(f64, Pose)>,
    warp: BevWarp,
    visibility: VisibilityIndex,
}

impl PatchFinder {
    pub fn new(input: &RecordingInput, clip_seconds: f64) -> Result<Self, ViewError> {
        let trajectory = load_trajectory(input)?;
        let reader = wav_reader(input)?;
        let spans = clip_spans(
            input.manifest.audio.start_time,
            reader.spec().sample_rate,
            reader.duration() as usize,
            clip_seconds,
        );
        let (frame_indices, poses) = input
            .frames
            .iter()
            .filter(|f| trajectory.covers(f.timestamp))
            .filter_map(|f| Some((f.index, (f.timestamp, trajectory.pose_at(f.timestamp)?))))
            .unzip();
        let warp = BevWarp::new(&input.bev, &input.manifest.camera_model());
        let visibility = VisibilityIndex::new(&warp.visibility(), warp.width(), warp.height());
        Ok(Self {
            trajectory,
            spans,
            frame_indices,
            poses,
            warp,
            visibility,
        })
    }

    pub fn clip_count(&self) -> usize {
        self.spans.len()
    }

    /// Where clip `clip_index`'s patch of `side_m` metres is cut (`frame` is the recording's
    /// frame index); `None` when the clip lies outside the trajectory or no frame before it
    /// saw its ground whole.
    pub fn window(
        &self,
        input: &RecordingInput,
        clip_index: usize,
        side_m: f64,
    ) -> Result<Option<PatchWindow>, ViewError> {
        let span = self.spans.get(clip_index).ok_or(ViewError::NoSuchClip {
            index: clip_index,
            count: self.spans.len(),
        })?;
        let (t0, t1) = (self.trajectory.start_time(), self.trajectory.end_time());
        if !span.within(t0, t1) {
            return Ok(None);
        }
        let contact = input.manifest.robot.audio_contact_point();
        let Some([x, y]) = contact_in_world(&self.trajectory, span.t_mid(), contact) else {
            return Ok(None);
        };
        let camera = input.manifest.camera_model();
        let camera_xy = (
            camera.base_to_camera.translation.x,
            camera.base_to_camera.translation.y,
        );
        let window = choose_patch(
            &input.bev,
            &self.visibility,
            camera_xy,
            &self.poses,
            (x, y),
            span.t_mid(),
            side_m,
        );
        Ok(window.map(|w| PatchWindow {
            frame: self.frame_indices[w.frame],
            ..w
        }))
    }

    /// The pixels of clip `clip_index`'s patch: its frame warped to the BEV, cropped.
    pub fn patch(
        &self,
        input: &RecordingInput,
        clip_index: usize,
        side_m: f64,
    ) -> Result<RgbImage, ViewError> {
        let w = self
            .window(input, clip_index, side_m)?
            .ok_or(ViewError::NoPatch(clip_index))?;
        let camera = &input.manifest.camera;
        let image = decode_frame(&input.frames[w.frame].path, camera.width, camera.height)?;
        let bev = self.warp.warp(&image).map_err(|e| PreprocessError::Frame {
            index: w.frame,
            message: e.to_string(),
        })?;
        let side = w.side_cells as u32;
        Ok(
            image::imageops::crop_imm(&bev.rgb, w.col0 as u32, w.row0 as u32, side, side)
                .to_image(),
        )
    }
}

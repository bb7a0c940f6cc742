//! The second pass: a bag's images, samples and poses written out as a bundle folder.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::geometry::pose::Trajectory;
use crate::recording::archive::ExtractedFile;
use crate::recording::manifest::{
    AudioRef, CameraSpec, FramesRef, Manifest, PosesRef, RigidTransform, RobotSpec, FORMAT,
};

use super::inventory::{AudioKind, ImageKind, Inventory, Selection, TF_STATIC_TOPIC, TF_TOPIC};
use super::msgs::{self, AudioData, AudioDataStamped, CameraInfo, CompressedImage, Image};
use super::tf::TfTree;
use super::{BagError, BagFile, BagOptions, DEFAULT_BASE_FRAME};

pub const MANIFEST: &str = "recording.json";
pub const AUDIO: &str = "audio.wav";
pub const FRAMES_INDEX: &str = "frames.csv";
pub const POSES: &str = "poses.tum";

/// What a conversion read and wrote.
#[derive(Debug, Clone)]
pub struct BagReport {
    pub image_topic: String,
    pub audio_topic: String,
    pub world_frame: String,
    pub base_frame: String,
    pub frames: usize,
    pub poses: usize,
    pub audio_frames: u64,
    /// Every file written, relative to the output folder.
    pub files: Vec<ExtractedFile>,
}

/// The sample formats of `AudioInfo.sample_format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SampleFormat {
    S16,
    S24,
    S32,
    F32,
}

impl SampleFormat {
    fn parse(text: &str) -> Result<Self, BagError> {
        match text {
            "S16LE" => Ok(Self::S16),
            "S24LE" => Ok(Self::S24),
            "S32LE" => Ok(Self::S32),
            "F32LE" => Ok(Self::F32),
            other => Err(BagError::SampleFormat {
                found: other.to_string(),
            }),
        }
    }

    fn bytes(self) -> usize {
        match self {
            Self::S16 => 2,
            Self::S24 => 3,
            Self::S32 | Self::F32 => 4,
        }
    }

    /// WAV's format tag: integer PCM or IEEE float.
    fn wav_format_tag(self) -> u16 {
        match self {
            Self::F32 => 3,
            _ => 1,
        }
    }
}

/// The audio being written: a WAV whose data chunk is the messages' bytes as they come.
///
/// The sample formats of `AudioInfo` are WAV's own little-endian layouts, so the samples are
/// copied, not converted: writing them one by one through `hound` made a 10-minute bag ingest
/// slower than its bundle (docs/benchmarks.md). The 44-byte header is written first as a
/// placeholder and filled in by [`AudioSink::finish`] once `AudioInfo` is known, wherever in
/// the bag it lies; `check_wav` (hound) reads the result during validation like any bundle's.
struct AudioSink {
    path: std::path::PathBuf,
    file: BufWriter<fs::File>,
    start_time: Option<f64>,
    /// Each message's sequence number and length, checked against the format at the end.
    messages: Vec<(u32, usize)>,
    data_bytes: u64,
}

const WAV_HEADER_BYTES: usize = 44;

/// The RIFF header of `data_bytes` of samples.
fn wav_header(
    format: SampleFormat,
    channels: u16,
    sample_rate: u32,
    data_bytes: u32,
) -> [u8; WAV_HEADER_BYTES] {
    let bytes_per_sample = format.bytes() as u16;
    let block_align = bytes_per_sample * channels;
    let mut h = [0u8; WAV_HEADER_BYTES];
    h[0..4].copy_from_slice(b"RIFF");
    h[4..8].copy_from_slice(&data_bytes.saturating_add(36).to_le_bytes());
    h[8..12].copy_from_slice(b"WAVE");
    h[12..16].copy_from_slice(b"fmt ");
    h[16..20].copy_from_slice(&16u32.to_le_bytes());
    h[20..22].copy_from_slice(&format.wav_format_tag().to_le_bytes());
    h[22..24].copy_from_slice(&channels.to_le_bytes());
    h[24..28].copy_from_slice(&sample_rate.to_le_bytes());
    h[28..32].copy_from_slice(&(sample_rate * u32::from(block_align)).to_le_bytes());
    h[32..34].copy_from_slice(&block_align.to_le_bytes());
    h[34..36].copy_from_slice(&(bytes_per_sample * 8).to_le_bytes());
    h[36..40].copy_from_slice(b"data");
    h[40..44].copy_from_slice(&data_bytes.to_le_bytes());
    h
}

impl AudioSink {
    fn create(path: &Path) -> Result<Self, BagError> {
        let file = fs::File::create(path).map_err(|e| BagError::io(path, e))?;
        let mut file = BufWriter::with_capacity(1 << 20, file);
        file.write_all(&[0; WAV_HEADER_BYTES])
            .map_err(|e| BagError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            start_time: None,
            messages: Vec::new(),
            data_bytes: 0,
        })
    }

    /// Appends one message's interleaved little-endian samples.
    fn append(&mut self, time: f64, sequence: u32, data: &[u8]) -> Result<(), BagError> {
        self.start_time.get_or_insert(time);
        self.file
            .write_all(data)
            .map_err(|e| BagError::io(&self.path, e))?;
        self.messages.push((sequence, data.len()));
        self.data_bytes += data.len() as u64;
        if self.data_bytes > u64::from(u32::MAX) - 36 {
            return Err(BagError::Audio(
                "more than 4 GiB of audio does not fit a WAV file".into(),
            ));
        }
        Ok(())
    }

    /// Checks the messages against `info` and writes the header; returns the start time and
    /// the sample frames.
    fn finish(mut self, info: &msgs::AudioInfo) -> Result<(f64, u64), BagError> {
        use std::io::Seek;
        let format = SampleFormat::parse(&info.sample_format)?;
        if info.channels == 0 || info.sample_rate == 0 {
            return Err(BagError::Audio(format!(
                "AudioInfo gives {} channels at {} Hz",
                info.channels, info.sample_rate
            )));
        }
        let frame_bytes = format.bytes() * usize::from(info.channels);
        if let Some((sequence, len)) = self
            .messages
            .iter()
            .find(|(_, len)| !len.is_multiple_of(frame_bytes))
        {
            return Err(BagError::Audio(format!(
                "message {sequence} holds {len} bytes, not a whole number of {frame_bytes}-byte sample frames ({} channels of {})",
                info.channels, info.sample_format
            )));
        }
        let start = self
            .start_time
            .ok_or_else(|| BagError::Audio("the audio topic has no messages".into()))?;
        let data_bytes = u32::try_from(self.data_bytes).unwrap_or(u32::MAX);
        let header = wav_header(
            format,
            u16::from(info.channels),
            info.sample_rate,
            data_bytes,
        );
        let io = |e| BagError::io(&self.path, e);
        self.file.flush().map_err(io)?;
        let file = self.file.get_mut();
        file.seek(std::io::SeekFrom::Start(0)).map_err(io)?;
        file.write_all(&header).map_err(io)?;
        Ok((start, self.data_bytes / frame_bytes as u64))
    }
}

/// One frame written: its stamp and file.
struct FrameRow {
    time: f64,
    file: String,
}

/// Writes one image message as `frames/NNNNNN.jpg|png`.
fn write_frame(
    out: &Path,
    index: usize,
    kind: ImageKind,
    data: &[u8],
    topic: &str,
    sequence: u32,
) -> Result<FrameRow, BagError> {
    let image_error = |detail: String| BagError::Image {
        topic: topic.to_string(),
        sequence,
        detail,
    };
    let (time, file) = match kind {
        ImageKind::Compressed => {
            let image: CompressedImage =
                msgs::decode(data).map_err(|e| image_error(e.to_string()))?;
            let ext = if image.data.starts_with(&[0xff, 0xd8, 0xff]) {
                "jpg"
            } else if image.data.starts_with(b"\x89PNG\r\n\x1a\n") {
                "png"
            } else {
                return Err(image_error(format!(
                    "format {:?}: the data is neither JPEG nor PNG",
                    image.format
                )));
            };
            let file = format!("frames/{index:06}.{ext}");
            let path = out.join(&file);
            fs::write(&path, image.data).map_err(|e| BagError::io(&path, e))?;
            (image.header.stamp.seconds(), file)
        }
        ImageKind::Raw => {
            let image: Image = msgs::decode(data).map_err(|e| image_error(e.to_string()))?;
            let file = format!("frames/{index:06}.png");
            let path = out.join(&file);
            write_raw_image(&image, &path).map_err(image_error)?;
            (image.header.stamp.seconds(), file)
        }
    };
    Ok(FrameRow { time, file })
}

/// Encodes a raw `Image` (rgb8, bgr8 or mono8, rows `step` bytes apart) as a PNG.
fn write_raw_image(image: &Image, path: &Path) -> Result<(), String> {
    let (w, h) = (image.width as usize, image.height as usize);
    let channels = match image.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" => 1,
        other => return Err(format!("encoding {other:?} is not rgb8, bgr8 or mono8")),
    };
    let (row, step) = (w * channels, image.step as usize);
    if step < row || image.data.len() < step * h.saturating_sub(1) + row {
        return Err(format!(
            "{} bytes with step {step} do not hold {w} x {h} {}",
            image.data.len(),
            image.encoding
        ));
    }
    let mut pixels = Vec::with_capacity(row * h);
    for r in 0..h {
        pixels.extend_from_slice(&image.data[r * step..r * step + row]);
    }
    if image.encoding == "bgr8" {
        pixels.chunks_exact_mut(3).for_each(|p| p.swap(0, 2));
    }
    let color = if channels == 3 {
        image::ExtendedColorType::Rgb8
    } else {
        image::ExtendedColorType::L8
    };
    let file = fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        BufWriter::new(file),
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(encoder, &pixels, w as u32, h as u32, color)
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// The bundle's camera block from `CameraInfo` and the mounting from `/tf_static`.
fn camera_spec(info: &CameraInfo, mount: RigidTransform) -> Result<CameraSpec, BagError> {
    let distortion = match (info.distortion_model.as_str(), info.d.as_slice()) {
        (_, []) => None,
        ("plumb_bob" | "", &[k1, k2, p1, p2, k3]) => Some([k1, k2, p1, p2, k3]),
        (model, d) => {
            return Err(BagError::Camera(format!(
            "distortion_model {model:?} with {} coefficients; plumb_bob with 5 (or none) is read",
            d.len()
        )))
        }
    };
    Ok(CameraSpec {
        width: info.width,
        height: info.height,
        fx: info.k[0],
        fy: info.k[4],
        cx: info.k[2],
        cy: info.k[5],
        distortion,
        base_to_camera: mount,
    })
}

/// `x,y` of `audio_contact_point`.
fn parse_point(text: &str) -> Result<[f64; 2], BagError> {
    let values: Vec<Option<f64>> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect();
    match values.as_slice() {
        [Some(x), Some(y)] => Ok([*x, *y]),
        _ => Err(BagError::Parameter {
            parameter: "audio_contact_point",
            detail: format!("{text:?} is not `x,y` in metres"),
        }),
    }
}

/// The small messages one pass keeps: transforms, the first camera model and audio format.
#[derive(Default)]
struct SmallMessages {
    tf: TfTree,
    camera_info: Option<CameraInfo>,
    audio_info: Option<msgs::AudioInfo>,
}

/// Writes the bundle of the selected topics into `out` (which must exist and be empty), in one
/// pass over the messages.
pub fn write_bundle(
    files: &[&BagFile],
    inventory: &Inventory,
    selection: &Selection,
    bag_name: &str,
    options: &BagOptions,
    out: &Path,
) -> Result<BagReport, BagError> {
    let robot = RobotSpec {
        footprint_radius_m: options.footprint_radius_m,
        audio_contact_point: options
            .audio_contact_point
            .as_deref()
            .map(parse_point)
            .transpose()?,
    };
    let frames_dir = out.join("frames");
    fs::create_dir_all(&frames_dir).map_err(|e| BagError::io(&frames_dir, e))?;
    let mut audio = AudioSink::create(&out.join(AUDIO))?;
    let mut small = SmallMessages::default();
    let mut rows = Vec::new();
    for file in files {
        file.for_each_message(|message| {
            let topic = message.channel.topic.as_str();
            let schema_name = message
                .channel
                .schema
                .as_ref()
                .map_or("", |s| s.name.as_str());
            let decode_error = |error| BagError::Decode {
                file: file.name.clone(),
                topic: topic.to_string(),
                schema: schema_name.to_string(),
                sequence: message.sequence,
                error,
            };
            if topic == selection.image_topic {
                if options.max_frames.is_some_and(|max| rows.len() >= max) {
                    return Err(BagError::TooManyFrames { max: rows.len() });
                }
                rows.push(write_frame(
                    out,
                    rows.len(),
                    selection.image_kind,
                    &message.data,
                    topic,
                    message.sequence,
                )?);
            } else if topic == selection.audio_topic {
                match selection.audio_kind {
                    AudioKind::Stamped => {
                        let m: AudioDataStamped =
                            msgs::decode(&message.data).map_err(decode_error)?;
                        audio.append(m.header.stamp.seconds(), message.sequence, m.audio.data)?;
                    }
                    AudioKind::Plain => {
                        let m: AudioData = msgs::decode(&message.data).map_err(decode_error)?;
                        let time = msgs::Time::from_nanos(message.log_time).seconds();
                        audio.append(time, message.sequence, m.data)?;
                    }
                }
            } else if (topic == TF_TOPIC || topic == TF_STATIC_TOPIC)
                && schema_name == msgs::schema::TF_MESSAGE
            {
                let tf: msgs::TfMessage = msgs::decode(&message.data).map_err(decode_error)?;
                small
                    .tf
                    .add(&tf.transforms, topic == TF_STATIC_TOPIC)
                    .map_err(|error| BagError::Transforms {
                        what: "reading the transforms",
                        error,
                    })?;
            } else if topic == selection.camera_info_topic && small.camera_info.is_none() {
                small.camera_info = Some(msgs::decode(&message.data).map_err(decode_error)?);
            } else if topic == selection.audio_info_topic && small.audio_info.is_none() {
                small.audio_info = Some(msgs::decode(&message.data).map_err(decode_error)?);
            }
            Ok(())
        })?;
    }
    let no_message = |what: &'static str, topic: &str| BagError::NoTopic {
        what,
        schemas: format!("{topic} has no message"),
        topics: inventory.topics.keys().cloned().collect(),
    };
    let camera_info = small
        .camera_info
        .ok_or_else(|| no_message("camera model", &selection.camera_info_topic))?;
    let audio_info = small
        .audio_info
        .ok_or_else(|| no_message("audio format", &selection.audio_info_topic))?;
    let (start_time, audio_frames) = audio.finish(&audio_info)?;

    let base = options
        .base_frame
        .clone()
        .unwrap_or_else(|| DEFAULT_BASE_FRAME.to_string());
    let world = options
        .world_frame
        .clone()
        .unwrap_or_else(|| if small.tf.knows("map") { "map" } else { "odom" }.to_string());
    let poses = small
        .tf
        .poses(&world, &base)
        .map_err(|error| BagError::Transforms {
            what: "poses (/tf)",
            error,
        })?;
    let pose_count = poses.len();
    let trajectory = Trajectory::new(poses).map_err(|e| BagError::Transforms {
        what: "poses (/tf)",
        error: super::tf::TfError::TooFewPoses {
            world: world.clone(),
            base: base.clone(),
            detail: e.to_string(),
        },
    })?;
    let camera_frame = camera_info.header.frame_id.trim_start_matches('/');
    let mount = small
        .tf
        .static_transform(&base, camera_frame)
        .map_err(|error| BagError::Transforms {
            what: "camera mounting (/tf_static, base frame → CameraInfo.header.frame_id)",
            error,
        })?;
    let q = mount.rotation.quaternion();
    let camera = camera_spec(
        &camera_info,
        RigidTransform {
            translation: mount.translation.vector.into(),
            rotation_xyzw: [q.i, q.j, q.k, q.w],
        },
    )?;
    rows.sort_by(|a, b| a.time.total_cmp(&b.time));

    let mut index = String::from("timestamp,file\n");
    for row in &rows {
        index.push_str(&format!("{:.9},{}\n", row.time, row.file));
    }
    write_text(out, FRAMES_INDEX, &index)?;
    write_text(out, POSES, &trajectory.to_tum_with_decimals(9))?;
    let manifest = Manifest {
        format: FORMAT.to_string(),
        robot_id: options
            .robot_id
            .clone()
            .unwrap_or_else(|| bag_name.to_string()),
        name: Some(format!("ROS 2 bag {bag_name}")),
        audio: AudioRef {
            file: AUDIO.to_string(),
            start_time,
        },
        frames: FramesRef {
            index: FRAMES_INDEX.to_string(),
        },
        poses: PosesRef {
            file: POSES.to_string(),
        },
        camera,
        robot,
        bev: None,
    };
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| BagError::Io {
        path: MANIFEST.to_string(),
        source: std::io::Error::other(e),
    })?;
    write_text(out, MANIFEST, &json)?;

    let mut written: Vec<String> = [MANIFEST, AUDIO, FRAMES_INDEX, POSES]
        .iter()
        .map(|s| s.to_string())
        .collect();
    written.extend(rows.iter().map(|r| r.file.clone()));
    let files = written
        .into_iter()
        .map(|path| {
            let full = out.join(&path);
            let size = fs::metadata(&full)
                .map_err(|e| BagError::io(&full, e))?
                .len();
            Ok(ExtractedFile { path, size })
        })
        .collect::<Result<Vec<_>, BagError>>()?;
    Ok(BagReport {
        image_topic: selection.image_topic.clone(),
        audio_topic: selection.audio_topic.clone(),
        world_frame: world,
        base_frame: base,
        frames: rows.len(),
        poses: pose_count,
        audio_frames,
        files,
    })
}

fn write_text(out: &Path, name: &str, text: &str) -> Result<(), BagError> {
    let path = out.join(name);
    let mut file = fs::File::create(&path).map_err(|e| BagError::io(&path, e))?;
    file.write_all(text.as_bytes())
        .map_err(|e| BagError::io(&path, e))
}

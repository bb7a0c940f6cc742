//! A bundle written out as a ROS 2 bag (one MCAP file, zstd chunks) with the contract's topics:
//! how `terrasense simulate --format mcap` gives a simulated drive to ROS tools.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use crate::geometry::pose::Trajectory;
use crate::recording::frames_index::parse_frames_csv;
use crate::recording::manifest::Manifest;

use super::msgs::{
    self, schema, AudioData, AudioDataStamped, AudioInfo, CameraInfo, CompressedImage, Header,
    Quaternion, RegionOfInterest, TfMessage, Time, Transform, TransformStamped, Vector3,
};

/// The topics written.
pub const IMAGE_TOPIC: &str = "/camera/image_raw/compressed";
pub const CAMERA_INFO_TOPIC: &str = "/camera/camera_info";
pub const AUDIO_TOPIC: &str = "/audio/audio_stamped";
pub const AUDIO_INFO_TOPIC: &str = "/audio/audio_info";
pub const CAMERA_FRAME: &str = "camera_optical_frame";
/// Audio per message, seconds.
const AUDIO_CHUNK_S: f64 = 0.1;

const SEP: &str =
    "\n================================================================================\n";

const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id";

/// The `ros2msg` schema text of a type: its definition, then each type it uses.
fn definition(schema_name: &str) -> String {
    let parts: Vec<&str> = match schema_name {
        schema::COMPRESSED_IMAGE => vec![
            "std_msgs/Header header\nstring format\nuint8[] data",
            HEADER,
            TIME,
        ],
        schema::CAMERA_INFO => vec![
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n\
             float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n\
             uint32 binning_y\nsensor_msgs/RegionOfInterest roi",
            HEADER,
            TIME,
            "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n\
             uint32 width\nbool do_rectify",
        ],
        schema::AUDIO_DATA_STAMPED => vec![
            "std_msgs/Header header\naudio_common_msgs/AudioData audio",
            HEADER,
            TIME,
            "MSG: audio_common_msgs/AudioData\nuint8[] data",
        ],
        schema::AUDIO_INFO => vec![
            "uint8 channels\nuint32 sample_rate\nstring sample_format\nuint32 bitrate\n\
             string coding_format",
        ],
        _ => vec![
            "geometry_msgs/TransformStamped[] transforms",
            "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n\
             geometry_msgs/Transform transform",
            HEADER,
            TIME,
            "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n\
             geometry_msgs/Quaternion rotation",
            "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
            "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
        ],
    };
    parts.join(SEP)
}

/// Why a bundle was not written as a bag.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{file}: {detail}")]
    Bundle { file: String, detail: String },
    #[error("writing the MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("encoding a message: {0}")]
    Encode(#[from] msgs::DecodeError),
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

fn bundle_error(file: &str, detail: impl std::fmt::Display) -> ExportError {
    ExportError::Bundle {
        file: file.to_string(),
        detail: detail.to_string(),
    }
}

/// A stamp from seconds; whole seconds and the fraction apart, as `t * 1e9` would lose the
/// nanoseconds of an epoch time in f64.
fn stamp(t: f64) -> Time {
    let sec = t.floor();
    let nanosec = ((t - sec) * 1e9).round().min(999_999_999.0);
    Time {
        sec: sec as i32,
        nanosec: nanosec as u32,
    }
}

fn nanos(t: f64) -> u64 {
    let s = stamp(t);
    s.sec as u64 * 1_000_000_000 + u64::from(s.nanosec)
}

fn header(t: f64, frame_id: &str) -> Header {
    Header {
        stamp: stamp(t),
        frame_id: frame_id.to_string(),
    }
}

fn transform(
    parent: &str,
    child: &str,
    t: f64,
    pose: &crate::geometry::pose::Pose,
) -> TransformStamped {
    let (p, q) = (pose.translation.vector, pose.rotation.quaternion());
    TransformStamped {
        header: header(t, parent),
        child_frame_id: child.to_string(),
        transform: Transform {
            translation: Vector3 {
                x: p.x,
                y: p.y,
                z: p.z,
            },
            rotation: Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            },
        },
    }
}

/// One timestamped, encoded message.
struct Stamped {
    log_time_ns: u64,
    topic: &'static str,
    data: Vec<u8>,
}

/// Writes the MCAP: channels registered once, messages in log-time order.
struct BagWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: BTreeMap<&'static str, u16>,
    sequence: u32,
}

impl<W: Write + Seek> BagWriter<W> {
    fn channel(&mut self, topic: &'static str, schema_name: &str) -> Result<u16, ExportError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema_id =
            self.writer
                .add_schema(schema_name, "ros2msg", definition(schema_name).as_bytes())?;
        let id = self
            .writer
            .add_channel(schema_id, topic, "cdr", &BTreeMap::new())?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    fn write(&mut self, schema_name: &str, m: &Stamped) -> Result<(), ExportError> {
        let channel_id = self.channel(m.topic, schema_name)?;
        self.sequence += 1;
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time: m.log_time_ns,
                publish_time: m.log_time_ns,
            },
            &m.data,
        )?;
        Ok(())
    }
}

/// Writes the bundle folder at `bundle` as one MCAP bag at `out`: JPEG/PNG frames as
/// CompressedImage, the WAV (16-bit integer) as AudioDataStamped S16LE, the poses as
/// `map → odom` (identity) and `odom → base_link`, the camera mounting on `/tf_static`.
/// Holds the drive's messages in memory to sort them: meant for simulated drives.
pub fn write_bag(bundle: &Path, out: &Path) -> Result<(), ExportError> {
    write_bag_with(bundle, out, Some(mcap::Compression::Zstd))
}

/// [`write_bag`] with a chunk compression of choice (`None`: uncompressed chunks).
pub fn write_bag_with(
    bundle: &Path,
    out: &Path,
    compression: Option<mcap::Compression>,
) -> Result<(), ExportError> {
    let read = |name: &str| {
        std::fs::read(bundle.join(name)).map_err(|e| ExportError::Io {
            path: bundle.join(name).display().to_string(),
            source: e,
        })
    };
    let manifest =
        Manifest::parse(&read("recording.json")?).map_err(|e| bundle_error("recording.json", e))?;
    let frames = parse_frames_csv(&read(&manifest.frames.index)?)
        .map_err(|e| bundle_error(&manifest.frames.index, e))?;
    let poses_text = String::from_utf8(read(&manifest.poses.file)?)
        .map_err(|e| bundle_error(&manifest.poses.file, e))?;
    let trajectory =
        Trajectory::parse_tum(&poses_text).map_err(|e| bundle_error(&manifest.poses.file, e))?;

    let file = std::fs::File::create(out).map_err(|e| ExportError::Io {
        path: out.display().to_string(),
        source: e,
    })?;
    let mut bag = BagWriter {
        writer: mcap::WriteOptions::new()
            .profile("ros2")
            .compression(compression)
            .create(BufWriter::new(file))?,
        channels: BTreeMap::new(),
        sequence: 0,
    };
    let t0 = trajectory.start_time();
    let ns = nanos;
    let camera = &manifest.camera;
    let base_to_camera = crate::geometry::pose::pose_from_xyzw(
        camera.base_to_camera.translation,
        camera.base_to_camera.rotation_xyzw,
    )
    .ok_or_else(|| {
        bundle_error(
            "recording.json",
            "camera.base_to_camera has a zero quaternion",
        )
    })?;
    let tf_static = TfMessage {
        transforms: vec![transform("base_link", CAMERA_FRAME, t0, &base_to_camera)],
    };
    bag.write(
        schema::TF_MESSAGE,
        &Stamped {
            log_time_ns: ns(t0),
            topic: "/tf_static",
            data: msgs::encode(&tf_static)?,
        },
    )?;
    let d = camera.distortion.unwrap_or([0.0; 5]);
    let info = CameraInfo {
        header: header(t0, CAMERA_FRAME),
        height: camera.height,
        width: camera.width,
        distortion_model: "plumb_bob".into(),
        d: d.to_vec(),
        k: [
            camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0,
        ],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    };
    bag.write(
        schema::CAMERA_INFO,
        &Stamped {
            log_time_ns: ns(t0),
            topic: CAMERA_INFO_TOPIC,
            data: msgs::encode(&info)?,
        },
    )?;

    // Every timed message, merged in time order.
    let mut timed: Vec<(Stamped, &str)> = Vec::new();
    let identity = crate::geometry::pose::Pose::identity();
    for t in [trajectory.start_time(), trajectory.end_time()] {
        let tf = TfMessage {
            transforms: vec![transform("map", "odom", t, &identity)],
        };
        timed.push((
            Stamped {
                log_time_ns: ns(t),
                topic: "/tf",
                data: msgs::encode(&tf)?,
            },
            schema::TF_MESSAGE,
        ));
    }
    for p in trajectory.poses() {
        let tf = TfMessage {
            transforms: vec![transform("odom", "base_link", p.t, &p.pose)],
        };
        timed.push((
            Stamped {
                log_time_ns: ns(p.t),
                topic: "/tf",
                data: msgs::encode(&tf)?,
            },
            schema::TF_MESSAGE,
        ));
    }
    for row in &frames {
        let bytes = read(&row.file)?;
        let format = if bytes.starts_with(b"\x89PNG") {
            "png"
        } else {
            "jpeg"
        };
        let image = CompressedImage {
            header: header(row.timestamp, CAMERA_FRAME),
            format: format.into(),
            data: &bytes,
        };
        timed.push((
            Stamped {
                log_time_ns: ns(row.timestamp),
                topic: IMAGE_TOPIC,
                data: msgs::encode(&image)?,
            },
            schema::COMPRESSED_IMAGE,
        ));
    }
    timed.extend(audio_messages(bundle, &manifest)?);
    timed.sort_by_key(|(m, _)| m.log_time_ns);
    for (m, schema_name) in &timed {
        bag.write(schema_name, m)?;
    }
    bag.writer.finish()?;
    Ok(())
}

/// The WAV as AudioInfo and AudioDataStamped messages of [`AUDIO_CHUNK_S`].
fn audio_messages(
    bundle: &Path,
    manifest: &Manifest,
) -> Result<Vec<(Stamped, &'static str)>, ExportError> {
    let file = &manifest.audio.file;
    let mut reader =
        hound::WavReader::open(bundle.join(file)).map_err(|e| bundle_error(file, e))?;
    let spec = reader.spec();
    if spec.sample_format != hound::SampleFormat::Int || spec.bits_per_sample != 16 {
        return Err(bundle_error(
            file,
            "only 16-bit integer WAVs are written as bags",
        ));
    }
    let samples: Vec<i16> = reader
        .samples::<i16>()
        .collect::<Result<_, _>>()
        .map_err(|e| bundle_error(file, e))?;
    let start = manifest.audio.start_time;
    let ns = nanos;
    let info = AudioInfo {
        channels: spec.channels as u8,
        sample_rate: spec.sample_rate,
        sample_format: "S16LE".into(),
        bitrate: spec.sample_rate * 16 * u32::from(spec.channels),
        coding_format: "wave".into(),
    };
    let mut out = vec![(
        Stamped {
            log_time_ns: ns(start),
            topic: AUDIO_INFO_TOPIC,
            data: msgs::encode(&info)?,
        },
        schema::AUDIO_INFO,
    )];
    let per_message = ((AUDIO_CHUNK_S * f64::from(spec.sample_rate)) as usize).max(1)
        * usize::from(spec.channels);
    for (i, chunk) in samples.chunks(per_message).enumerate() {
        let frames_before = (i * per_message / usize::from(spec.channels)) as f64;
        let t = start + frames_before / f64::from(spec.sample_rate);
        let bytes: Vec<u8> = chunk.iter().flat_map(|s| s.to_le_bytes()).collect();
        let message = AudioDataStamped {
            header: header(t, "microphone"),
            audio: AudioData { data: &bytes },
        };
        out.push((
            Stamped {
                log_time_ns: ns(t),
                topic: AUDIO_TOPIC,
                data: msgs::encode(&message)?,
            },
            schema::AUDIO_DATA_STAMPED,
        ));
    }
    Ok(out)
}

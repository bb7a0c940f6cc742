//! ROS 2 bags (rosbag2, MCAP storage) read into a recording bundle (contract §2, "ROS 2 bags").
//!
//! A bag becomes the same bundle folder a robot would upload — `recording.json`, `audio.wav`,
//! `frames.csv` with its images, `poses.tum` — so validation, storage and every later stage
//! are the bundle's own. Files are memory-mapped and read once: the summary section names the
//! topics, and one pass over the messages keeps the small ones (transforms, camera model,
//! audio format) and streams images and samples straight to disk, so memory stays flat
//! whatever the bag's length. (A file without a summary is scanned once more for its topics.)

pub mod export;
mod inventory;
pub mod msgs;
pub mod records;
pub mod tf;
mod write;

use std::path::{Path, PathBuf};

pub use inventory::{AudioKind, ImageKind, Inventory, Selection};
pub use write::{write_bundle, BagReport};

/// MCAP's leading magic bytes.
pub const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// What the contract's query parameters choose; `None` takes the default.
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize)]
pub struct BagOptions {
    pub image_topic: Option<String>,
    pub camera_info_topic: Option<String>,
    pub audio_topic: Option<String>,
    pub audio_info_topic: Option<String>,
    /// Default `map`, else `odom` when the transforms have no `map`.
    pub world_frame: Option<String>,
    /// Default `base_link`.
    pub base_frame: Option<String>,
    /// Default the bag's file name.
    pub robot_id: Option<String>,
    pub footprint_radius_m: Option<f64>,
    /// `x,y` in `base_link`.
    pub audio_contact_point: Option<String>,
    /// The most frames a bag may hold (the service's archive entry cap); not a query
    /// parameter.
    #[serde(skip)]
    pub max_frames: Option<usize>,
}

pub const DEFAULT_BASE_FRAME: &str = "base_link";

/// Why a bag was not read. Every variant names what is wrong and, where the bag offers a
/// choice, the candidates it has.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{file}: not a readable MCAP file: {detail}")]
    Corrupt { file: String, detail: String },
    #[error("{file}: message {sequence} on {topic} does not decode as {schema}: {error}")]
    Decode {
        file: String,
        topic: String,
        schema: String,
        sequence: u32,
        error: msgs::DecodeError,
    },
    #[error("no {what} topic ({schemas}); the bag's topics: {}", list(.topics))]
    NoTopic {
        what: &'static str,
        schemas: String,
        topics: Vec<String>,
    },
    #[error("{} {what} topics, choose one with `{parameter}`: {}", .candidates.len(), list(.candidates))]
    AmbiguousTopic {
        what: &'static str,
        parameter: &'static str,
        candidates: Vec<String>,
    },
    #[error("`{parameter}` names {topic:?}, which is no {what} topic of the bag; candidates: {}", list(.candidates))]
    TopicNotFound {
        what: &'static str,
        parameter: &'static str,
        topic: String,
        candidates: Vec<String>,
    },
    #[error("topic {topic} is encoded as {encoding:?}; only \"cdr\" is read")]
    MessageEncoding { topic: String, encoding: String },
    #[error("AudioInfo sample_format {found:?} is not one of S16LE, S24LE, S32LE, F32LE")]
    SampleFormat { found: String },
    #[error("audio: {0}")]
    Audio(String),
    #[error("camera model: {0}")]
    Camera(String),
    #[error("{topic}, message {sequence}: {detail}")]
    Image {
        topic: String,
        sequence: u32,
        detail: String,
    },
    #[error("{what}: {error}")]
    Transforms {
        what: &'static str,
        error: tf::TfError,
    },
    #[error("query parameter `{parameter}`: {detail}")]
    Parameter {
        parameter: &'static str,
        detail: String,
    },
    #[error("the image topic holds more than {max} frames")]
    TooManyFrames { max: usize },
    #[error("the bag folder holds no .mcap file (files: {})", list(.files))]
    NoMcapFile { files: Vec<String> },
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

fn list(items: &[String]) -> String {
    if items.is_empty() {
        "none".to_string()
    } else {
        items.join(", ")
    }
}

impl BagError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

/// Why reading a file's messages stopped: the file itself, or what a message held.
enum ReadFailure {
    Record(records::RecordError),
    Bag(BagError),
}

impl From<records::RecordError> for ReadFailure {
    fn from(e: records::RecordError) -> Self {
        Self::Record(e)
    }
}

/// One memory-mapped MCAP file of the bag.
pub struct BagFile {
    /// The file's name, for errors.
    pub name: String,
    map: memmap2::Mmap,
}

impl BagFile {
    /// Maps `path`; errors name the file `name` (an upload's temp file has no telling name).
    pub fn open(path: &Path, name: &str) -> Result<Self, BagError> {
        let file = std::fs::File::open(path).map_err(|e| BagError::io(path, e))?;
        // SAFETY: the bag is a file this process owns (an upload's temp file or a CLI input
        // read once); nothing truncates it while mapped.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| BagError::io(path, e))?;
        Ok(Self {
            name: name.to_string(),
            map,
        })
    }

    /// The summary section, when the file has one with statistics (rosbag2 and the `mcap`
    /// writers write it); `None` also for a damaged one, which the message pass then reports.
    fn summary(&self) -> Option<mcap::Summary> {
        if !self.map.starts_with(MCAP_MAGIC) {
            return None;
        }
        mcap::Summary::read(&self.map)
            .ok()
            .flatten()
            .filter(|s| s.stats.is_some() && !s.channels.is_empty())
    }

    /// Calls `visit` with every message in file order, chunks decompressed and their CRCs
    /// checked; stops at the first error, `visit`'s or the file's.
    fn for_each_message(
        &self,
        mut visit: impl FnMut(mcap::Message<'_>) -> Result<(), BagError>,
    ) -> Result<(), BagError> {
        records::for_each_message(&self.map, |message| {
            visit(message).map_err(ReadFailure::Bag)
        })
        .map_err(|failure| match failure {
            ReadFailure::Record(e) => self.corrupt(e),
            ReadFailure::Bag(e) => e,
        })
    }

    fn corrupt(&self, detail: impl std::fmt::Display) -> BagError {
        BagError::Corrupt {
            file: self.name.clone(),
            detail: detail.to_string(),
        }
    }
}

/// The `.mcap` files of an unpacked rosbag2 folder (paths relative to `root`), or an error
/// listing what is there.
pub fn mcap_files_in(root: &Path, files: &[String]) -> Result<Vec<PathBuf>, BagError> {
    let found: Vec<PathBuf> = files
        .iter()
        .filter(|f| f.ends_with(".mcap"))
        .map(|f| root.join(f))
        .collect();
    if found.is_empty() {
        return Err(BagError::NoMcapFile {
            files: files.to_vec(),
        });
    }
    Ok(found)
}

/// Reads the bag made of `paths` (one file, or the splits of a rosbag2 folder in any order)
/// into a bundle folder at `out`; `bag_name` is the default robot id. Errors name each file
/// by its file name.
pub fn convert(
    paths: &[PathBuf],
    bag_name: &str,
    options: &BagOptions,
    out: &Path,
) -> Result<BagReport, BagError> {
    let named: Vec<(PathBuf, String)> = paths
        .iter()
        .map(|p| {
            let name = p.file_name().map_or_else(
                || p.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            );
            (p.clone(), name)
        })
        .collect();
    convert_named(&named, bag_name, options, out)
}

/// [`convert`] with the name each file goes by in errors.
pub fn convert_named(
    inputs: &[(PathBuf, String)],
    bag_name: &str,
    options: &BagOptions,
    out: &Path,
) -> Result<BagReport, BagError> {
    let files = inputs
        .iter()
        .map(|(path, name)| BagFile::open(path, name))
        .collect::<Result<Vec<_>, _>>()?;
    let inventory = Inventory::scan(&files)?;
    let selection = inventory.select(options)?;
    // Splits hold consecutive spans of time: read them in the order of their first message.
    let mut order: Vec<usize> = (0..files.len()).collect();
    order.sort_by_key(|&i| inventory.first_log_time_ns[i]);
    let ordered: Vec<&BagFile> = order.iter().map(|&i| &files[i]).collect();
    write_bundle(&ordered, &inventory, &selection, bag_name, options, out)
}

/// The robot id a bag gets when the query names none: its file name without extensions.
pub fn bag_name_of(file_name: &str) -> String {
    let stem = file_name.split('.').next().unwrap_or("");
    if stem.is_empty() {
        "rosbag2".to_string()
    } else {
        stem.to_string()
    }
}

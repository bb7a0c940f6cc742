//! A recording bundle unpacked on disk, validated against the public contract (§2) before the
//! service stores anything: the manifest, the WAV, the frame index and every image, the
//! trajectory, and that audio, frames and poses share a stretch of time.
//!
//! The result, [`ValidatedBundle`], also holds what the recording summary reports: the BEV grid
//! in force and the numbers of clips and frames kept and skipped. A frame is kept when its
//! timestamp lies in [first pose, last pose]; a clip is kept when its whole span
//! [t_start, t_end) lies in that interval (t_start ≥ first pose and t_end ≤ last pose),
//! so that every audio sample of a kept clip has a pose.

use std::path::{Path, PathBuf};

use image::{ImageFormat, ImageReader};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::archive::{ArchiveError, ExtractedFile};
use super::bag::BagError;
use super::clips::clip_spans;
use super::frames_index::{parse_frames_csv, FrameRow, FramesIndexError};
use super::manifest::{Manifest, ManifestError};
use super::wav_check::{check_wav, AudioInfo, WavError};
use crate::geometry::bev::BevGrid;
use crate::geometry::pose::{Trajectory, TumError};

/// The manifest's name at the bundle root.
pub const MANIFEST_FILE: &str = "recording.json";
/// Clip length of the recording summary; datasets may choose another.
pub const SUMMARY_CLIP_SECONDS: f64 = 0.5;
/// Largest manifest, frame index and trajectory read into memory.
const MAX_TEXT_FILE_BYTES: u64 = 64 << 20;

/// Why a bundle was rejected. Each variant knows the bundle file, line and field at fault.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error(transparent)]
    Archive(#[from] ArchiveError),
    /// A ROS 2 bag that does not read into a bundle.
    #[error(transparent)]
    Bag(#[from] BagError),
    #[error("{file} is missing from the bundle")]
    MissingFile {
        file: String,
        /// The manifest field or CSV column that names the file.
        field: Option<String>,
        /// The line of frames.csv naming it.
        line: Option<usize>,
        named_in: Option<String>,
    },
    #[error("{file}: {error}")]
    Manifest { file: String, error: ManifestError },
    #[error("{file}: {error}")]
    Audio { file: String, error: WavError },
    #[error("{file}: {error}")]
    FramesIndex {
        file: String,
        error: FramesIndexError,
    },
    #[error("{file} (frames.csv line {index_line}): {detail}")]
    Image {
        file: String,
        index_line: usize,
        detail: String,
    },
    #[error("{file}: {error}")]
    Poses { file: String, error: TumError },
    #[error("{file} is not UTF-8 text")]
    NotText { file: String },
    #[error("{file} is larger than {max_bytes} bytes")]
    TextTooLarge { file: String, max_bytes: u64 },
    #[error("the time spans do not overlap: {detail}")]
    NoOverlap { detail: String },
    #[error("no `bev` block, and the camera sees no ground to derive one from")]
    NoBev,
    #[error("I/O error reading {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// Where a [`BundleError`] lies, for the problem document.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BundleLocation {
    pub file: Option<String>,
    pub line: Option<usize>,
    pub field: Option<String>,
}

impl BundleError {
    pub fn location(&self) -> BundleLocation {
        let at = |file: &str, line: Option<usize>, field: Option<String>| BundleLocation {
            file: Some(file.to_string()),
            line,
            field,
        };
        match self {
            Self::Archive(e) => match e {
                ArchiveError::UnsafePath { path, .. }
                | ArchiveError::NotARegularFile { path, .. }
                | ArchiveError::Duplicate { path }
                | ArchiveError::TooLarge { path, .. } => at(path, None, None),
                ArchiveError::Unreadable { .. }
                | ArchiveError::TooManyEntries { .. }
                | ArchiveError::TarGuard(_)
                | ArchiveError::Io { .. } => BundleLocation::default(),
            },
            Self::Bag(e) => match e {
                BagError::Corrupt { file, .. } | BagError::Decode { file, .. } => {
                    at(file, None, None)
                }
                BagError::Parameter { parameter, .. }
                | BagError::AmbiguousTopic { parameter, .. }
                | BagError::TopicNotFound { parameter, .. } => BundleLocation {
                    field: Some(parameter.to_string()),
                    ..BundleLocation::default()
                },
                _ => BundleLocation::default(),
            },
            Self::MissingFile {
                file,
                field,
                line,
                named_in,
            } => match named_in {
                // Point at the file that names the missing one.
                Some(named_in) => at(named_in, *line, field.clone()),
                None => at(file, None, None),
            },
            Self::Manifest { file, error } => match error {
                ManifestError::Syntax { line, .. } => at(file, Some(*line), None),
                ManifestError::Field { field, .. } => at(file, None, Some(field.clone())),
            },
            Self::Audio { file, .. } => at(file, None, None),
            Self::FramesIndex { file, error } => {
                at(file, error.line(), error.field().map(str::to_string))
            }
            Self::Image { file, .. } => at(file, None, None),
            Self::Poses { file, error } => {
                let line = match error {
                    TumError::FieldCount { line, .. }
                    | TumError::NotANumber { line, .. }
                    | TumError::ZeroQuaternion { line }
                    | TumError::NotIncreasing { line, .. } => Some(*line),
                    TumError::TooShort(_) => None,
                };
                let field = match error {
                    TumError::NotANumber { field, .. } => Some(field.to_string()),
                    TumError::NotIncreasing { .. } => Some("timestamp".to_string()),
                    TumError::FieldCount { .. }
                    | TumError::ZeroQuaternion { .. }
                    | TumError::TooShort(_) => None,
                };
                at(file, line, field)
            }
            Self::NotText { file } | Self::TextTooLarge { file, .. } => at(file, None, None),
            Self::NoOverlap { .. } => BundleLocation::default(),
            Self::NoBev => at(MANIFEST_FILE, None, Some("bev".to_string())),
            Self::Io { .. } => BundleLocation::default(),
        }
    }
}

/// Where the BEV grid in force came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BevSource {
    Manifest,
    Derived,
}

impl BevSource {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Manifest => "manifest",
            Self::Derived => "derived",
        }
    }
}

/// A closed time interval, seconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimeSpan {
    pub start: f64,
    pub end: f64,
}

/// The time spans of the three streams.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spans {
    pub audio: TimeSpan,
    pub frames: TimeSpan,
    pub poses: TimeSpan,
}

/// Options of validation.
#[derive(Debug, Clone, Copy)]
pub struct ValidateOptions {
    /// Largest image side accepted before decoding.
    pub max_image_side: u32,
}

/// A bundle that meets the contract, with what the recording summary reports.
#[derive(Debug, Clone)]
pub struct ValidatedBundle {
    /// The bundle root on disk (the archive root or its single top-level folder).
    pub root: PathBuf,
    pub manifest: Manifest,
    pub bev: BevGrid,
    pub bev_source: BevSource,
    pub audio: AudioInfo,
    pub frames: Vec<FrameRow>,
    pub frames_kept: usize,
    pub frames_skipped: usize,
    pub clips_kept: usize,
    pub clips_skipped: usize,
    pub spans: Spans,
    /// Every regular file of the bundle, relative to `root`.
    pub files: Vec<ExtractedFile>,
}

/// Finds the bundle root among the unpacked files: the folder itself when `recording.json`
/// sits there, else its single top-level folder. Returns the root and the files under it,
/// with paths relative to it.
pub fn locate_root(
    dest: &Path,
    files: &[ExtractedFile],
) -> Result<(PathBuf, Vec<ExtractedFile>), BundleError> {
    if files.iter().any(|f| f.path == MANIFEST_FILE) {
        return Ok((dest.to_path_buf(), files.to_vec()));
    }
    let top: Vec<&str> = files
        .iter()
        .map(|f| f.path.split('/').next().unwrap_or(""))
        .collect();
    let missing = || BundleError::MissingFile {
        file: MANIFEST_FILE.to_string(),
        field: None,
        line: None,
        named_in: None,
    };
    let Some(&first) = top.first() else {
        return Err(missing());
    };
    let single_folder = top.iter().all(|&t| t == first);
    let prefix = format!("{first}/");
    let manifest_inside = files
        .iter()
        .any(|f| f.path == format!("{prefix}{MANIFEST_FILE}"));
    if !(single_folder && manifest_inside) {
        return Err(missing());
    }
    let inner = files
        .iter()
        .filter_map(|f| {
            f.path.strip_prefix(&prefix).map(|p| ExtractedFile {
                path: p.to_string(),
                size: f.size,
            })
        })
        .collect();
    Ok((dest.join(first), inner))
}

fn read_text(root: &Path, file: &str) -> Result<String, BundleError> {
    let path = root.join(file);
    let size = std::fs::metadata(&path)
        .map_err(|source| BundleError::Io {
            path: file.to_string(),
            source,
        })?
        .len();
    if size > MAX_TEXT_FILE_BYTES {
        return Err(BundleError::TextTooLarge {
            file: file.to_string(),
            max_bytes: MAX_TEXT_FILE_BYTES,
        });
    }
    let bytes = std::fs::read(&path).map_err(|source| BundleError::Io {
        path: file.to_string(),
        source,
    })?;
    String::from_utf8(bytes).map_err(|_| BundleError::NotText {
        file: file.to_string(),
    })
}

/// Looks a file named by the manifest up among the bundle's regular files.
fn require_file(files: &[ExtractedFile], file: &str, field: &str) -> Result<(), BundleError> {
    if files.iter().any(|f| f.path == file) {
        Ok(())
    } else {
        Err(BundleError::MissingFile {
            file: file.to_string(),
            field: Some(field.to_string()),
            line: None,
            named_in: Some(MANIFEST_FILE.to_string()),
        })
    }
}

/// Decodes one frame image with explicit limits and checks its size against the camera.
fn check_image(
    root: &Path,
    row: &FrameRow,
    width: u32,
    height: u32,
    max_side: u32,
) -> Result<(), BundleError> {
    let image_error = |detail: String| BundleError::Image {
        file: row.file.clone(),
        index_line: row.line,
        detail,
    };
    let mut reader = ImageReader::open(root.join(&row.file))
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| image_error(format!("cannot read: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Jpeg | ImageFormat::Png) => {}
        Some(other) => {
            return Err(image_error(format!(
                "is {other:?}; frames must be JPEG or PNG"
            )))
        }
        None => return Err(image_error("is neither JPEG nor PNG".to_string())),
    }
    let format = reader.format();
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(max_side);
    limits.max_image_height = Some(max_side);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| image_error(format!("cannot be decoded: {e}")))?;
    if format == Some(ImageFormat::Jpeg) {
        check_jpeg_end(&root.join(&row.file)).map_err(image_error)?;
    }
    if (image.width(), image.height()) != (width, height) {
        return Err(image_error(format!(
            "is {}x{} pixels; the camera is {width}x{height}",
            image.width(),
            image.height()
        )));
    }
    Ok(())
}

/// The end-of-image marker a complete JPEG file ends with.
const JPEG_END: [u8; 2] = [0xFF, 0xD9];

/// Checks that a JPEG file ends with its end-of-image marker: the decoder fills the rows of a
/// file cut short with grey without an error, so a frame cut in transfer would otherwise be
/// stored as if whole. (The PNG decoder already fails on a file without its IEND chunk.)
fn check_jpeg_end(path: &Path) -> Result<(), String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut tail = [0u8; 2];
    let whole = file.seek(SeekFrom::End(-2)).is_ok()
        && file.read_exact(&mut tail).is_ok()
        && tail == JPEG_END;
    if whole {
        Ok(())
    } else {
        Err("is cut short: a complete JPEG file ends with its end-of-image marker (FF D9)".into())
    }
}

fn span_of(times: impl Iterator<Item = f64>) -> Option<TimeSpan> {
    times.fold(None, |acc: Option<TimeSpan>, t| {
        Some(match acc {
            None => TimeSpan { start: t, end: t },
            Some(s) => TimeSpan {
                start: s.start.min(t),
                end: s.end.max(t),
            },
        })
    })
}

/// Checks that the three streams share time: the latest start is not after the earliest end.
fn check_overlap(spans: &Spans) -> Result<(), BundleError> {
    let all = [spans.audio, spans.frames, spans.poses];
    let latest_start = all
        .iter()
        .map(|s| s.start)
        .fold(f64::NEG_INFINITY, f64::max);
    let earliest_end = all.iter().map(|s| s.end).fold(f64::INFINITY, f64::min);
    if latest_start <= earliest_end {
        return Ok(());
    }
    Err(BundleError::NoOverlap {
        detail: format!(
            "audio [{:.3}, {:.3}], frames [{:.3}, {:.3}], poses [{:.3}, {:.3}] s",
            spans.audio.start,
            spans.audio.end,
            spans.frames.start,
            spans.frames.end,
            spans.poses.start,
            spans.poses.end
        ),
    })
}

/// Validates an unpacked bundle rooted at `root` whose regular files are `files`.
pub fn validate_bundle(
    root: &Path,
    files: Vec<ExtractedFile>,
    options: ValidateOptions,
) -> Result<ValidatedBundle, BundleError> {
    let manifest_text = read_text(root, MANIFEST_FILE)?;
    let manifest =
        Manifest::parse(manifest_text.as_bytes()).map_err(|error| BundleError::Manifest {
            file: MANIFEST_FILE.to_string(),
            error,
        })?;

    require_file(&files, &manifest.audio.file, "audio.file")?;
    require_file(&files, &manifest.frames.index, "frames.index")?;
    require_file(&files, &manifest.poses.file, "poses.file")?;

    let audio =
        check_wav(&root.join(&manifest.audio.file)).map_err(|error| BundleError::Audio {
            file: manifest.audio.file.clone(),
            error,
        })?;

    let index_file = manifest.frames.index.clone();
    let frames = parse_frames_csv(read_text(root, &index_file)?.as_bytes()).map_err(|error| {
        BundleError::FramesIndex {
            file: index_file.clone(),
            error,
        }
    })?;
    for row in &frames {
        if !files.iter().any(|f| f.path == row.file) {
            return Err(BundleError::MissingFile {
                file: row.file.clone(),
                field: Some("file".to_string()),
                line: Some(row.line),
                named_in: Some(index_file.clone()),
            });
        }
    }

    let poses_file = manifest.poses.file.clone();
    let trajectory = Trajectory::parse_tum(&read_text(root, &poses_file)?).map_err(|error| {
        BundleError::Poses {
            file: poses_file.clone(),
            error,
        }
    })?;

    let (width, height) = (manifest.camera.width, manifest.camera.height);
    // Decoding dominates validation time; the first bad frame in index order is reported.
    if let Some(error) = frames
        .par_iter()
        .find_map_first(|row| check_image(root, row, width, height, options.max_image_side).err())
    {
        return Err(error);
    }

    let audio_start = manifest.audio.start_time;
    let spans = Spans {
        audio: TimeSpan {
            start: audio_start,
            end: audio_start + audio.duration_s,
        },
        frames: span_of(frames.iter().map(|r| r.timestamp)).ok_or(BundleError::FramesIndex {
            file: index_file.clone(),
            error: FramesIndexError::Empty,
        })?,
        poses: TimeSpan {
            start: trajectory.start_time(),
            end: trajectory.end_time(),
        },
    };
    check_overlap(&spans)?;

    let frames_kept = frames
        .iter()
        .filter(|r| trajectory.covers(r.timestamp))
        .count();
    let clips = clip_spans(
        audio_start,
        audio.sample_rate_hz,
        usize::try_from(audio.num_frames).unwrap_or(usize::MAX),
        SUMMARY_CLIP_SECONDS,
    );
    let clips_kept = clips
        .iter()
        .filter(|c| c.t_start >= spans.poses.start && c.t_end <= spans.poses.end)
        .count();

    let (bev, bev_source) = match manifest.bev {
        Some(bev) => (bev, BevSource::Manifest),
        None => (
            BevGrid::derive_from_camera(&manifest.camera_model()).ok_or(BundleError::NoBev)?,
            BevSource::Derived,
        ),
    };

    Ok(ValidatedBundle {
        root: root.to_path_buf(),
        frames_skipped: frames.len() - frames_kept,
        frames_kept,
        clips_skipped: clips.len() - clips_kept,
        clips_kept,
        manifest,
        bev,
        bev_source,
        audio,
        frames,
        spans,
        files,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(path: &str) -> ExtractedFile {
        ExtractedFile {
            path: path.to_string(),
            size: 1,
        }
    }

    #[test]
    fn the_root_is_the_archive_root_or_its_single_folder() {
        let dest = Path::new("/x");
        let (root, files) = locate_root(dest, &[file("recording.json"), file("a.wav")]).unwrap();
        assert_eq!((root.as_path(), files.len()), (dest, 2));
        let (root, files) = locate_root(
            dest,
            &[file("rec/recording.json"), file("rec/frames/a.png")],
        )
        .unwrap();
        assert_eq!(root, Path::new("/x/rec"));
        assert_eq!(files[1].path, "frames/a.png");
        assert!(locate_root(dest, &[file("a/recording.json"), file("b/x")]).is_err());
        assert!(locate_root(dest, &[file("a/b/recording.json")]).is_err());
    }

    #[test]
    fn overlap_needs_a_shared_instant() {
        let span = |start, end| TimeSpan { start, end };
        let ok = Spans {
            audio: span(0.0, 10.0),
            frames: span(5.0, 20.0),
            poses: span(9.0, 30.0),
        };
        assert!(check_overlap(&ok).is_ok());
        let bad = Spans {
            poses: span(10.5, 30.0),
            ..ok
        };
        assert!(check_overlap(&bad).is_err());
    }
}

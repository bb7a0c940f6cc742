//! The artifact folder written by preprocessing, and its reader for the later stages.
//!
//! ```text
//! manifest.json          format, parameters, grid, counts, spectrogram shape
//! clips.json             per clip: span, kept, ground point in world, patch window, spectrogram slot
//! frames.json            per frame: timestamp, kept, labelled cells, clips whose patch it gave
//! spectrograms.f32       kept clips' log-power spectrograms, little-endian f32, slot-major,
//!                        each bands × frames (frequency-major)
//! band_moments.json      per-band frame count, sum and sum of squares of those spectrograms,
//!                        merged over a dataset's recordings into its normalisation statistics
//! visibility.png         8-bit: 255 where the camera sees the BEV cell, 0 elsewhere
//! bev/NNNNNN.png         each kept frame in its BEV grid (RGB, black where unseen)
//! labels/NNNNNN.u32      each kept frame's weak labels: per cell, little-endian u32 clip index,
//!                        0xFFFFFFFF where no clip covers it
//! patches/NNNNNN.png     each clip's terrain patch (RGB), by clip index
//! ```

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

use super::{io_error, PreprocessError, PreprocessParams};
use crate::audio::{BandMoments, Spectrogram};
use crate::geometry::path::PathLabels;
use crate::geometry::BevGrid;
use crate::vision::PatchWindow;

pub const ARTIFACT_FORMAT: &str = "terrasense-preprocess/1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArtifactManifest {
    pub format: String,
    pub params: PreprocessParams,
    pub bev: BevGrid,
    pub sample_rate_hz: u32,
    pub spectrogram_bands: usize,
    pub spectrogram_frames: usize,
    pub clips: usize,
    pub clips_kept: usize,
    pub clips_skipped: usize,
    /// Kept clips whose ground no frame saw whole before the wheel reached it.
    pub clips_without_patch: usize,
    pub frames: usize,
    pub frames_kept: usize,
    pub frames_skipped: usize,
}

impl ArtifactManifest {
    pub(super) fn new(
        params: &PreprocessParams,
        bev: BevGrid,
        (bands, spec_frames): (usize, usize),
        sample_rate_hz: u32,
        clips: &[ClipRecord],
        frames: &[FrameRecord],
    ) -> Self {
        let clips_kept = clips.iter().filter(|c| c.kept).count();
        let frames_kept = frames.iter().filter(|f| f.kept).count();
        Self {
            format: ARTIFACT_FORMAT.to_string(),
            params: params.clone(),
            bev,
            sample_rate_hz,
            spectrogram_bands: bands,
            spectrogram_frames: spec_frames,
            clips: clips.len(),
            clips_kept,
            clips_skipped: clips.len() - clips_kept,
            clips_without_patch: clips.iter().filter(|c| c.kept && c.patch.is_none()).count(),
            frames: frames.len(),
            frames_kept,
            frames_skipped: frames.len() - frames_kept,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipRecord {
    pub index: usize,
    pub t_start: f64,
    pub t_end: f64,
    pub kept: bool,
    /// The contact point at the clip's middle time, in `world`.
    pub ground: Option<[f64; 2]>,
    #[serde(with = "patch_window")]
    pub patch: Option<PatchWindow>,
    /// Slot in spectrograms.f32.
    pub spectrogram: Option<usize>,
    /// The robot's mean ground speed over the clip (odometry distance / duration), m/s.
    /// Wheel sound changes with speed as much as with terrain; absent in artifacts written
    /// before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_m_s: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub index: usize,
    pub timestamp: f64,
    pub kept: bool,
    pub labelled_cells: usize,
    pub patches: Vec<usize>,
}

mod patch_window {
    use super::PatchWindow;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Repr {
        frame: usize,
        row0: usize,
        col0: usize,
        side_cells: usize,
    }

    pub fn serialize<S: Serializer>(w: &Option<PatchWindow>, s: S) -> Result<S::Ok, S::Error> {
        w.map(|w| Repr {
            frame: w.frame,
            row0: w.row0,
            col0: w.col0,
            side_cells: w.side_cells,
        })
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<PatchWindow>, D::Error> {
        Ok(Option::<Repr>::deserialize(d)?.map(|r| PatchWindow {
            frame: r.frame,
            row0: r.row0,
            col0: r.col0,
            side_cells: r.side_cells,
        }))
    }
}

pub(super) struct ArtifactWriter {
    root: PathBuf,
}

/// A failed write of an artifact image: an I/O error (a full disk) stays one, which a job
/// may retry; anything else is an encoding error.
fn image_error(path: &Path, e: image::ImageError) -> PreprocessError {
    let path = path.display().to_string();
    match e {
        image::ImageError::IoError(source) => PreprocessError::Io { path, source },
        other => PreprocessError::Encode {
            path,
            message: other.to_string(),
        },
    }
}

impl ArtifactWriter {
    pub(super) fn create(root: &Path) -> Result<Self, PreprocessError> {
        for sub in ["bev", "labels", "patches"] {
            let dir = root.join(sub);
            std::fs::create_dir_all(&dir).map_err(io_error(&dir))?;
        }
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    pub(super) fn write_spectrograms(
        &self,
        spectrograms: &[Spectrogram],
    ) -> Result<(), PreprocessError> {
        let mut moments = BandMoments::default();
        for s in spectrograms {
            // One STFT made them all: the band counts agree.
            let _ = moments.add(s);
        }
        self.write_json("band_moments.json", &moments)?;
        let path = self.root.join("spectrograms.f32");
        let file = std::fs::File::create(&path).map_err(io_error(&path))?;
        let mut out = BufWriter::new(file);
        for s in spectrograms {
            for v in &s.data {
                out.write_all(&v.to_le_bytes()).map_err(io_error(&path))?;
            }
        }
        out.flush().map_err(io_error(&path))
    }

    pub(super) fn write_frame(
        &self,
        index: usize,
        bev: &RgbImage,
        labels: &PathLabels,
    ) -> Result<(), PreprocessError> {
        let path = self.root.join(format!("bev/{index:06}.png"));
        bev.save(&path).map_err(|e| image_error(&path, e))?;
        let path = self.root.join(format!("labels/{index:06}.u32"));
        let bytes: Vec<u8> = labels.clip.iter().flat_map(|c| c.to_le_bytes()).collect();
        std::fs::write(&path, bytes).map_err(io_error(&path))
    }

    pub(super) fn write_patch(
        &self,
        clip: usize,
        bev: &RgbImage,
        w: &PatchWindow,
    ) -> Result<(), PreprocessError> {
        let side = w.side_cells as u32;
        let patch =
            image::imageops::crop_imm(bev, w.col0 as u32, w.row0 as u32, side, side).to_image();
        let path = self.root.join(format!("patches/{clip:06}.png"));
        patch.save(&path).map_err(|e| image_error(&path, e))
    }

    pub(super) fn write_visibility(
        &self,
        visible: &[bool],
        width: usize,
        height: usize,
    ) -> Result<(), PreprocessError> {
        let pixels = visible.iter().map(|&v| if v { 255 } else { 0 }).collect();
        let path = self.root.join("visibility.png");
        let image = GrayImage::from_raw(width as u32, height as u32, pixels).ok_or_else(|| {
            PreprocessError::Encode {
                path: path.display().to_string(),
                message: "size mismatch".into(),
            }
        })?;
        image.save(&path).map_err(|e| image_error(&path, e))
    }

    pub(super) fn finish(
        &self,
        manifest: &ArtifactManifest,
        clips: &[ClipRecord],
        frames: &[FrameRecord],
    ) -> Result<(), PreprocessError> {
        self.write_json("clips.json", clips)?;
        self.write_json("frames.json", frames)?;
        // Written last: a folder with manifest.json is complete.
        self.write_json("manifest.json", manifest)
    }

    fn write_json<T: Serialize + ?Sized>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), PreprocessError> {
        let path = self.root.join(name);
        let bytes = serde_json::to_vec_pretty(value).map_err(|e| PreprocessError::Io {
            path: path.display().to_string(),
            source: e.into(),
        })?;
        std::fs::write(&path, bytes).map_err(io_error(&path))
    }
}

/// Read access to a complete artifact folder.
#[derive(Debug, Clone)]
pub struct Artifacts {
    pub root: PathBuf,
    pub manifest: ArtifactManifest,
    pub clips: Vec<ClipRecord>,
    pub frames: Vec<FrameRecord>,
}

impl Artifacts {
    pub fn open(root: &Path) -> Result<Self, PreprocessError> {
        let read = |name: &str| -> Result<Vec<u8>, PreprocessError> {
            let path = root.join(name);
            std::fs::read(&path).map_err(io_error(&path))
        };
        let parse_error = |name: &str, e: serde_json::Error| PreprocessError::Io {
            path: root.join(name).display().to_string(),
            source: e.into(),
        };
        let manifest: ArtifactManifest = serde_json::from_slice(&read("manifest.json")?)
            .map_err(|e| parse_error("manifest.json", e))?;
        let clips = serde_json::from_slice(&read("clips.json")?)
            .map_err(|e| parse_error("clips.json", e))?;
        let frames = serde_json::from_slice(&read("frames.json")?)
            .map_err(|e| parse_error("frames.json", e))?;
        Ok(Self {
            root: root.to_path_buf(),
            manifest,
            clips,
            frames,
        })
    }

    /// All kept clips' spectrograms, in slot order.
    pub fn spectrograms(&self) -> Result<Vec<Spectrogram>, PreprocessError> {
        let path = self.root.join("spectrograms.f32");
        let bytes = std::fs::read(&path).map_err(io_error(&path))?;
        let (bands, frames) = (
            self.manifest.spectrogram_bands,
            self.manifest.spectrogram_frames,
        );
        let per = bands * frames;
        let values: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if per == 0 || !values.len().is_multiple_of(per) {
            return Ok(Vec::new());
        }
        Ok(values
            .chunks_exact(per)
            .map(|c| Spectrogram {
                bands,
                frames,
                data: c.to_vec(),
            })
            .collect())
    }

    /// The per-band moments of this recording's spectrograms (see [`BandMoments::merge`]).
    pub fn band_moments(&self) -> Result<BandMoments, PreprocessError> {
        let path = self.root.join("band_moments.json");
        let bytes = std::fs::read(&path).map_err(io_error(&path))?;
        serde_json::from_slice(&bytes).map_err(|e| PreprocessError::Io {
            path: path.display().to_string(),
            source: e.into(),
        })
    }

    pub fn bev_path(&self, frame: usize) -> PathBuf {
        self.root.join(format!("bev/{frame:06}.png"))
    }

    pub fn patch_path(&self, clip: usize) -> PathBuf {
        self.root.join(format!("patches/{clip:06}.png"))
    }

    /// A kept frame's weak labels (clip index per cell, `NO_CLIP` where none).
    pub fn labels(&self, frame: usize) -> Result<Vec<u32>, PreprocessError> {
        let path = self.root.join(format!("labels/{frame:06}.u32"));
        let bytes = std::fs::read(&path).map_err(io_error(&path))?;
        Ok(bytes
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }
}

//! `recording.json`: the manifest of a recording bundle (public contract, §2).

use serde::{Deserialize, Serialize};

use crate::geometry::bev::{BevError, BevGrid};
use crate::geometry::camera::{CameraModel, Distortion};
use crate::geometry::pose::pose_from_xyzw;

/// The only bundle format this service reads.
pub const FORMAT: &str = "terrasense-recording/1";
/// Ground within this distance of the trajectory counts as traversed, when the manifest is silent.
pub const DEFAULT_FOOTPRINT_RADIUS_M: f64 = 0.4;
/// The contract allows any sample rate from 8 kHz up.
pub const MIN_SAMPLE_RATE_HZ: u32 = 8_000;

/// The manifest as written in the bundle. Unknown fields are accepted and ignored, so that
/// robots may add their own metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub robot_id: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub audio: AudioRef,
    pub frames: FramesRef,
    pub poses: PosesRef,
    pub camera: CameraSpec,
    #[serde(default)]
    pub robot: RobotSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bev: Option<BevGrid>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AudioRef {
    pub file: String,
    /// Timestamp of the WAV's first sample, seconds.
    pub start_time: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FramesRef {
    pub index: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PosesRef {
    pub file: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<[f64; 5]>,
    pub base_to_camera: RigidTransform,
}

/// `p_parent = R(rotation_xyzw) · p_child + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RigidTransform {
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub footprint_radius_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub audio_contact_point: Option<[f64; 2]>,
}

impl RobotSpec {
    pub fn footprint_radius_m(&self) -> f64 {
        self.footprint_radius_m
            .unwrap_or(DEFAULT_FOOTPRINT_RADIUS_M)
    }

    pub fn audio_contact_point(&self) -> [f64; 2] {
        self.audio_contact_point.unwrap_or([0.0, 0.0])
    }
}

/// Why a manifest was rejected. `field` is a dotted path into `recording.json`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ManifestError {
    #[error("line {line}, column {column}: {message}")]
    Syntax {
        line: usize,
        column: usize,
        message: String,
    },
    #[error("field `{field}`: {message}")]
    Field { field: String, message: String },
}

impl ManifestError {
    fn field(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Field {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The manifest field at fault, when one is known.
    pub fn field_name(&self) -> Option<&str> {
        match self {
            Self::Field { field, .. } => Some(field),
            Self::Syntax { .. } => None,
        }
    }
}

impl Manifest {
    /// Parses and validates `recording.json`.
    pub fn parse(bytes: &[u8]) -> Result<Self, ManifestError> {
        let manifest: Manifest = serde_json::from_slice(bytes).map_err(|e| {
            let message = e.to_string();
            // serde's message for a missing or mistyped field names it; keep it whole.
            ManifestError::Syntax {
                line: e.line(),
                column: e.column(),
                message,
            }
        })?;
        manifest.validate()?;
        Ok(manifest)
    }

    /// Checks every value the contract constrains.
    pub fn validate(&self) -> Result<(), ManifestError> {
        if self.format != FORMAT {
            return Err(ManifestError::field(
                "format",
                format!("expected {FORMAT:?}, found {:?}", self.format),
            ));
        }
        if self.robot_id.trim().is_empty() {
            return Err(ManifestError::field("robot_id", "must not be empty"));
        }
        check_relative_path("audio.file", &self.audio.file)?;
        check_relative_path("frames.index", &self.frames.index)?;
        check_relative_path("poses.file", &self.poses.file)?;
        check_finite("audio.start_time", self.audio.start_time)?;
        self.camera.validate()?;
        if let Some(r) = self.robot.footprint_radius_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(ManifestError::field(
                    "robot.footprint_radius_m",
                    "must be a positive number of metres",
                ));
            }
        }
        if let Some([x, y]) = self.robot.audio_contact_point {
            check_finite("robot.audio_contact_point[0]", x)?;
            check_finite("robot.audio_contact_point[1]", y)?;
        }
        if let Some(bev) = &self.bev {
            bev.validate()
                .map_err(|e| ManifestError::field(bev_field(&e), e.to_string()))?;
        }
        Ok(())
    }

    /// The camera model the geometry works with.
    pub fn camera_model(&self) -> CameraModel {
        self.camera.model()
    }
}

fn bev_field(e: &BevError) -> String {
    let name = match e {
        BevError::NotFinite { field } => field,
        BevError::NonPositiveResolution => "resolution_m",
        BevError::EmptyRange { max_field, .. } => max_field,
        BevError::TooLarge { .. } => "resolution_m",
    };
    format!("bev.{name}")
}

impl CameraSpec {
    /// Errors name the field (`camera.fx`, …).
    pub fn validate(&self) -> Result<(), ManifestError> {
        if self.width == 0 || self.height == 0 || self.width > 16_384 || self.height > 16_384 {
            return Err(ManifestError::field(
                "camera.width",
                "width and height must be between 1 and 16384 pixels",
            ));
        }
        for (field, v) in [("camera.fx", self.fx), ("camera.fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ManifestError::field(
                    field,
                    "must be a positive number of pixels",
                ));
            }
        }
        check_finite("camera.cx", self.cx)?;
        check_finite("camera.cy", self.cy)?;
        if let Some(d) = self.distortion {
            for (k, v) in d.iter().enumerate() {
                check_finite(&format!("camera.distortion[{k}]"), *v)?;
            }
        }
        let t = &self.base_to_camera;
        for (k, v) in t.translation.iter().enumerate() {
            check_finite(&format!("camera.base_to_camera.translation[{k}]"), *v)?;
        }
        if pose_from_xyzw(t.translation, t.rotation_xyzw).is_none() {
            return Err(ManifestError::field(
                "camera.base_to_camera.rotation_xyzw",
                "must be a finite quaternion of non-zero norm",
            ));
        }
        if t.translation[2] <= 0.0 {
            return Err(ManifestError::field(
                "camera.base_to_camera.translation[2]",
                "the camera must be above the ground (z > 0)",
            ));
        }
        Ok(())
    }

    /// Call only on a validated spec.
    pub fn model(&self) -> CameraModel {
        let t = &self.base_to_camera;
        CameraModel {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            distortion: Distortion::from_array(self.distortion.unwrap_or([0.0; 5])),
            base_to_camera: pose_from_xyzw(t.translation, t.rotation_xyzw).unwrap_or_default(),
        }
    }
}

fn check_finite(field: &str, v: f64) -> Result<(), ManifestError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ManifestError::field(field, "must be a finite number"))
    }
}

/// A bundle path: relative, no `..` or empty components, no backslashes.
fn check_relative_path(field: &str, path: &str) -> Result<(), ManifestError> {
    let bad = path.is_empty()
        || path.starts_with('/')
        || path.contains('\\')
        || path.split('/').any(|p| p == ".." || p.is_empty());
    if bad {
        return Err(ManifestError::field(
            field,
            format!("must be a relative path inside the bundle, found {path:?}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The contract's example manifest, verbatim.
    pub(crate) const EXAMPLE: &str = r#"{
      "format": "terrasense-recording/1",
      "robot_id": "obelix-01",
      "name": "optional free text",
      "audio":  { "file": "audio.wav", "start_time": 1700000000.0 },
      "frames": { "index": "frames.csv" },
      "poses":  { "file": "poses.tum" },
      "camera": {
        "width": 640, "height": 480,
        "fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5,
        "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
        "base_to_camera": { "translation": [0.3, 0.0, 0.8],
                            "rotation_xyzw": [-0.612372, 0.612372, -0.353553, 0.353553] }
      },
      "robot": { "footprint_radius_m": 0.4, "audio_contact_point": [0.0, 0.0] },
      "bev": { "x_min_m": 1.0, "x_max_m": 5.0, "y_min_m": -2.0, "y_max_m": 2.0, "resolution_m": 0.02 }
    }"#;

    #[test]
    fn the_contract_example_parses() {
        let m = Manifest::parse(EXAMPLE.as_bytes()).unwrap();
        assert_eq!(m.robot_id, "obelix-01");
        assert_eq!(m.bev.unwrap().width(), 200);
        assert_eq!(m.robot.footprint_radius_m(), 0.4);
    }

    #[test]
    fn optional_blocks_take_their_defaults() {
        let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("robot");
        o.remove("bev");
        o.remove("name");
        o["camera"].as_object_mut().unwrap().remove("distortion");
        let m = Manifest::parse(v.to_string().as_bytes()).unwrap();
        assert_eq!(m.robot.footprint_radius_m(), DEFAULT_FOOTPRINT_RADIUS_M);
        assert_eq!(m.robot.audio_contact_point(), [0.0, 0.0]);
        assert!(m.camera_model().distortion.is_zero());
    }

    #[test]
    fn errors_name_the_field() {
        let bad = EXAMPLE.replace("terrasense-recording/1", "terrasense-recording/2");
        assert_eq!(
            Manifest::parse(bad.as_bytes()).unwrap_err().field_name(),
            Some("format")
        );
        let bad = EXAMPLE.replace("\"fx\": 500.0", "\"fx\": -1.0");
        assert_eq!(
            Manifest::parse(bad.as_bytes()).unwrap_err().field_name(),
            Some("camera.fx")
        );
        let bad = EXAMPLE.replace("\"audio.wav\"", "\"../audio.wav\"");
        assert_eq!(
            Manifest::parse(bad.as_bytes()).unwrap_err().field_name(),
            Some("audio.file")
        );
        let bad = EXAMPLE.replace("\"resolution_m\": 0.02", "\"resolution_m\": 0.0");
        assert_eq!(
            Manifest::parse(bad.as_bytes()).unwrap_err().field_name(),
            Some("bev.resolution_m")
        );
    }

    #[test]
    fn syntax_errors_give_line_and_column() {
        let bad = EXAMPLE.replace("\"robot_id\": \"obelix-01\",", "\"robot_id\": obelix,");
        match Manifest::parse(bad.as_bytes()).unwrap_err() {
            ManifestError::Syntax { line, .. } => assert_eq!(line, 3),
            e => panic!("{e:?}"),
        }
    }
}

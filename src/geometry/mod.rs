//! Geometry of the method: robot poses over time, the pinhole camera with plumb_bob
//! distortion, and the bird's-eye-view (BEV) grid on the ground plane of `base_link`.
//!
//! Frames and units follow the public contract (REP-103): `world` and `base_link` are
//! right-handed, z up; the camera optical frame has z forward, x right, y down; pixels are
//! OpenCV's, (0, 0) the centre of the top-left pixel. Everything is metres, seconds, radians.

pub mod bev;
pub mod camera;
pub mod path;
pub mod pose;

pub use bev::{BevCell, BevGrid};
pub use camera::{CameraModel, Distortion};
pub use pose::{Pose, Trajectory, TumError};

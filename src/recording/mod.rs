//! The recording bundle of the public contract (`terrasense-recording/1`): its manifest,
//! frame index and the rules that tie audio, frames and poses to one clock.
//!
//! [`archive`] unpacks an uploaded bundle safely; [`bundle`] validates it; [`bag`] reads a
//! ROS 2 bag into a bundle.

pub mod archive;
pub mod bag;
pub mod bundle;
pub mod clips;
pub mod frames_index;
pub mod manifest;
pub mod tar_guard;
pub mod wav_check;

pub use clips::{clip_spans, ClipSpan};
pub use manifest::{Manifest, ManifestError, FORMAT};

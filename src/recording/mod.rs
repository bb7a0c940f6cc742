//! The recording bundle of the public contract (`terrasense-recording/1`): its manifest,
//! frame index and the rules that tie audio, frames and poses to one clock.
//!
//! This module only describes and validates; reading archives lives in [`bundle`].

pub mod clips;
pub mod manifest;

pub use clips::{clip_spans, ClipSpan};
pub use manifest::{Manifest, ManifestError, FORMAT};

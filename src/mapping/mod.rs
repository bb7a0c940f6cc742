//! The semantic terrain map: the step after segmentation that fuses every frame's predicted
//! BEV class mask into one raster of the world by the frame's pose (issue 7), which routes
//! are then planned on ([`crate::planning`]).
//!
//! [`MapBuilder`] takes frames one at a time and votes their seen pixels into world cells
//! (majority, or Bayesian fusion of the softmax); [`MapBuilder::finish`] gives a
//! [`FusedMap`]. [`export`] writes it for clients: the contract's grey class raster, a color
//! picture, a nav2 `map_server` pair and GeoJSON routes. [`consensus`] labels training frames
//! from the map of their own predictions, for self-training. See docs/mapping.md.

pub mod consensus;
pub mod export;
pub mod fusion;

pub use consensus::{self_training_labeller, MapConsensus};
pub use export::Nav2Mode;
pub use fusion::{
    doubtful_as_unknown, CellEvidence, FrameLabels, FusedMap, Fusion, MapBuilder, MapError,
    MapParams, VoteStats,
};

//! Vision on the ground plane: camera frames warped into bird's-eye views, the terrain
//! patches under each audio clip's ground point (the visual side of the triplets, paper
//! §III-C), the CNN features of those patches, and color constancy per recording.

pub mod bev_warp;
pub mod color;
pub mod efficientnet;
pub mod patches;

pub use bev_warp::{BevImage, BevWarp, WarpError};
pub use color::{ClassColors, ColorGains, GroundColor, LinearRgb};
pub use patches::{choose_patch, PatchWindow, VisibilityIndex};

//! Offline experiments on simulated drives: the paper's tables reproduced on the simulator's
//! ground truth. They call the library directly (no service), cache every drive's
//! simulation, preprocessing and patch features under a work folder, and write Markdown
//! results under `docs/results/`. `ladder` runs the whole method with each stage in turn
//! replaced by its ground truth (issue 11); `seed_spread` puts a mean and a worst seed on one
//! segmentation training configuration; `costs_from_sound` routes by costs from the clips'
//! roughness against named costs on the true map (issue 17).

pub mod clustering;
pub mod costs_from_sound;
pub mod drives;
pub mod ladder;
pub mod perspective;
pub mod route_picture;
pub mod seed_spread;
pub mod segmentation;

pub use drives::{
    prepare_drive, read_assignments, write_assignments, ClipAssignment, DriveSpec, ExperimentError,
    PatchFeatures, PreparedDrive,
};

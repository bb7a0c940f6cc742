//! Self-supervised terrain segmentation (paper §III-E): the audio clusters of the clips under
//! the robot's later path label the pixels of each bird's-eye view (weak labels), and a
//! segmentation network (EfficientNet-Lite0 encoder with ImageNet weights, a light
//! DeepLabv3+-style decoder) learns from them to label every visible pixel of a frame.
//!
//! [`labels`] turns weak-label maps and dense masks into u8 label images and computes class
//! weights; [`model`] is the network; [`loss`] the class-weighted cross-entropy that ignores
//! unlabelled pixels; [`augment`] the label-preserving augmentations; [`train`] the training
//! loop (also fine-tuning from an existing model) and model version folders; [`self_training`]
//! where the labels of its second phase come from; [`predict`]
//! inference and the mask, color and confidence PNGs.

pub mod augment;
mod averaging;
mod deeplab;
pub mod drift;
mod fast_scnn;
pub mod labels;
pub mod loss;
pub mod model;
pub mod predict;
pub mod probabilities;
pub mod self_training;
pub mod train;

use std::path::PathBuf;

pub use augment::{AugmentConfig, Augmenter};
pub use drift::Drift;
pub use labels::{
    class_histogram, class_weights, dense_labels, pseudo_labels, weak_label_image, ClipClusters,
    IGNORE, WEIGHT_C,
};
pub use loss::weighted_cross_entropy;
pub use model::{Architecture, SegNet, SegNetConfig};
pub use predict::{color_png, confidence_png, mask_png, palette, Prediction};
pub use self_training::{ConfidentPredictions, PseudoLabeller, PseudoLabels, SelfTraining};
pub use train::{
    train, train_self_labelled, train_self_labelled_and_last_iterate, EpochStats, Lineage,
    NoProgress, SegSample, SegmentationConfig, SegmentationModel, TrainConfig, TrainProgress,
    TrainingCurve,
};

#[derive(Debug, thiserror::Error)]
pub enum SegmentationError {
    #[error("segmentation config: {field} {message}")]
    Config {
        field: &'static str,
        message: String,
    },
    #[error("no training samples")]
    NoSamples,
    #[error("no labelled pixel in the training samples")]
    NoLabels,
    #[error("sample {index} is {width}×{height} with {labels} labels; expected {expected_width}×{expected_height}")]
    SampleSize {
        index: usize,
        width: u32,
        height: u32,
        labels: usize,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("image is {width}×{height} but the visibility mask has {visible} cells")]
    VisibilitySize {
        width: u32,
        height: u32,
        visible: usize,
    },
    #[error("image is empty ({width}×{height})")]
    EmptyImage { width: u32, height: u32 },
    #[error("the initial model has {found} classes, the config asks for {expected}")]
    InitClasses { found: i64, expected: i64 },
    #[error("training diverged: the loss of epoch {epoch} is not finite")]
    NotFinite { epoch: usize },
    #[error("training cancelled before epoch {epoch}")]
    Cancelled { epoch: usize },
    #[error(
        "EfficientNet-Lite0 ImageNet weights not found at {}: run `make setup` or set \
         TERRASENSE_WEIGHTS",
        path.display()
    )]
    WeightsMissing { path: PathBuf },
    #[error("{}: variable {name} missing from the ImageNet weights", path.display())]
    WeightsKey { path: PathBuf, name: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("a segmentation model converted for inference cannot be trained, copied or saved")]
    InferenceOnly,
    #[error("{}: {source}", path.display())]
    Weights {
        path: PathBuf,
        source: tch::TchError,
    },
    #[error("PNG encoding: {0}")]
    Png(#[from] image::ImageError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("self-training labels: {0}")]
    PseudoLabels(String),
}

//! The audio embedding of the method (paper §III-D): a convolutional encoder on a clip's
//! normalised log-power spectrogram, trained with the triplet loss on triplets that the visual
//! side formed (SE), optionally together with a mirrored decoder's reconstruction loss (SE-R).
//! Its embeddings are what k-means clusters into terrain classes.
//!
//! [`model`] holds the networks and their configuration, [`loss`] the losses, [`adadelta`] the
//! optimiser of the paper, [`train`] the training loop, save/load of model versions and
//! inference; [`input`] turns stored spectrograms into the encoder's view (linear or mel),
//! [`augment`] draws training views at other frequency scales and gains;
//! [`baselines`] fine-tunes autoencoders into DEC, IDEC and DCEC; [`triplets`] forms the triplets from the clips' visual embeddings (paper §III-C).

pub mod adadelta;
pub mod augment;
pub mod baselines;
pub mod input;
pub mod loss;
pub mod model;
pub mod train;
pub mod triplets;

use std::path::PathBuf;

pub use adadelta::{AdaDelta, AdaDeltaConfig};
pub use augment::SpectrumAugment;
pub use baselines::{
    fine_tune, DeepClustering, DeepClusteringConfig, DeepClusteringMethod, FineTuneOptimiser,
};
pub use loss::{combined_loss, reconstruction_loss, triplet_loss};
pub use model::{
    EmbeddingConfig, InputFeatures, NetConfig, Reconstruct, SeModel, SpectrogramDecoder,
    SpectrogramEncoder, TrainConfig,
};
pub use train::{
    train, train_from_visual, EpochLoss, EpochTriplets, NoProgress, TrainProgress,
    TrainedEmbedding, TrainingCurve, Triplet,
};

#[derive(Debug, thiserror::Error)]
pub enum EmbeddingError {
    #[error("embedding config: {field} {message}")]
    Config {
        field: &'static str,
        message: String,
    },
    #[error("no spectrograms to train on")]
    NoSpectrograms,
    #[error("spectrogram {index} is {bands}×{frames}, the model expects {expected_bands}×{expected_frames}")]
    Shape {
        index: usize,
        bands: usize,
        frames: usize,
        expected_bands: usize,
        expected_frames: usize,
    },
    #[error("spectrogram {index} holds {found} values, not bands × frames = {expected}")]
    DataLength {
        index: usize,
        found: usize,
        expected: usize,
    },
    #[error("no triplets: the triplet loss (beta > 0) needs at least one")]
    NoTriplets,
    #[error("triplet {triplet} names clip {clip}, but there are only {clips} spectrograms")]
    TripletIndex {
        triplet: usize,
        clip: usize,
        clips: usize,
    },
    #[error("training diverged: the loss of epoch {epoch} is not finite")]
    NotFinite { epoch: usize },
    #[error("training cancelled before epoch {epoch}")]
    Cancelled { epoch: usize },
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
    #[error("{}: {source}", path.display())]
    Weights {
        path: PathBuf,
        source: tch::TchError,
    },
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("redrawing triplets: {0}")]
    Triplets(#[from] triplets::TripletError),
}

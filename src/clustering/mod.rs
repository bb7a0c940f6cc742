//! Clustering of embeddings into the dataset's K terrain classes.
//!
//! The method clusters twice: the clips' visual patch embeddings, to form triplets (the
//! negative comes from a different visual cluster), and the learned audio embeddings, whose
//! clusters become the terrain labels. Both use k-means ([`kmeans`]), the audio side with more
//! restarts, or a Gaussian mixture on principal components ([`mixture`]) or self-tuning
//! spectral clustering ([`spectral`]), behind one fitted model that also assigns new clips
//! ([`terrains`]).
//! The audio k-means runs with up to three clusters more than K and merges back the clusters
//! whose terrain patches look the same ([`look`]).
//! K itself can be chosen from the embeddings ([`k_choice`]).
//! Triplet forming also needs exact nearest neighbours in embedding space ([`nearest`]).

pub mod k_choice;
pub mod kmeans;
pub mod look;
pub mod mixture;
pub mod nearest;
pub mod pca;
pub mod scatter;
pub mod spectral;
pub mod terrains;

pub use kmeans::{fit_kmeans, fit_kmeans_array, ClusteringError, KMeansFit, KMeansParams};
pub use mixture::{fit_mixture, MixtureFit, MixtureModel, MixtureParams};
pub use nearest::{Neighbour, NeighbourIndex};
pub use spectral::{fit_spectral, SpectralFit, SpectralModel, SpectralParams};
pub use terrains::{
    cluster_terrains, cluster_terrains_by_look, most_confident, Assignment, ClusteringMethod,
    TerrainClustering, TerrainFit, TerrainModel, AUDIO_KMEANS_RUNS, LABEL_SHARE,
};

//! Clustering of embeddings into the dataset's K terrain classes.
//!
//! The method clusters twice: the clips' visual patch embeddings, to form triplets (the
//! negative comes from a different visual cluster), and the learned audio embeddings, whose
//! clusters become the terrain labels. Both use k-means ([`kmeans`]); triplet forming also needs
//! exact nearest neighbours in embedding space ([`nearest`]).

pub mod kmeans;
pub mod nearest;
pub mod scatter;

pub use kmeans::{fit_kmeans, fit_kmeans_array, ClusteringError, KMeansFit, KMeansParams};
pub use nearest::{Neighbour, NeighbourIndex};

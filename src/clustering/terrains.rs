//! Clustering of audio embeddings into terrains, by the chosen method, as one fitted model
//! that also assigns clips it has never seen (new recordings, fine-tuning).

use serde::{Deserialize, Serialize};

use super::mixture::{fit_mixture, MixtureModel, MixtureParams};

use super::kmeans::cluster_sizes;
use super::scatter::nearest_centroid;
use super::{fit_kmeans, ClusteringError, KMeansParams};

/// How the embeddings are clustered. The default is k-means with [`AUDIO_KMEANS_RUNS`]
/// restarts; the Gaussian mixture is the alternative for terrains stretched by speed
/// (docs/embedding.md measures both).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum TerrainClustering {
    GaussianMixture(MixtureParams),
    KMeans(KMeansParams),
}

/// k-means restarts for the audio embeddings. With linfa's 10 the kept run's inertia was up
/// to 11 % above the best of 100 on SE-R embeddings of 5-minute drives, and its accuracy up to
/// 13 points lower (docs/embedding.md); 100 runs of a few thousand 128-d points take well under
/// a second.
pub const AUDIO_KMEANS_RUNS: usize = 100;

impl TerrainClustering {
    /// The default method's default parameters for `k` terrains.
    pub fn with_k(k: usize) -> Self {
        Self::KMeans(KMeansParams {
            n_runs: AUDIO_KMEANS_RUNS,
            ..KMeansParams::with_k(k)
        })
    }

    pub fn k(&self) -> usize {
        match self {
            Self::GaussianMixture(p) => p.k,
            Self::KMeans(p) => p.k,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::GaussianMixture(_) => "gaussian_mixture",
            Self::KMeans(_) => "kmeans",
        }
    }
}

/// A fitted clustering: what assigns an embedding to a terrain cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum TerrainModel {
    GaussianMixture(MixtureModel),
    /// k-means: the nearest centroid.
    KMeans {
        centroids: Vec<Vec<f32>>,
    },
}

impl TerrainModel {
    pub fn k(&self) -> usize {
        match self {
            Self::GaussianMixture(m) => m.k(),
            Self::KMeans { centroids } => centroids.len(),
        }
    }

    /// The cluster of each embedding.
    pub fn assign_all(&self, embeddings: &[Vec<f32>]) -> Result<Vec<usize>, ClusteringError> {
        match self {
            Self::GaussianMixture(m) => m.assign_all(embeddings),
            Self::KMeans { centroids } => embeddings
                .iter()
                .map(|e| {
                    if centroids.first().is_some_and(|c| c.len() != e.len()) {
                        return Err(ClusteringError::RaggedEmbedding {
                            row: 0,
                            expected: centroids[0].len(),
                            found: e.len(),
                        });
                    }
                    nearest_centroid(centroids, e).ok_or(ClusteringError::Empty)
                })
                .collect(),
        }
    }

    /// A representative point of each cluster in embedding space.
    pub fn centroids(&self) -> Vec<Vec<f32>> {
        match self {
            Self::GaussianMixture(m) => m.centroids(),
            Self::KMeans { centroids } => centroids.clone(),
        }
    }
}

/// The result of [`cluster_terrains`].
#[derive(Debug, Clone, PartialEq)]
pub struct TerrainFit {
    /// Cluster of each embedding, in `[0, k)`.
    pub assignments: Vec<usize>,
    pub model: TerrainModel,
    /// The method's own measure of fit: the k-means inertia or the mixture's mean
    /// log-likelihood.
    pub fit_measure: (&'static str, f64),
}

impl TerrainFit {
    /// Number of embeddings in each cluster.
    pub fn cluster_sizes(&self) -> Vec<usize> {
        cluster_sizes(&self.assignments, self.model.k())
    }
}

/// Clusters the embeddings (rows) into terrains.
pub fn cluster_terrains(
    embeddings: &[Vec<f32>],
    params: &TerrainClustering,
) -> Result<TerrainFit, ClusteringError> {
    match params {
        TerrainClustering::GaussianMixture(p) => {
            let fit = fit_mixture(embeddings, p)?;
            Ok(TerrainFit {
                assignments: fit.assignments,
                model: TerrainModel::GaussianMixture(fit.model),
                fit_measure: ("mean_log_likelihood", fit.log_likelihood),
            })
        }
        TerrainClustering::KMeans(p) => {
            let fit = fit_kmeans(embeddings, p)?;
            Ok(TerrainFit {
                assignments: fit.assignments,
                model: TerrainModel::KMeans {
                    centroids: fit.centroids,
                },
                fit_measure: ("inertia", fit.inertia),
            })
        }
    }
}

//! Clustering of audio embeddings into terrains, by the chosen method, as one fitted model
//! that also assigns clips it has never seen (new recordings, fine-tuning).

use serde::{Deserialize, Serialize};

use super::mixture::{fit_mixture, MixtureModel, MixtureParams};
use super::spectral::{fit_spectral, SpectralModel, SpectralParams};

use super::kmeans::cluster_sizes;
use super::look::fit_kmeans_merged_by_look;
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
    /// Self-tuning spectral clustering ([`super::spectral`]).
    Spectral(SpectralParams),
}

/// k-means restarts for the audio embeddings. With linfa's 10 the kept run's inertia was up
/// to 11 % above the best of 100 on SE-R embeddings of 5-minute drives, and its accuracy up to
/// 13 points lower (docs/embedding.md); 100 runs of a few thousand 128-d points take well under
/// a second.
pub const AUDIO_KMEANS_RUNS: usize = 100;

/// The clustering methods, by name (`kmeans`, `gaussian_mixture`, `spectral`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClusteringMethod {
    #[default]
    Kmeans,
    GaussianMixture,
    Spectral,
}

impl std::str::FromStr for ClusteringMethod {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        serde_json::from_value(serde_json::Value::String(name.to_string()))
            .map_err(|_| format!("`kmeans`, `gaussian_mixture` or `spectral`, not `{name}`"))
    }
}

impl TerrainClustering {
    /// The default method's default parameters for `k` terrains.
    pub fn with_k(k: usize) -> Self {
        Self::with_method(ClusteringMethod::default(), k)
    }

    /// `method`'s default parameters for `k` terrains.
    pub fn with_method(method: ClusteringMethod, k: usize) -> Self {
        match method {
            ClusteringMethod::Kmeans => Self::KMeans(KMeansParams {
                n_runs: AUDIO_KMEANS_RUNS,
                ..KMeansParams::with_k(k)
            }),
            ClusteringMethod::GaussianMixture => Self::GaussianMixture(MixtureParams::with_k(k)),
            ClusteringMethod::Spectral => Self::Spectral(SpectralParams::with_k(k)),
        }
    }

    pub fn k(&self) -> usize {
        match self {
            Self::GaussianMixture(p) => p.k,
            Self::KMeans(p) => p.k,
            Self::Spectral(p) => p.k,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::GaussianMixture(_) => "gaussian_mixture",
            Self::KMeans(_) => "kmeans",
            Self::Spectral(_) => "spectral",
        }
    }
}

/// A fitted clustering: what assigns an embedding to a terrain cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum TerrainModel {
    GaussianMixture(MixtureModel),
    /// k-means: the nearest centroid's cluster.
    KMeans {
        centroids: Vec<Vec<f32>>,
        /// The cluster of each centroid where two were merged by look ([`super::look`]);
        /// absent, centroid `i` is cluster `i` (and in clusterings stored before merging).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cluster_of: Option<Vec<usize>>,
    },
    /// Spectral clustering: the vote of the nearest clustered clips.
    Spectral(SpectralModel),
}

impl TerrainModel {
    pub fn k(&self) -> usize {
        match self {
            Self::GaussianMixture(m) => m.k(),
            Self::KMeans {
                centroids,
                cluster_of,
            } => cluster_of
                .as_ref()
                .and_then(|c| c.iter().max())
                .map_or(centroids.len(), |&top| top + 1),
            Self::Spectral(m) => m.k,
        }
    }

    /// The cluster of each embedding.
    pub fn assign_all(&self, embeddings: &[Vec<f32>]) -> Result<Vec<usize>, ClusteringError> {
        match self {
            Self::GaussianMixture(m) => m.assign_all(embeddings),
            Self::KMeans {
                centroids,
                cluster_of,
            } => embeddings
                .iter()
                .map(|e| {
                    if centroids.first().is_some_and(|c| c.len() != e.len()) {
                        return Err(ClusteringError::RaggedEmbedding {
                            row: 0,
                            expected: centroids[0].len(),
                            found: e.len(),
                        });
                    }
                    let nearest = nearest_centroid(centroids, e).ok_or(ClusteringError::Empty)?;
                    Ok(terrain_of_centroid(cluster_of.as_deref(), nearest))
                })
                .collect(),
            Self::Spectral(m) => Ok(m
                .assign_with_confidence(embeddings)?
                .into_iter()
                .map(|a| a.cluster)
                .collect()),
        }
    }

    /// The cluster of each embedding and how clearly it belongs there, in [0, 1]: for k-means
    /// the relative margin (d₂ − d₁) / (d₂ + d₁) between the distances to the nearest and the
    /// second-nearest centroid, for a mixture the chosen component's posterior, for spectral
    /// clustering the winning share of the nearest clustered clips' vote.
    pub fn assign_with_confidence(
        &self,
        embeddings: &[Vec<f32>],
    ) -> Result<Vec<Assignment>, ClusteringError> {
        match self {
            Self::GaussianMixture(m) => Ok(m
                .assign_with_posterior(embeddings)?
                .into_iter()
                .map(|(cluster, p)| Assignment {
                    cluster,
                    confidence: p as f32,
                })
                .collect()),
            Self::KMeans {
                centroids,
                cluster_of,
            } => {
                let clusters = self.assign_all(embeddings)?;
                let of = |c: usize| terrain_of_centroid(cluster_of.as_deref(), c);
                Ok(embeddings
                    .iter()
                    .zip(clusters)
                    .map(|(e, cluster)| Assignment {
                        cluster,
                        confidence: centroid_margin(centroids, e, |c| of(c) == cluster),
                    })
                    .collect())
            }
            Self::Spectral(m) => m.assign_with_confidence(embeddings),
        }
    }

    /// A representative point of each cluster in embedding space (for spectral clustering
    /// the mean of its clustered clips, which need not be the nearest point to them).
    pub fn centroids(&self) -> Vec<Vec<f32>> {
        match self {
            Self::GaussianMixture(m) => m.centroids(),
            Self::KMeans {
                centroids,
                cluster_of: None,
            } => centroids.clone(),
            Self::KMeans {
                centroids,
                cluster_of: Some(of),
            } => merged_centroids(centroids, of, self.k()),
            Self::Spectral(m) => m.centroids(),
        }
    }
}

/// One embedding's cluster and the confidence of that choice (see
/// [`TerrainModel::assign_with_confidence`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Assignment {
    pub cluster: usize,
    pub confidence: f32,
}

/// The cluster of k-means centroid `c`: its own index unless clusters were merged.
fn terrain_of_centroid(cluster_of: Option<&[usize]>, c: usize) -> usize {
    cluster_of.and_then(|m| m.get(c).copied()).unwrap_or(c)
}

/// Each merged cluster's representative point: the mean of its centroids.
fn merged_centroids(centroids: &[Vec<f32>], cluster_of: &[usize], k: usize) -> Vec<Vec<f32>> {
    (0..k)
        .map(|cluster| {
            let members: Vec<&Vec<f32>> = centroids
                .iter()
                .zip(cluster_of)
                .filter(|&(_, &c)| c == cluster)
                .map(|(centroid, _)| centroid)
                .collect();
            let dim = centroids.first().map_or(0, Vec::len);
            let mut mean = vec![0.0f32; dim];
            for m in &members {
                for (a, b) in mean.iter_mut().zip(m.iter()) {
                    *a += b / members.len() as f32;
                }
            }
            mean
        })
        .collect()
}

/// (d₂ − d₁) / (d₂ + d₁) for the distance d₁ to the nearest centroid of the clip's cluster
/// (`ours` tells its centroids) and d₂ to the nearest of another cluster; 1 with a single
/// cluster, 0 where the two are equally near.
fn centroid_margin(centroids: &[Vec<f32>], x: &[f32], ours: impl Fn(usize) -> bool) -> f32 {
    let dist = |c: &[f32]| {
        c.iter()
            .zip(x)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt()
    };
    let nearest = |mine: bool| {
        centroids
            .iter()
            .enumerate()
            .filter(|&(i, _)| ours(i) == mine)
            .map(|(_, c)| dist(c))
            .fold(f32::INFINITY, f32::min)
    };
    let (d1, d2) = (nearest(true), nearest(false));
    if !d2.is_finite() {
        return 1.0;
    }
    if d1 + d2 > 0.0 {
        (d2 - d1) / (d2 + d1)
    } else {
        0.0
    }
}

/// The share of each cluster's clips, most confident first, whose clusters label the path by
/// default (see [`most_confident`]).
pub const LABEL_SHARE: f64 = 0.8;

/// Which assignments are confident enough to label: within each cluster, the `share` (0, 1]
/// most confident (at least one a cluster, ties kept). Taken per cluster so that no terrain
/// drops out of the labels. On two simulated 5-minute drives, keeping 0.8 of each k-means
/// cluster raised the share of correct clip labels from 93.3 and 73.2 % to 97.3 and 80.7 %
/// (docs/embedding.md).
pub fn most_confident(assignments: &[Assignment], k: usize, share: f64) -> Vec<bool> {
    let thresholds: Vec<f32> = (0..k)
        .map(|cluster| {
            let mut c: Vec<f32> = assignments
                .iter()
                .filter(|a| a.cluster == cluster)
                .map(|a| a.confidence)
                .collect();
            if c.is_empty() {
                return f32::INFINITY;
            }
            c.sort_by(|a, b| b.total_cmp(a));
            let keep = ((share * c.len() as f64).ceil() as usize).clamp(1, c.len());
            c[keep - 1]
        })
        .collect();
    assignments
        .iter()
        .map(|a| {
            thresholds
                .get(a.cluster)
                .is_some_and(|&t| a.confidence >= t)
        })
        .collect()
}

/// The result of [`cluster_terrains`].
#[derive(Debug, Clone, PartialEq)]
pub struct TerrainFit {
    /// Cluster of each embedding, in `[0, k)`.
    pub assignments: Vec<usize>,
    pub model: TerrainModel,
    /// The method's own measure of fit: the k-means inertia, the mixture's mean
    /// log-likelihood or the spectral eigengap.
    pub fit_measure: (&'static str, f64),
}

impl TerrainFit {
    /// Number of embeddings in each cluster.
    pub fn cluster_sizes(&self) -> Vec<usize> {
        cluster_sizes(&self.assignments, self.model.k())
    }
}

/// Clusters the embeddings (rows) into terrains as the `cluster` job does by default: k-means
/// beyond K with the clusters whose `patches` (one slot per embedding, `None` where the camera
/// saw no patch) look the same merged back to K ([`super::look`]); other methods, and k-means
/// where no two clusters have patches, as [`cluster_terrains`].
pub fn cluster_terrains_by_look(
    embeddings: &[Vec<f32>],
    patches: &[Option<Vec<f32>>],
    params: &TerrainClustering,
) -> Result<TerrainFit, ClusteringError> {
    if let TerrainClustering::KMeans(p) = params {
        if let Some(fit) = fit_kmeans_merged_by_look(embeddings, patches, p)? {
            return Ok(TerrainFit {
                assignments: fit.assignments,
                model: TerrainModel::KMeans {
                    centroids: fit.centroids,
                    cluster_of: Some(fit.cluster_of),
                },
                fit_measure: ("inertia", fit.inertia),
            });
        }
    }
    cluster_terrains(embeddings, params)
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
                    cluster_of: None,
                },
                fit_measure: ("inertia", fit.inertia),
            })
        }
        TerrainClustering::Spectral(p) => {
            let fit = fit_spectral(embeddings, p)?;
            Ok(TerrainFit {
                assignments: fit.assignments,
                model: TerrainModel::Spectral(fit.model),
                fit_measure: ("eigengap", fit.eigengap),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(cluster: usize, confidence: f32) -> Assignment {
        Assignment {
            cluster,
            confidence,
        }
    }

    #[test]
    fn the_margin_is_zero_between_two_centroids_and_grows_towards_one() {
        let centroids = vec![vec![0.0, 0.0], vec![4.0, 0.0]];
        let first = |c: usize| c == 0;
        assert_eq!(centroid_margin(&centroids, &[2.0, 0.0], first), 0.0);
        // d1 = 1, d2 = 3: (3 - 1) / (3 + 1).
        assert!((centroid_margin(&centroids, &[1.0, 0.0], first) - 0.5).abs() < 1e-6);
        assert_eq!(centroid_margin(&centroids, &[0.0, 0.0], first), 1.0);
        assert_eq!(centroid_margin(&centroids[..1], &[3.0, 0.0], first), 1.0);
        let model = TerrainModel::KMeans {
            centroids,
            cluster_of: None,
        };
        let assigned = model
            .assign_with_confidence(&[vec![3.0, 0.0], vec![1.9, 0.0]])
            .unwrap();
        assert_eq!(assigned[0].cluster, 1);
        assert_eq!(assigned[1].cluster, 0);
        assert!(assigned[0].confidence > assigned[1].confidence);
    }

    /// Centroids 0 and 2 are one terrain: a clip between them is sure of it, and the margin is
    /// taken to the other terrain's centroid.
    #[test]
    fn a_merged_model_assigns_by_its_centroids_clusters() {
        let model = TerrainModel::KMeans {
            centroids: vec![vec![0.0, 0.0], vec![10.0, 0.0], vec![2.0, 0.0]],
            cluster_of: Some(vec![0, 1, 0]),
        };
        assert_eq!(model.k(), 2);
        let clips = [vec![1.0, 0.0], vec![2.5, 0.0], vec![9.0, 0.0]];
        assert_eq!(model.assign_all(&clips).unwrap(), [0, 0, 1]);
        let sure = model.assign_with_confidence(&clips).unwrap();
        // d1 = 1 (either of its centroids), d2 = 9: (9 - 1) / (9 + 1).
        assert!((sure[0].confidence - 0.8).abs() < 1e-6, "{sure:?}");
        assert_eq!(model.centroids(), [vec![1.0, 0.0], vec![10.0, 0.0]]);
        // Stored before merging: no `cluster_of`, each centroid its own cluster.
        let old: TerrainModel =
            serde_json::from_str(r#"{"method":"k_means","centroids":[[0.0],[1.0]]}"#).unwrap();
        assert_eq!(old.k(), 2);
        assert_eq!(
            serde_json::to_value(&old).unwrap(),
            serde_json::json!({"method": "k_means", "centroids": [[0.0], [1.0]]})
        );
    }

    #[test]
    fn each_cluster_keeps_its_most_confident_share() {
        let assignments = [
            a(0, 0.9),
            a(0, 0.1),
            a(0, 0.5),
            a(0, 0.7),
            a(0, 0.3),
            a(1, 0.05),
            a(2, 0.2),
            a(2, 0.2),
        ];
        let keep = most_confident(&assignments, 3, 0.6);
        // Cluster 0 keeps ceil(0.6 · 5) = 3; cluster 1 its only clip, however unsure; cluster 2
        // ceil(1.2) = 2 (a tie keeps both).
        assert_eq!(keep, [true, false, true, true, false, true, true, true]);
        assert!(most_confident(&assignments, 3, 1.0).iter().all(|&k| k));
        // A cluster index outside `k` never labels.
        assert_eq!(most_confident(&[a(5, 1.0)], 3, 1.0), [false]);
    }
}

//! Choosing K, the number of terrains, from the audio embeddings alone (issue 17).
//!
//! Two stated criteria over K = 2..10, each on k-means clusterings of the same embeddings:
//!
//! - **silhouette**: the mean silhouette (Euclidean; linfa's `SilhouetteScore`) of the
//!   k-means clustering at each K; the K of the largest.
//! - **prediction strength** (Tibshirani and Walther 2005): the clips are halved at random;
//!   each half is clustered, and the test half's clusters are predicted by the training half's
//!   centroids. A cluster's strength is the share of its pairs of clips that the training
//!   centroids put together too; the clustering's is its weakest cluster's, averaged over the
//!   halvings. Clusters that are real survive being learnt from other clips; a terrain split
//!   in two is split differently by each half. The largest K whose strength is at least
//!   [`PREDICTION_STRENGTH_THRESHOLD`] (the paper's 0.8).
//!
//! The silhouette is O(n²): above [`MAX_CLIPS`] clips an even thinning of them is scored.

use std::ops::RangeInclusive;

use linfa::metrics::SilhouetteScore;
use linfa::DatasetBase;
use ndarray::{Array1, Array2};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::kmeans::{check_rows, fit_kmeans, KMeansParams};
use super::scatter::nearest_centroid;
use super::ClusteringError;

/// The K a choice considers by default.
pub const K_RANGE: RangeInclusive<usize> = 2..=10;
/// At most this many clips are scored (evenly thinned above it).
pub const MAX_CLIPS: usize = 2000;
/// Halvings averaged by the prediction strength.
pub const HALVINGS: usize = 5;
/// The strength a clustering needs to count (Tibshirani and Walther's choice).
pub const PREDICTION_STRENGTH_THRESHOLD: f64 = 0.8;

/// How K is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KCriterion {
    Silhouette,
    PredictionStrength,
}

impl KCriterion {
    pub const ALL: [KCriterion; 2] = [KCriterion::Silhouette, KCriterion::PredictionStrength];

    pub fn name(self) -> &'static str {
        match self {
            KCriterion::Silhouette => "silhouette",
            KCriterion::PredictionStrength => "prediction strength",
        }
    }

    /// The name in JSON and in the store.
    pub fn as_str(self) -> &'static str {
        match self {
            KCriterion::Silhouette => "silhouette",
            KCriterion::PredictionStrength => "prediction_strength",
        }
    }
}

impl std::str::FromStr for KCriterion {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|c| c.as_str() == text)
            .ok_or_else(|| {
                format!("unknown K criterion {text:?}: silhouette or prediction_strength")
            })
    }
}

/// The criterion at one K.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KScore {
    pub k: usize,
    pub score: f64,
}

/// A chosen K with the curve it was chosen from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KChoice {
    pub criterion: KCriterion,
    pub chosen: usize,
    pub curve: Vec<KScore>,
}

/// Chooses K in `ks` for `embeddings` by `criterion`; `seed` drives k-means and the halvings.
/// K above what the clips allow (a silhouette needs K < n, a halving K ≤ n / 2) is skipped.
pub fn choose_k(
    embeddings: &[Vec<f32>],
    ks: RangeInclusive<usize>,
    criterion: KCriterion,
    seed: u64,
) -> Result<KChoice, ClusteringError> {
    check_rows(embeddings)?;
    let clips = thinned(embeddings, MAX_CLIPS);
    let largest = match criterion {
        KCriterion::Silhouette => clips.len().saturating_sub(1),
        KCriterion::PredictionStrength => clips.len() / 2,
    };
    let ks: Vec<usize> = ks.filter(|&k| k >= 2 && k <= largest).collect();
    let Some(&smallest) = ks.first() else {
        return Err(ClusteringError::InvalidParam {
            field: "k",
            reason: "too few clips to compare two or more clusters",
        });
    };
    let curve = ks
        .iter()
        .map(|&k| {
            let score = match criterion {
                KCriterion::Silhouette => silhouette(&clips, k, seed)?,
                KCriterion::PredictionStrength => prediction_strength(&clips, k, seed)?,
            };
            Ok(KScore { k, score })
        })
        .collect::<Result<Vec<_>, ClusteringError>>()?;
    let chosen = match criterion {
        KCriterion::Silhouette => curve
            .iter()
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .map_or(smallest, |s| s.k),
        KCriterion::PredictionStrength => curve
            .iter()
            .filter(|s| s.score >= PREDICTION_STRENGTH_THRESHOLD)
            .map(|s| s.k)
            .max()
            .unwrap_or(smallest),
    };
    Ok(KChoice {
        criterion,
        chosen,
        curve,
    })
}

/// Every `⌈n / limit⌉`-th row, from the first.
fn thinned(rows: &[Vec<f32>], limit: usize) -> Vec<Vec<f32>> {
    let step = rows.len().div_ceil(limit.max(1)).max(1);
    rows.iter().step_by(step).cloned().collect()
}

fn kmeans(rows: &[Vec<f32>], k: usize, seed: u64) -> Result<Vec<Vec<f32>>, ClusteringError> {
    let params = KMeansParams {
        seed,
        ..KMeansParams::with_k(k)
    };
    Ok(fit_kmeans(rows, &params)?.centroids)
}

/// Each row's nearest centroid.
fn assign(rows: &[Vec<f32>], centroids: &[Vec<f32>]) -> Vec<usize> {
    rows.iter()
        .map(|r| nearest_centroid(centroids, r).unwrap_or(0))
        .collect()
}

fn silhouette(rows: &[Vec<f32>], k: usize, seed: u64) -> Result<f64, ClusteringError> {
    let centroids = kmeans(rows, k, seed)?;
    let labels = Array1::from(assign(rows, &centroids));
    let dim = rows[0].len();
    let records = Array2::from_shape_fn((rows.len(), dim), |(i, j)| f64::from(rows[i][j]));
    DatasetBase::new(records, labels)
        .silhouette_score()
        .map_err(|_| ClusteringError::InvalidParam {
            field: "k",
            reason: "the silhouette is undefined for this clustering",
        })
}

fn prediction_strength(rows: &[Vec<f32>], k: usize, seed: u64) -> Result<f64, ClusteringError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..rows.len()).collect();
    let mut total = 0.0;
    for halving in 0..HALVINGS {
        order.shuffle(&mut rng);
        let (train, test) = order.split_at(rows.len() / 2);
        let pick = |idx: &[usize]| idx.iter().map(|&i| rows[i].clone()).collect::<Vec<_>>();
        let (train, test) = (pick(train), pick(test));
        let run_seed = seed.wrapping_add(1 + halving as u64);
        let test_clusters = assign(&test, &kmeans(&test, k, run_seed)?);
        let predicted = assign(&test, &kmeans(&train, k, run_seed)?);
        total += weakest_cluster(&test_clusters, &predicted, k);
    }
    Ok(total / HALVINGS as f64)
}

/// The smallest share, over clusters of two or more members, of a cluster's pairs that
/// `predicted` puts together too.
fn weakest_cluster(clusters: &[usize], predicted: &[usize], k: usize) -> f64 {
    let mut weakest = 1.0f64;
    for cluster in 0..k {
        let mut counts = vec![0usize; k];
        let mut members = 0usize;
        for (&c, &p) in clusters.iter().zip(predicted) {
            if c == cluster {
                counts[p] += 1;
                members += 1;
            }
        }
        if members < 2 {
            continue;
        }
        let together: usize = counts.iter().map(|&m| m * m.saturating_sub(1)).sum();
        weakest = weakest.min(together as f64 / (members * (members - 1)) as f64);
    }
    weakest
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `k` tight blobs of `per` points on the corners of a simplex, in 8 dimensions.
    fn blobs(k: usize, per: usize) -> Vec<Vec<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut rows = Vec::new();
        for c in 0..k {
            for _ in 0..per {
                rows.push(
                    (0..8)
                        .map(|d| {
                            let centre = if d == c { 4.0 } else { 0.0 };
                            centre + rand::Rng::random_range(&mut rng, -0.5..0.5)
                        })
                        .collect(),
                );
            }
        }
        rows
    }

    #[test]
    fn both_criteria_find_the_number_of_blobs() {
        for k in [3, 4, 5] {
            for criterion in KCriterion::ALL {
                let choice = choose_k(&blobs(k, 40), K_RANGE, criterion, 1).unwrap();
                assert_eq!(choice.chosen, k, "{criterion:?}: {:?}", choice.curve);
                assert_eq!(choice.curve.len(), 9);
            }
        }
    }

    #[test]
    fn a_split_cluster_has_a_weak_prediction_strength() {
        let rows = blobs(3, 40);
        let choice = choose_k(&rows, 2..=6, KCriterion::PredictionStrength, 1).unwrap();
        let at = |k| choice.curve.iter().find(|s| s.k == k).unwrap().score;
        assert!(at(3) > 0.95, "{:?}", choice.curve);
        assert!(at(6) < PREDICTION_STRENGTH_THRESHOLD, "{:?}", choice.curve);
    }

    #[test]
    fn too_few_clips_is_an_error_and_large_k_is_skipped() {
        let rows = blobs(2, 3);
        let choice = choose_k(&rows, K_RANGE, KCriterion::PredictionStrength, 1).unwrap();
        assert_eq!(choice.curve.iter().map(|s| s.k).collect::<Vec<_>>(), [2, 3]);
        assert!(choose_k(&rows[..3], K_RANGE, KCriterion::PredictionStrength, 1).is_err());
        assert!(matches!(
            choose_k(&[], K_RANGE, KCriterion::Silhouette, 1),
            Err(ClusteringError::Empty)
        ));
    }
}

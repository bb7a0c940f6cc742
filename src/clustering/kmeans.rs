//! k-means with k-means++ initialisation and several restarts, via `linfa-clustering`.
//!
//! The run is deterministic per seed: linfa draws its k-means++ centres from a
//! `rand_xoshiro::Xoshiro256Plus` (the rand 0.8-style RNG its API takes) seeded from
//! [`KMeansParams::seed`], and its parallel assignment step does not depend on thread timing.
//! Computation is in `f64` so that centroid sums over thousands of 1280-d vectors stay exact
//! enough to converge the same way on every machine.

use linfa::prelude::*;
use linfa_clustering::KMeans;
use ndarray::{Array2, ArrayView2};
use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use serde::{Deserialize, Serialize};

/// Why k-means cannot run or did not produce a clustering.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClusteringError {
    #[error("invalid k-means parameter `{field}`: {reason}")]
    InvalidParam {
        field: &'static str,
        reason: &'static str,
    },
    #[error("nothing to cluster: no embeddings")]
    Empty,
    #[error("embedding {row} has {found} dimensions, embedding 0 has {expected}")]
    RaggedEmbedding {
        row: usize,
        expected: usize,
        found: usize,
    },
    #[error("embeddings have zero dimensions")]
    ZeroDimensions,
    #[error("embedding {row} has a non-finite value at dimension {dim}")]
    NonFinite { row: usize, dim: usize },
    #[error("{samples} embeddings cannot form k = {k} clusters")]
    TooFewSamples { samples: usize, k: usize },
    #[error("{patches} patch slots for {embeddings} embeddings")]
    PatchCount { embeddings: usize, patches: usize },
    #[error("k-means failed: {0}")]
    Fit(String),
}

/// k-means hyper-parameters. Defaults follow linfa's (and scikit-learn's `n_init = 10`):
/// 10 restarts, 300 iterations, tolerance 1e-4 on the centroids' movement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KMeansParams {
    /// Number of clusters (the dataset's number of terrain classes).
    pub k: usize,
    /// Restarts from fresh k-means++ centres; the run with the least inertia is kept.
    pub n_runs: usize,
    /// Iterations per run at most.
    pub max_iter: u64,
    /// A run stops when the centroids move less than this (Euclidean, all centroids together).
    pub tolerance: f64,
    /// Seed of the k-means++ draws.
    pub seed: u64,
}

impl Default for KMeansParams {
    fn default() -> Self {
        Self {
            k: 2,
            n_runs: 10,
            max_iter: 300,
            tolerance: 1e-4,
            seed: 0,
        }
    }
}

impl KMeansParams {
    /// Default parameters for `k` clusters.
    pub fn with_k(k: usize) -> Self {
        Self {
            k,
            ..Self::default()
        }
    }

    /// Validates the parameters; the error names the offending field.
    pub fn check(&self) -> Result<&Self, ClusteringError> {
        check_restarts(self.k, self.n_runs, self.max_iter, self.tolerance)?;
        Ok(self)
    }
}

/// The checks k-means and the mixture share: `k`, restarts, iterations and tolerance.
pub(super) fn check_restarts(
    k: usize,
    n_runs: usize,
    max_iter: u64,
    tolerance: f64,
) -> Result<(), ClusteringError> {
    let invalid = |field, reason| Err(ClusteringError::InvalidParam { field, reason });
    if k == 0 {
        return invalid("k", "must be at least 1");
    }
    if n_runs == 0 {
        return invalid("n_runs", "must be at least 1");
    }
    if max_iter == 0 {
        return invalid("max_iter", "must be at least 1");
    }
    if !(tolerance.is_finite() && tolerance > 0.0) {
        return invalid("tolerance", "must be finite and greater than 0");
    }
    Ok(())
}

/// The embeddings' common dimension: rows of one non-zero length, every value finite.
pub(super) fn check_rows(embeddings: &[Vec<f32>]) -> Result<usize, ClusteringError> {
    let dim = embeddings.first().ok_or(ClusteringError::Empty)?.len();
    if dim == 0 {
        return Err(ClusteringError::ZeroDimensions);
    }
    for (row, e) in embeddings.iter().enumerate() {
        if e.len() != dim {
            return Err(ClusteringError::RaggedEmbedding {
                row,
                expected: dim,
                found: e.len(),
            });
        }
        if let Some(d) = e.iter().position(|v| !v.is_finite()) {
            return Err(ClusteringError::NonFinite { row, dim: d });
        }
    }
    Ok(dim)
}

/// Number of assignments in each of `k` clusters.
pub fn cluster_sizes(assignments: &[usize], k: usize) -> Vec<usize> {
    let mut sizes = vec![0; k];
    for &a in assignments {
        sizes[a] += 1;
    }
    sizes
}

/// The result of k-means.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KMeansFit {
    /// Cluster of each embedding, in `[0, k)`.
    pub assignments: Vec<usize>,
    /// `k` centroids, each of the embeddings' dimension.
    pub centroids: Vec<Vec<f32>>,
    /// Sum over embeddings of the squared distance to their centroid (scikit-learn's
    /// `inertia_`; linfa's `inertia()` is this divided by the number of embeddings).
    pub inertia: f64,
}

impl KMeansFit {
    /// Number of embeddings in each cluster.
    pub fn cluster_sizes(&self) -> Vec<usize> {
        cluster_sizes(&self.assignments, self.centroids.len())
    }
}

/// k-means over embeddings given as rows.
pub fn fit_kmeans(
    embeddings: &[Vec<f32>],
    params: &KMeansParams,
) -> Result<KMeansFit, ClusteringError> {
    params.check()?;
    let records = rows_to_array(embeddings)?;
    fit_records(records, params)
}

/// k-means over an `n × d` array of embeddings.
pub fn fit_kmeans_array(
    embeddings: ArrayView2<'_, f32>,
    params: &KMeansParams,
) -> Result<KMeansFit, ClusteringError> {
    params.check()?;
    if embeddings.nrows() == 0 {
        return Err(ClusteringError::Empty);
    }
    if embeddings.ncols() == 0 {
        return Err(ClusteringError::ZeroDimensions);
    }
    let records = embeddings.mapv(f64::from);
    check_finite(&records)?;
    fit_records(records, params)
}

fn rows_to_array(embeddings: &[Vec<f32>]) -> Result<Array2<f64>, ClusteringError> {
    let first = embeddings.first().ok_or(ClusteringError::Empty)?;
    let dim = first.len();
    if dim == 0 {
        return Err(ClusteringError::ZeroDimensions);
    }
    let mut records = Array2::zeros((embeddings.len(), dim));
    for (row, (embedding, mut out)) in embeddings.iter().zip(records.rows_mut()).enumerate() {
        if embedding.len() != dim {
            return Err(ClusteringError::RaggedEmbedding {
                row,
                expected: dim,
                found: embedding.len(),
            });
        }
        for (o, &v) in out.iter_mut().zip(embedding) {
            *o = f64::from(v);
        }
    }
    check_finite(&records)?;
    Ok(records)
}

fn check_finite(records: &Array2<f64>) -> Result<(), ClusteringError> {
    for (row, values) in records.rows().into_iter().enumerate() {
        if let Some(dim) = values.iter().position(|v| !v.is_finite()) {
            return Err(ClusteringError::NonFinite { row, dim });
        }
    }
    Ok(())
}

fn fit_records(records: Array2<f64>, params: &KMeansParams) -> Result<KMeansFit, ClusteringError> {
    let samples = records.nrows();
    if samples < params.k {
        return Err(ClusteringError::TooFewSamples {
            samples,
            k: params.k,
        });
    }
    let rng = Xoshiro256Plus::seed_from_u64(params.seed);
    let dataset = DatasetBase::from(records);
    let model = KMeans::params_with_rng(params.k, rng)
        .n_runs(params.n_runs)
        .max_n_iterations(params.max_iter)
        .tolerance(params.tolerance)
        .fit(&dataset)
        .map_err(|e| ClusteringError::Fit(e.to_string()))?;
    let assignments = model.predict(dataset.records()).to_vec();
    let centroids = model.centroids();
    let inertia = dataset
        .records()
        .rows()
        .into_iter()
        .zip(&assignments)
        .map(|(x, &c)| {
            x.iter()
                .zip(centroids.row(c))
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
        })
        .sum();
    Ok(KMeansFit {
        assignments,
        centroids: centroids
            .rows()
            .into_iter()
            .map(|r| r.iter().map(|&v| v as f32).collect())
            .collect(),
        inertia,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::metrics::score_clustering;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// `per_blob` points around each of `centres` with standard deviation `sigma`; labels are
    /// the blob indices.
    pub(crate) fn blobs(
        centres: &[Vec<f32>],
        per_blob: usize,
        sigma: f32,
        seed: u64,
    ) -> (Vec<Vec<f32>>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, sigma).unwrap();
        let mut points = Vec::new();
        let mut labels = Vec::new();
        for _ in 0..per_blob {
            for (label, centre) in centres.iter().enumerate() {
                points.push(centre.iter().map(|c| c + noise.sample(&mut rng)).collect());
                labels.push(label);
            }
        }
        // Shuffle so that cluster order is not the input order.
        for i in (1..points.len()).rev() {
            let j = rng.random_range(0..=i);
            points.swap(i, j);
            labels.swap(i, j);
        }
        (points, labels)
    }

    fn three_centres_8d() -> Vec<Vec<f32>> {
        (0..3)
            .map(|b| {
                (0..8)
                    .map(|d| if d % 3 == b { 10.0 } else { 0.0 })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn recovers_three_blobs_and_is_deterministic() {
        let (points, labels) = blobs(&three_centres_8d(), 40, 1.0, 7);
        let params = KMeansParams {
            seed: 3,
            ..KMeansParams::with_k(3)
        };
        let fit = fit_kmeans(&points, &params).unwrap();
        assert_eq!(fit.assignments.len(), points.len());
        assert!(fit.assignments.iter().all(|&a| a < 3));
        assert_eq!(fit.centroids.len(), 3);
        assert!(fit.centroids.iter().all(|c| c.len() == 8));
        let scores = score_clustering(&fit.assignments, &labels, 3).unwrap();
        assert_eq!(scores.accuracy, 1.0);
        assert!((scores.nmi - 1.0).abs() < 1e-9);
        assert_eq!(fit.cluster_sizes(), vec![40, 40, 40]);
        // Inertia of 120 points with unit noise in 8-D is about 120 · 8.
        assert!(
            fit.inertia > 600.0 && fit.inertia < 1300.0,
            "{}",
            fit.inertia
        );
        assert_eq!(fit, fit_kmeans(&points, &params).unwrap());
    }

    #[test]
    fn array_input_matches_rows() {
        let (points, _) = blobs(&three_centres_8d(), 10, 1.0, 1);
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        let array = Array2::from_shape_vec((points.len(), 8), flat).unwrap();
        let params = KMeansParams::with_k(3);
        assert_eq!(
            fit_kmeans_array(array.view(), &params).unwrap(),
            fit_kmeans(&points, &params).unwrap()
        );
    }

    #[test]
    fn validation_names_the_field() {
        let field_of = |p: KMeansParams| match p.check() {
            Err(ClusteringError::InvalidParam { field, .. }) => field,
            other => panic!("expected an invalid parameter, got {other:?}"),
        };
        let base = KMeansParams::with_k(3);
        assert_eq!(
            field_of(KMeansParams {
                k: 0,
                ..base.clone()
            }),
            "k"
        );
        assert_eq!(
            field_of(KMeansParams {
                n_runs: 0,
                ..base.clone()
            }),
            "n_runs"
        );
        assert_eq!(
            field_of(KMeansParams {
                max_iter: 0,
                ..base.clone()
            }),
            "max_iter"
        );
        assert_eq!(
            field_of(KMeansParams {
                tolerance: 0.0,
                ..base.clone()
            }),
            "tolerance"
        );
        assert_eq!(
            field_of(KMeansParams {
                tolerance: f64::NAN,
                ..base.clone()
            }),
            "tolerance"
        );
        assert!(base.check().is_ok());
        let message = KMeansParams { n_runs: 0, ..base }
            .check()
            .unwrap_err()
            .to_string();
        assert!(message.contains("n_runs"), "{message}");
    }

    #[test]
    fn bad_input_is_reported() {
        let params = KMeansParams::with_k(2);
        assert_eq!(fit_kmeans(&[], &params), Err(ClusteringError::Empty));
        assert_eq!(
            fit_kmeans(&[vec![1.0, 2.0], vec![1.0]], &params),
            Err(ClusteringError::RaggedEmbedding {
                row: 1,
                expected: 2,
                found: 1
            })
        );
        assert_eq!(
            fit_kmeans(&[vec![1.0, 2.0], vec![1.0, f32::NAN]], &params),
            Err(ClusteringError::NonFinite { row: 1, dim: 1 })
        );
        assert_eq!(
            fit_kmeans(&[vec![1.0, 2.0]], &params),
            Err(ClusteringError::TooFewSamples { samples: 1, k: 2 })
        );
    }

    #[test]
    fn params_deserialise_with_defaults() {
        let p: KMeansParams = serde_json::from_str(r#"{"k": 4, "seed": 9}"#).unwrap();
        assert_eq!(
            p,
            KMeansParams {
                k: 4,
                seed: 9,
                ..KMeansParams::default()
            }
        );
        assert!(serde_json::from_str::<KMeansParams>(r#"{"kk": 4}"#).is_err());
    }
}

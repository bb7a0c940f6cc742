//! A Gaussian mixture with full covariances on the embeddings' principal components: the
//! default clustering of audio embeddings.
//!
//! k-means assumes round clusters of one size. The SE-R embedding of one terrain is not round:
//! it stretches along what else changes the sound, above all the robot's speed, so k-means
//! split a large, stretched terrain in two and merged two small ones (docs/embedding.md). A
//! mixture with a covariance per component follows the stretch. Full covariances need far
//! more clips than dimensions, hence the projection onto the leading principal components.
//!
//! EM runs in `linfa-clustering` (k-means initialisation). Its `n_runs` continues from the
//! previous run instead of restarting, and it keeps no likelihood we can read, so the
//! restarts are ours: each from a k-means start of its own seed, the one with the highest
//! log-likelihood kept. The log-density is computed here (Cholesky, in `nalgebra`) because the
//! stored model must assign new clips without linfa.

use linfa::prelude::*;
use linfa_clustering::GaussianMixtureModel;
use nalgebra::{Cholesky, DMatrix, DVector};
use ndarray::Array2;
use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256Plus;
use serde::{Deserialize, Serialize};

use super::kmeans::check_restarts;
use super::pca::Pca;
use super::ClusteringError;

/// Mixture hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MixtureParams {
    /// Number of components (the dataset's number of terrain classes).
    pub k: usize,
    /// Principal components kept (fewer when the embedding has fewer dimensions).
    pub components: usize,
    /// Restarts from a fresh k-means start each; the most likely fit is kept.
    pub n_runs: usize,
    /// EM iterations per run at most.
    pub max_iter: u64,
    /// A run stops when the mean log-likelihood gains less than this.
    pub tolerance: f64,
    /// Added to the covariances' diagonals so that a component never becomes singular.
    pub reg_covariance: f64,
    /// Seed of the restarts' k-means starts.
    pub seed: u64,
}

impl Default for MixtureParams {
    fn default() -> Self {
        Self {
            k: 2,
            components: 16,
            n_runs: 10,
            max_iter: 300,
            tolerance: 1e-4,
            reg_covariance: 1e-6,
            seed: 0,
        }
    }
}

impl MixtureParams {
    /// Default parameters for `k` components.
    pub fn with_k(k: usize) -> Self {
        Self {
            k,
            ..Self::default()
        }
    }

    /// Validates the parameters; the error names the offending field.
    pub fn check(&self) -> Result<&Self, ClusteringError> {
        check_restarts(self.k, self.n_runs, self.max_iter, self.tolerance)?;
        let invalid = |field, reason| Err(ClusteringError::InvalidParam { field, reason });
        if self.components == 0 {
            return invalid("components", "must be at least 1");
        }
        if !(self.reg_covariance.is_finite() && self.reg_covariance > 0.0) {
            return invalid("reg_covariance", "must be finite and greater than 0");
        }
        Ok(self)
    }
}

/// One Gaussian of the mixture, in principal-component coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Component {
    pub weight: f64,
    pub mean: Vec<f64>,
    /// Row-major `d × d`.
    pub covariance: Vec<f64>,
}

/// A fitted mixture: enough to assign embeddings it has never seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixtureModel {
    pub pca: Pca,
    pub components: Vec<Component>,
}

/// The result of [`fit_mixture`].
#[derive(Debug, Clone, PartialEq)]
pub struct MixtureFit {
    /// Most probable component of each embedding, in `[0, k)`.
    pub assignments: Vec<usize>,
    pub model: MixtureModel,
    /// Mean log-likelihood per embedding of the kept run (in component coordinates).
    pub log_likelihood: f64,
}

/// A component ready to evaluate: log weight, mean and Cholesky factor of its covariance.
struct Density {
    log_weight: f64,
    mean: DVector<f64>,
    chol: Cholesky<f64, nalgebra::Dyn>,
    log_norm: f64,
}

impl Density {
    fn new(c: &Component) -> Option<Self> {
        let d = c.mean.len();
        let cov = DMatrix::from_row_slice(d, d, &c.covariance);
        let chol = Cholesky::new(cov)?;
        let log_det: f64 = chol.l().diagonal().iter().map(|v| 2.0 * v.ln()).sum();
        Some(Self {
            log_weight: c.weight.ln(),
            mean: DVector::from_column_slice(&c.mean),
            chol,
            log_norm: -0.5 * (d as f64 * (2.0 * std::f64::consts::PI).ln() + log_det),
        })
    }

    /// log(weight · N(x; mean, covariance)).
    fn log_joint(&self, x: &DVector<f64>) -> f64 {
        let diff = x - &self.mean;
        let z = self
            .chol
            .l_dirty()
            .solve_lower_triangular(&diff)
            .unwrap_or_else(|| DVector::from_element(diff.len(), f64::INFINITY));
        self.log_weight + self.log_norm - 0.5 * z.norm_squared()
    }
}

impl MixtureModel {
    pub fn k(&self) -> usize {
        self.components.len()
    }

    /// Most probable component of one embedding (of the dimension the model was fitted on).
    pub fn assign(&self, embedding: &[f32]) -> Result<usize, ClusteringError> {
        let densities = self.densities()?;
        Ok(most_probable(&densities, &self.project(embedding)?).0)
    }

    /// Most probable component of each embedding.
    pub fn assign_all(&self, embeddings: &[Vec<f32>]) -> Result<Vec<usize>, ClusteringError> {
        let densities = self.densities()?;
        embeddings
            .iter()
            .map(|e| Ok(most_probable(&densities, &self.project(e)?).0))
            .collect()
    }

    /// Most probable component of each embedding and its posterior probability.
    pub fn assign_with_posterior(
        &self,
        embeddings: &[Vec<f32>],
    ) -> Result<Vec<(usize, f64)>, ClusteringError> {
        let densities = self.densities()?;
        embeddings
            .iter()
            .map(|e| {
                let x = self.project(e)?;
                let (c, log_sum) = most_probable(&densities, &x);
                Ok((c, (densities[c].log_joint(&x) - log_sum).exp()))
            })
            .collect()
    }

    /// Each component's mean mapped back into embedding space (for plots and centroids).
    pub fn centroids(&self) -> Vec<Vec<f32>> {
        self.components
            .iter()
            .map(|c| self.pca.reconstruct(&c.mean))
            .collect()
    }

    fn project(&self, embedding: &[f32]) -> Result<DVector<f64>, ClusteringError> {
        Ok(DVector::from_vec(self.pca.project(embedding)?))
    }

    fn densities(&self) -> Result<Vec<Density>, ClusteringError> {
        self.components
            .iter()
            .map(|c| {
                Density::new(c).ok_or_else(|| {
                    ClusteringError::Fit("a covariance is not positive definite".into())
                })
            })
            .collect()
    }
}

/// The component with the highest posterior and log Σ_k weight_k · N_k(x).
fn most_probable(densities: &[Density], x: &DVector<f64>) -> (usize, f64) {
    let logs: Vec<f64> = densities.iter().map(|d| d.log_joint(x)).collect();
    let (best, max) = logs
        .iter()
        .copied()
        .enumerate()
        .fold(
            (0, f64::NEG_INFINITY),
            |b, (i, v)| if v > b.1 { (i, v) } else { b },
        );
    let log_sum = max + logs.iter().map(|v| (v - max).exp()).sum::<f64>().ln();
    (best, log_sum)
}

/// Fits the mixture to embeddings given as rows.
pub fn fit_mixture(
    embeddings: &[Vec<f32>],
    params: &MixtureParams,
) -> Result<MixtureFit, ClusteringError> {
    params.check()?;
    let samples = embeddings.len();
    if samples < params.k {
        return Err(ClusteringError::TooFewSamples {
            samples,
            k: params.k,
        });
    }
    let pca = Pca::fit(embeddings, params.components)?;
    let projected: Vec<Vec<f64>> = embeddings
        .iter()
        .map(|e| pca.project(e))
        .collect::<Result<_, _>>()?;
    let d = pca.components();
    let records = Array2::from_shape_vec((samples, d), projected.concat())
        .map_err(|e| ClusteringError::Fit(e.to_string()))?;
    let points: Vec<DVector<f64>> = projected.into_iter().map(DVector::from_vec).collect();
    let dataset = DatasetBase::from(records);
    let mut best: Option<(Vec<Component>, Vec<usize>, f64)> = None;
    let mut last_error = None;
    for run in 0..params.n_runs as u64 {
        let rng = Xoshiro256Plus::seed_from_u64(params.seed.wrapping_add(run));
        let fitted = GaussianMixtureModel::params_with_rng(params.k, rng)
            .n_runs(1)
            .max_n_iterations(params.max_iter)
            .tolerance(params.tolerance)
            .reg_covariance(params.reg_covariance)
            .fit(&dataset);
        let gmm = match fitted {
            Ok(gmm) => gmm,
            // A start that empties a component or does not converge is one restart lost.
            Err(e) => {
                last_error = Some(e.to_string());
                continue;
            }
        };
        let components = components_of(&gmm, d);
        let Some(densities) = components
            .iter()
            .map(Density::new)
            .collect::<Option<Vec<_>>>()
        else {
            continue;
        };
        let (assignments, total): (Vec<usize>, f64) =
            points
                .iter()
                .fold((Vec::with_capacity(samples), 0.0), |(mut a, t), x| {
                    let (c, log_p) = most_probable(&densities, x);
                    a.push(c);
                    (a, t + log_p)
                });
        let mean_ll = total / samples as f64;
        if best.as_ref().is_none_or(|b| mean_ll > b.2) {
            best = Some((components, assignments, mean_ll));
        }
    }
    let (components, assignments, log_likelihood) = best.ok_or_else(|| {
        ClusteringError::Fit(format!(
            "no Gaussian-mixture run succeeded: {}",
            last_error.unwrap_or_default()
        ))
    })?;
    Ok(MixtureFit {
        assignments,
        model: MixtureModel { pca, components },
        log_likelihood,
    })
}

fn components_of(gmm: &GaussianMixtureModel<f64>, d: usize) -> Vec<Component> {
    let (weights, means, covariances) = (gmm.weights(), gmm.means(), gmm.covariances());
    (0..weights.len())
        .map(|k| Component {
            weight: weights[k],
            mean: means.row(k).to_vec(),
            covariance: (0..d * d).map(|i| covariances[[k, i / d, i % d]]).collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::metrics::score_clustering;
    use rand::SeedableRng as _;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Three elongated clusters (long along one axis, thin along the others), well apart.
    fn stretched(seed: u64) -> (Vec<Vec<f32>>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let long = Normal::new(0.0f32, 2.0).unwrap();
        let thin = Normal::new(0.0f32, 0.3).unwrap();
        let mut rows = Vec::new();
        let mut labels = Vec::new();
        for (class, centre, n) in [
            (0usize, [0.0f32, 0.0], 200),
            (1, [0.0, 10.0], 200),
            (2, [12.0, 0.0], 60),
        ] {
            for _ in 0..n {
                let mut r = vec![
                    centre[0] + long.sample(&mut rng),
                    centre[1] + thin.sample(&mut rng),
                ];
                r.extend((0..4).map(|_| thin.sample(&mut rng)));
                rows.push(r);
                labels.push(class);
            }
        }
        (rows, labels)
    }

    #[test]
    fn recovers_elongated_clusters_and_assigns_as_it_fitted() {
        let (rows, labels) = stretched(3);
        let params = MixtureParams {
            components: 6,
            ..MixtureParams::with_k(3)
        };
        let fit = fit_mixture(&rows, &params).unwrap();
        let accuracy = score_clustering(&fit.assignments, &labels, 3)
            .unwrap()
            .accuracy;
        assert!(accuracy > 0.98, "mixture accuracy {accuracy}");
        // The stored model assigns the training rows as the fit did.
        assert_eq!(fit.model.assign_all(&rows).unwrap(), fit.assignments);
        assert_eq!(fit.model.assign(&rows[7]).unwrap(), fit.assignments[7]);
        assert_eq!(fit.model.centroids().len(), 3);
        assert!(fit.log_likelihood.is_finite());
        // Posteriors are probabilities of the same choices, at least 1 / k, and high on these
        // well-separated clusters.
        let posteriors = fit.model.assign_with_posterior(&rows).unwrap();
        assert!(posteriors
            .iter()
            .zip(&fit.assignments)
            .all(|(&(c, p), &a)| c == a && p > 1.0 / 3.0 - 1e-9 && p <= 1.0 + 1e-9));
        let mean = posteriors.iter().map(|&(_, p)| p).sum::<f64>() / posteriors.len() as f64;
        assert!(mean > 0.9, "mean posterior {mean}");
        // It survives a JSON round trip (it is stored with the clustering).
        let json = serde_json::to_string(&fit.model).unwrap();
        let back: MixtureModel = serde_json::from_str(&json).unwrap();
        assert_eq!(back.assign_all(&rows).unwrap(), fit.assignments);
    }

    #[test]
    fn deterministic_per_seed_and_bad_parameters_are_named() {
        let (rows, _) = stretched(4);
        let params = MixtureParams {
            components: 4,
            n_runs: 3,
            ..MixtureParams::with_k(3)
        };
        let a = fit_mixture(&rows, &params).unwrap();
        let b = fit_mixture(&rows, &params).unwrap();
        assert_eq!(a, b);
        let bad = MixtureParams {
            n_runs: 0,
            ..params.clone()
        };
        assert!(fit_mixture(&rows, &bad)
            .unwrap_err()
            .to_string()
            .contains("n_runs"));
        assert_eq!(
            fit_mixture(&rows[..2], &params).unwrap_err(),
            ClusteringError::TooFewSamples { samples: 2, k: 3 }
        );
        let wrong_dim = a.model.assign(&[1.0, 2.0]).unwrap_err();
        assert!(wrong_dim.to_string().contains("dimensions"), "{wrong_dim}");
    }
}

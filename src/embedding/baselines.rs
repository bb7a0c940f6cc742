//! The deep-clustering baselines of the paper's Table I, on the same spectrogram encoder and
//! decoder as SE-R: DEC (Xie et al. 2016), IDEC (Guo et al. 2017) and DCEC (Guo et al. 2017).
//! Each starts from a pretrained plain autoencoder ([`super::train`] with β = 0), initialises
//! its cluster centres by k-means on the embeddings, then fine-tunes the encoder and centres
//! on KL(P‖Q): Q is the Student-t soft assignment of embeddings to centres, P the sharpened
//! target distribution recomputed from Q every `update_interval` iterations.
//!
//! How the three differ here, since they share the encoder:
//! - DEC drops the decoder after pretraining: the loss is KL(P‖Q) alone (SGD, as its paper).
//! - IDEC keeps the decoder: L = L_r + γ·KL(P‖Q), γ = 0.1, so the embedding keeps the local
//!   structure of the data (SGD, as DEC).
//! - DCEC has IDEC's loss on a convolutional autoencoder; with our encoder already
//!   convolutional, what remains of it is its paper's other choices: an embedding of
//!   dimension 10 (set by the caller in the pretraining's `NetConfig`) and Adam (lr 0.001).
//!
//! All three stop early when fewer than `tolerance` of the clips change their hard assignment
//! between two target updates, as in their papers.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

use super::loss::reconstruction_loss;
use super::train::TrainedEmbedding;
use super::EmbeddingError;
use crate::audio::Spectrogram;
use crate::clustering::{fit_kmeans, ClusteringError, KMeansParams};

/// Which deep-clustering baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeepClusteringMethod {
    Dec,
    Idec,
    Dcec,
}

impl DeepClusteringMethod {
    pub fn name(self) -> &'static str {
        match self {
            Self::Dec => "dec",
            Self::Idec => "idec",
            Self::Dcec => "dcec",
        }
    }

    /// Whether the reconstruction loss stays on during fine-tuning.
    pub fn keeps_decoder(self) -> bool {
        matches!(self, Self::Idec | Self::Dcec)
    }

    /// Embedding dimension of the pretrained autoencoder in the method's paper setup: DCEC's
    /// embedded layer has 10 units; DEC and IDEC use the shared encoder's.
    pub fn embedding_dim(self, shared: i64) -> i64 {
        match self {
            Self::Dcec => 10,
            Self::Dec | Self::Idec => shared,
        }
    }
}

/// The fine-tuning optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum FineTuneOptimiser {
    Sgd { lr: f64, momentum: f64 },
    Adam { lr: f64 },
}

/// Fine-tuning parameters; [`DeepClusteringConfig::for_method`] gives each paper's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeepClusteringConfig {
    pub method: DeepClusteringMethod,
    /// Number of clusters.
    pub k: usize,
    /// Weight γ of the clustering loss against reconstruction (IDEC, DCEC).
    pub gamma: f64,
    /// Degrees of freedom α of the Student-t kernel.
    pub alpha: f64,
    /// Iterations (batches) between target-distribution updates (T).
    pub update_interval: usize,
    pub max_iterations: usize,
    pub batch_size: usize,
    /// Stop when fewer than this share of clips change cluster between target updates.
    pub tolerance: f64,
    pub optimiser: FineTuneOptimiser,
    /// Seeds the k-means initialisation and the batch order.
    pub seed: u64,
}

impl DeepClusteringConfig {
    /// The papers' settings: batches of 256, T = 140, tolerance 0.1%, γ = 0.1, α = 1; SGD
    /// (lr 0.01, momentum 0.9) for DEC and IDEC, Adam (lr 0.001) for DCEC.
    pub fn for_method(method: DeepClusteringMethod, k: usize, seed: u64) -> Self {
        let optimiser = match method {
            DeepClusteringMethod::Dec | DeepClusteringMethod::Idec => FineTuneOptimiser::Sgd {
                lr: 0.01,
                momentum: 0.9,
            },
            DeepClusteringMethod::Dcec => FineTuneOptimiser::Adam { lr: 0.001 },
        };
        Self {
            method,
            k,
            gamma: 0.1,
            alpha: 1.0,
            update_interval: 140,
            max_iterations: 2000,
            batch_size: 256,
            tolerance: 0.001,
            optimiser,
            seed,
        }
    }

    pub fn validate(&self) -> Result<(), EmbeddingError> {
        let bad = |field, message: &str| {
            Err(EmbeddingError::Config {
                field,
                message: message.to_string(),
            })
        };
        if self.k < 2 {
            return bad("k", "must be at least 2");
        }
        if !(self.gamma.is_finite() && self.gamma >= 0.0) {
            return bad("gamma", "must be finite and non-negative");
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return bad("alpha", "must be finite and positive");
        }
        if self.update_interval == 0 || self.max_iterations == 0 || self.batch_size == 0 {
            return bad(
                "update_interval",
                "max_iterations and batch_size must be at least 1",
            );
        }
        if !(0.0..1.0).contains(&self.tolerance) {
            return bad("tolerance", "must be in [0, 1)");
        }
        Ok(())
    }
}

/// Student-t soft assignment (DEC eq. 1): q_ij ∝ (1 + ‖z_i − μ_j‖² / α)^(−(α + 1) / 2), rows
/// normalised to sum to 1. `z` is N × d, `centres` K × d; the result N × K.
pub fn soft_assignment(z: &Tensor, centres: &Tensor, alpha: f64) -> Tensor {
    let d2 = (z.unsqueeze(1) - centres.unsqueeze(0))
        .square()
        .sum_dim_intlist(-1, false, Kind::Float);
    let q = (d2 / alpha + 1.0).pow_tensor_scalar(-(alpha + 1.0) / 2.0);
    let sums = q.sum_dim_intlist(1, true, Kind::Float);
    q / sums
}

/// The target distribution (DEC eq. 3): p_ij ∝ q_ij² / f_j with f_j = Σ_i q_ij, rows
/// normalised. It sharpens Q and keeps large clusters from absorbing the rest.
pub fn target_distribution(q: &Tensor) -> Tensor {
    let weight = q.square() / q.sum_dim_intlist(0, true, Kind::Float);
    let sums = weight.sum_dim_intlist(1, true, Kind::Float);
    weight / sums
}

/// KL(P‖Q) = Σ_ij p_ij log(p_ij / q_ij), averaged over the N rows.
pub fn kl_divergence(p: &Tensor, q: &Tensor) -> Tensor {
    let n = p.size()[0].max(1) as f64;
    (p * (p.clamp_min(1e-12).log() - q.clamp_min(1e-12).log())).sum(Kind::Float) / n
}

/// One target update's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetUpdate {
    pub iteration: usize,
    /// Mean KL(P‖Q) over the clips at this update.
    pub kl: f64,
    /// Share of clips whose hard assignment changed since the previous update.
    pub changed: f64,
}

/// A fine-tuned deep-clustering model.
#[derive(Debug)]
pub struct DeepClustering {
    /// The fine-tuned encoder (and decoder), usable like any [`TrainedEmbedding`].
    pub embedding: TrainedEmbedding,
    /// The learned cluster centres in embedding space.
    pub centres: Vec<Vec<f32>>,
    /// argmax_j q_ij of every clip at the end.
    pub assignments: Vec<usize>,
    pub iterations: usize,
    pub updates: Vec<TargetUpdate>,
}

impl DeepClustering {
    /// Hard assignments (argmax q) of new clips under the learned centres.
    pub fn assign(&self, spectrograms: &[Spectrogram]) -> Result<Vec<usize>, EmbeddingError> {
        let z = rows_tensor(&self.embedding.embed(spectrograms)?)?;
        let centres = rows_tensor(&self.centres)?;
        argmax_rows(&soft_assignment(&z, &centres, 1.0))
    }
}

fn rows_tensor(rows: &[Vec<f32>]) -> Result<Tensor, EmbeddingError> {
    let dim = rows.first().map_or(0, Vec::len) as i64;
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Ok(Tensor::f_from_slice(&flat)?.f_view([rows.len() as i64, dim])?)
}

fn tensor_rows(t: &Tensor) -> Result<Vec<Vec<f32>>, EmbeddingError> {
    let dim = t.size()[1] as usize;
    let flat: Vec<f32> = Vec::try_from(t.f_to_device(Device::Cpu)?.f_flatten(0, -1)?)?;
    Ok(flat.chunks(dim.max(1)).map(<[f32]>::to_vec).collect())
}

fn argmax_rows(q: &Tensor) -> Result<Vec<usize>, EmbeddingError> {
    let idx: Vec<i64> = Vec::try_from(q.f_argmax(1, false)?.f_to_device(Device::Cpu)?)?;
    Ok(idx.into_iter().map(|i| i as usize).collect())
}

fn kmeans_error(e: ClusteringError) -> EmbeddingError {
    EmbeddingError::Config {
        field: "k",
        message: format!("k-means initialisation: {e}"),
    }
}

/// Encoder outputs of all inputs in eval mode, in chunks.
fn embed_inputs(model: &TrainedEmbedding, inputs: &Tensor) -> Tensor {
    let _guard = tch::no_grad_guard();
    let n = inputs.size()[0];
    let chunks: Vec<Tensor> = (0..n)
        .step_by(256)
        .map(|start| {
            let len = 256.min(n - start);
            model
                .model()
                .encoder
                .forward_t(&inputs.narrow(0, start, len), false)
        })
        .collect();
    Tensor::cat(&chunks, 0)
}

/// Fine-tunes `pretrained` (a plain autoencoder, β = 0, with its decoder) on `spectrograms`
/// as `config.method` prescribes.
pub fn fine_tune(
    pretrained: TrainedEmbedding,
    spectrograms: &[Spectrogram],
    config: &DeepClusteringConfig,
) -> Result<DeepClustering, EmbeddingError> {
    config.validate()?;
    if spectrograms.len() < config.k {
        return Err(EmbeddingError::Config {
            field: "k",
            message: format!(
                "{} clips cannot form {} clusters",
                spectrograms.len(),
                config.k
            ),
        });
    }
    let decoder_needed = config.method.keeps_decoder();
    if decoder_needed && pretrained.model().decoder.is_none() {
        return Err(EmbeddingError::Config {
            field: "train.beta",
            message: "IDEC and DCEC fine-tune an autoencoder: pretrain with β < 1".into(),
        });
    }
    let device = pretrained.device();
    let inputs = pretrained.inputs(spectrograms)?;
    let n = spectrograms.len();

    // Centres from k-means on the pretrained embeddings (all three papers).
    let z0 = tensor_rows(&embed_inputs(&pretrained, &inputs))?;
    let kmeans = KMeansParams {
        k: config.k,
        n_runs: 20,
        seed: config.seed,
        ..KMeansParams::default()
    };
    let init = fit_kmeans(&z0, &kmeans).map_err(kmeans_error)?;
    let centre_store = nn::VarStore::new(device);
    let centres = centre_store.root().var_copy(
        "centres",
        &rows_tensor(&init.centroids)?.f_to_device(device)?,
    );

    let build = |vs: &nn::VarStore| -> Result<nn::Optimizer, EmbeddingError> {
        Ok(match config.optimiser {
            FineTuneOptimiser::Sgd { lr, momentum } => nn::Sgd {
                momentum,
                ..Default::default()
            }
            .build(vs, lr)?,
            FineTuneOptimiser::Adam { lr } => nn::Adam::default().build(vs, lr)?,
        })
    };
    let mut net_opt = build(pretrained.var_store())?;
    let mut centre_opt = build(&centre_store)?;

    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut order: Vec<i64> = Vec::new();
    let mut target = Tensor::zeros([0], (Kind::Float, device));
    let mut previous: Option<Vec<usize>> = None;
    let mut updates = Vec::new();
    let mut iteration = 0;
    while iteration < config.max_iterations {
        if iteration % config.update_interval == 0 {
            let q = {
                let _guard = tch::no_grad_guard();
                soft_assignment(&embed_inputs(&pretrained, &inputs), &centres, config.alpha)
            };
            target = target_distribution(&q).detach();
            let hard = argmax_rows(&q)?;
            let changed = previous.as_ref().map_or(1.0, |prev| {
                prev.iter().zip(&hard).filter(|(a, b)| a != b).count() as f64 / n as f64
            });
            updates.push(TargetUpdate {
                iteration,
                kl: kl_divergence(&target, &q).f_double_value(&[])?,
                changed,
            });
            if previous.is_some() && changed < config.tolerance {
                break;
            }
            previous = Some(hard);
        }
        if order.is_empty() {
            order = (0..n as i64).collect();
            order.shuffle(&mut rng);
        }
        let take = config.batch_size.min(order.len());
        let batch: Vec<i64> = order.split_off(order.len() - take);
        let index = Tensor::f_from_slice(&batch)?.f_to_device(device)?;
        let xs = inputs.f_index_select(0, &index)?;
        let model = pretrained.model();
        let z = model.encoder.forward_t(&xs, true);
        let q = soft_assignment(&z, &centres, config.alpha);
        let clustering = kl_divergence(&target.f_index_select(0, &index)?, &q);
        let loss = match (&model.decoder, decoder_needed) {
            (Some(decoder), true) => {
                reconstruction_loss(&decoder.forward_t(&z, true), &xs) + clustering * config.gamma
            }
            _ => clustering,
        };
        if !loss.f_double_value(&[])?.is_finite() {
            return Err(EmbeddingError::NotFinite { epoch: iteration });
        }
        net_opt.zero_grad();
        centre_opt.zero_grad();
        loss.f_backward()?;
        net_opt.step();
        centre_opt.step();
        iteration += 1;
    }
    let q = {
        let _guard = tch::no_grad_guard();
        soft_assignment(&embed_inputs(&pretrained, &inputs), &centres, config.alpha)
    };
    Ok(DeepClustering {
        assignments: argmax_rows(&q)?,
        centres: tensor_rows(&centres.detach())?,
        embedding: pretrained,
        iterations: iteration,
        updates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(rows: &[[f32; 2]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_slice(&flat).view([rows.len() as i64, 2])
    }

    #[test]
    fn soft_assignment_rows_sum_to_one_and_match_the_formula() {
        let z = t(&[[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]]);
        let mu = t(&[[0.0, 0.0], [3.0, 4.0]]);
        let q = soft_assignment(&z, &mu, 1.0);
        let sums: Vec<f32> = Vec::try_from(q.sum_dim_intlist(1, false, Kind::Float)).unwrap();
        for s in sums {
            approx::assert_abs_diff_eq!(s, 1.0, epsilon = 1e-6);
        }
        // Row 0: distances² 0 and 25 → kernels 1 and 1/26 → q = 26/27, 1/27.
        approx::assert_abs_diff_eq!(q.double_value(&[0, 0]), 26.0 / 27.0, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(q.double_value(&[0, 1]), 1.0 / 27.0, epsilon = 1e-6);
    }

    #[test]
    fn target_distribution_sharpens_each_row() {
        let z = t(&[[0.2, 0.1], [2.6, 3.5], [1.0, 1.5], [0.5, 0.4]]);
        let mu = t(&[[0.0, 0.0], [3.0, 4.0]]);
        let q = soft_assignment(&z, &mu, 1.0);
        let p = target_distribution(&q);
        for i in 0..4 {
            let (q0, p0) = (q.double_value(&[i, 0]), p.double_value(&[i, 0]));
            approx::assert_abs_diff_eq!(
                p.double_value(&[i, 0]) + p.double_value(&[i, 1]),
                1.0,
                epsilon = 1e-6
            );
            // The dominant side grows: P is further from uniform than Q.
            assert!(
                (p0 - 0.5).abs() > (q0 - 0.5).abs(),
                "row {i}: q {q0} p {p0}"
            );
        }
    }

    #[test]
    fn kl_is_zero_for_equal_rows_and_positive_otherwise() {
        let q = t(&[[0.7, 0.3], [0.4, 0.6]]);
        approx::assert_abs_diff_eq!(kl_divergence(&q, &q).double_value(&[]), 0.0, epsilon = 1e-7);
        let p = t(&[[0.9, 0.1], [0.2, 0.8]]);
        // By hand: row 0: 0.9 ln(9/7) + 0.1 ln(1/3); row 1: 0.2 ln(1/2) + 0.8 ln(4/3); mean.
        let expected = ((0.9f64 * (9.0f64 / 7.0).ln() + 0.1 * (1.0f64 / 3.0).ln())
            + (0.2 * 0.5f64.ln() + 0.8 * (4.0f64 / 3.0).ln()))
            / 2.0;
        approx::assert_abs_diff_eq!(
            kl_divergence(&p, &q).double_value(&[]),
            expected,
            epsilon = 1e-6
        );
    }

    #[test]
    fn gradient_steps_on_the_centres_lower_the_kl() {
        // Fixed embeddings, learned centres: KL(P‖Q) against a fixed P falls under SGD.
        let z = t(&[[0.0, 0.0], [0.3, 0.1], [4.0, 4.0], [3.8, 4.3], [2.0, 2.2]]);
        let vs = nn::VarStore::new(Device::Cpu);
        let mu = vs.root().var_copy("mu", &t(&[[1.0, 1.0], [3.0, 3.0]]));
        let p = target_distribution(&soft_assignment(&z, &mu, 1.0)).detach();
        let mut opt = nn::Sgd::default().build(&vs, 0.5).unwrap();
        let first = kl_divergence(&p, &soft_assignment(&z, &mu, 1.0)).double_value(&[]);
        let mut last = first;
        for _ in 0..50 {
            let loss = kl_divergence(&p, &soft_assignment(&z, &mu, 1.0));
            opt.zero_grad();
            loss.backward();
            opt.step();
            last = loss.double_value(&[]);
        }
        assert!(last < 0.5 * first, "KL {first} -> {last}");
    }
}

//! AdaDelta (Zeiler 2012), the optimiser of the paper; tch 0.26 offers SGD, Adam, AdamW and
//! RMSprop but not AdaDelta, so it is written here over a VarStore's trainable variables.
//!
//! Per parameter x with gradient g, as PyTorch's `torch.optim.Adadelta` (no weight decay):
//! E[g²] ← ρ·E[g²] + (1 − ρ)·g²; Δ = √(E[Δ²] + ε) / √(E[g²] + ε) · g;
//! E[Δ²] ← ρ·E[Δ²] + (1 − ρ)·Δ²; x ← x − lr·Δ. The paper's "momentum 0.9" is ρ.

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use super::EmbeddingError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaDeltaConfig {
    pub lr: f64,
    pub rho: f64,
    pub eps: f64,
}

impl Default for AdaDeltaConfig {
    fn default() -> Self {
        Self {
            lr: 1.0,
            rho: 0.9,
            eps: 1e-6,
        }
    }
}

impl AdaDeltaConfig {
    pub fn validate(&self) -> Result<(), EmbeddingError> {
        let bad = |field, message: &str| EmbeddingError::Config {
            field,
            message: message.to_string(),
        };
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(bad("train.optimiser.lr", "must be positive"));
        }
        if !(0.0..1.0).contains(&self.rho) {
            return Err(bad("train.optimiser.rho", "must be in [0, 1)"));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(bad("train.optimiser.eps", "must be positive"));
        }
        Ok(())
    }
}

/// The optimiser's state: one running average of g² and one of Δ² per trainable variable.
#[derive(Debug)]
pub struct AdaDelta {
    config: AdaDeltaConfig,
    vars: Vec<Tensor>,
    square_avg: Vec<Tensor>,
    delta_avg: Vec<Tensor>,
}

impl AdaDelta {
    pub fn new(vs: &nn::VarStore, config: AdaDeltaConfig) -> Self {
        let vars = vs.trainable_variables();
        let zeros = |v: &Tensor| v.zeros_like().detach();
        Self {
            square_avg: vars.iter().map(zeros).collect(),
            delta_avg: vars.iter().map(zeros).collect(),
            vars,
            config,
        }
    }

    pub fn zero_grad(&mut self) {
        for v in &mut self.vars {
            v.zero_grad();
        }
    }

    /// One update from the gradients the last `backward` left; variables without a gradient
    /// are skipped.
    pub fn step(&mut self) {
        let AdaDeltaConfig { lr, rho, eps } = self.config;
        tch::no_grad(|| {
            for ((x, sq), acc) in self
                .vars
                .iter_mut()
                .zip(&mut self.square_avg)
                .zip(&mut self.delta_avg)
            {
                let g = x.grad();
                if !g.defined() {
                    continue;
                }
                sq.copy_(&(&*sq * rho + g.square() * (1.0 - rho)));
                let delta = (&*acc + eps).sqrt() / (&*sq + eps).sqrt() * &g;
                acc.copy_(&(&*acc * rho + delta.square() * (1.0 - rho)));
                x.copy_(&(&*x - delta * lr));
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn two_steps_by_hand() {
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().var("x", &[2], nn::Init::Const(0.0));
        tch::no_grad(|| {
            x.shallow_clone()
                .copy_(&Tensor::from_slice(&[1.0f32, -2.0]))
        });
        let mut opt = AdaDelta::new(&vs, AdaDeltaConfig::default());
        // L = Σ x², g = 2x. Step 1 at x = (1, −2): g = (2, −4); E[g²] = 0.1·g² = (0.4, 1.6);
        // Δ = √1e-6 / √(E[g²] + 1e-6) · g; E[Δ²] = 0.1·Δ².
        let d1 = |g: f64| 1e-3 / (0.1 * g * g + 1e-6).sqrt() * g;
        let (d1a, d1b) = (d1(2.0), d1(-4.0));
        opt.zero_grad();
        x.square().sum(Kind::Float).backward();
        opt.step();
        let after1: Vec<f32> = Vec::try_from(&x).unwrap();
        approx::assert_abs_diff_eq!(after1[0] as f64, 1.0 - d1a, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(after1[1] as f64, -2.0 - d1b, epsilon = 1e-6);
        // Step 2: g' = 2x₁; E[g²] = 0.9·0.1·g² + 0.1·g'²; Δ' = √(0.1·Δ² + 1e-6)/√(E[g²] + 1e-6)·g'.
        let d2 = |g: f64, d: f64, x1: f64| {
            let g2 = 2.0 * x1;
            let sq = 0.9 * 0.1 * g * g + 0.1 * g2 * g2;
            (0.1 * d * d + 1e-6).sqrt() / (sq + 1e-6).sqrt() * g2
        };
        let expect_a = (1.0 - d1a) - d2(2.0, d1a, 1.0 - d1a);
        let expect_b = (-2.0 - d1b) - d2(-4.0, d1b, -2.0 - d1b);
        opt.zero_grad();
        x.square().sum(Kind::Float).backward();
        opt.step();
        let after2: Vec<f32> = Vec::try_from(&x).unwrap();
        approx::assert_abs_diff_eq!(after2[0] as f64, expect_a, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(after2[1] as f64, expect_b, epsilon = 1e-6);
        // The figures themselves, so that a wrong formula shared by both sides still fails:
        // Δ₁ for g = 2 is 0.002 / √0.400001 ≈ 0.0031622737.
        approx::assert_abs_diff_eq!(d1a, 0.003_162_273_7, epsilon = 1e-9);
    }
}

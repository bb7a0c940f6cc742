//! The losses of SE and SE-R (paper §III-D): the triplet loss on squared Euclidean distances,
//! the reconstruction L2 of the decoder, and their β-weighted sum.

use tch::{Kind, Reduction, Tensor};

/// L_t = mean over the batch of max(0, ‖f(a) − f(p)‖² − ‖f(a) − f(n)‖² + α), on embeddings of
/// shape N × dim.
pub fn triplet_loss(anchor: &Tensor, positive: &Tensor, negative: &Tensor, margin: f64) -> Tensor {
    let d_pos = (anchor - positive)
        .square()
        .sum_dim_intlist(-1, false, Kind::Float);
    let d_neg = (anchor - negative)
        .square()
        .sum_dim_intlist(-1, false, Kind::Float);
    (d_pos - d_neg + margin).clamp_min(0.0).mean(Kind::Float)
}

/// L_r: mean squared error of the reconstruction against the (normalised) input.
pub fn reconstruction_loss(reconstruction: &Tensor, input: &Tensor) -> Tensor {
    reconstruction.mse_loss(input, Reduction::Mean)
}

/// L = β·L_t + (1 − β)·L_r; without a reconstruction (SE) it is β·L_t.
pub fn combined_loss(triplet: &Tensor, reconstruction: Option<&Tensor>, beta: f64) -> Tensor {
    match reconstruction {
        Some(r) => triplet * beta + r * (1.0 - beta),
        None => triplet * beta,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(rows: &[[f32; 2]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_slice(&flat).view([rows.len() as i64, 2])
    }

    #[test]
    fn triplet_loss_by_hand() {
        // Row 0: d(a,p) = 1² + 0² = 1, d(a,n) = 2² + 2² = 8 → max(0, 1 − 8 + 1) = 0.
        // Row 1: d(a,p) = 1² + 1² = 2, d(a,n) = 0.5² + 0² = 0.25 → 2 − 0.25 + 1 = 2.75.
        // Row 2: d(a,p) = 0, d(a,n) = 1 → 0 − 1 + 1 = 0 (exactly at the margin).
        let a = t(&[[0.0, 0.0], [1.0, 1.0], [3.0, -1.0]]);
        let p = t(&[[1.0, 0.0], [2.0, 2.0], [3.0, -1.0]]);
        let n = t(&[[2.0, 2.0], [1.5, 1.0], [3.0, 0.0]]);
        let loss = triplet_loss(&a, &p, &n, 1.0).double_value(&[]);
        approx::assert_abs_diff_eq!(loss, 2.75 / 3.0, epsilon = 1e-6);
        // A margin of 3 makes every row active: (1 − 8 + 3) → 0, (2 − 0.25 + 3) = 4.75, (0 − 1 + 3) = 2.
        let loss = triplet_loss(&a, &p, &n, 3.0).double_value(&[]);
        approx::assert_abs_diff_eq!(loss, (4.75 + 2.0) / 3.0, epsilon = 1e-6);
    }

    #[test]
    fn reconstruction_and_combined_by_hand() {
        let x = t(&[[1.0, 2.0], [0.0, -1.0]]);
        let y = t(&[[1.5, 2.0], [2.0, -1.0]]);
        // (0.25 + 0 + 4 + 0) / 4.
        let r = reconstruction_loss(&y, &x);
        approx::assert_abs_diff_eq!(r.double_value(&[]), 1.0625, epsilon = 1e-6);
        let lt = Tensor::from(2.0f32);
        let l = combined_loss(&lt, Some(&r), 0.5).double_value(&[]);
        approx::assert_abs_diff_eq!(l, 0.5 * 2.0 + 0.5 * 1.0625, epsilon = 1e-6);
        let l = combined_loss(&lt, Some(&r), 0.25).double_value(&[]);
        approx::assert_abs_diff_eq!(l, 0.25 * 2.0 + 0.75 * 1.0625, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(combined_loss(&lt, None, 1.0).double_value(&[]), 2.0);
    }

    #[test]
    fn triplet_loss_has_gradient_only_on_active_rows() {
        let a = t(&[[0.0, 0.0], [1.0, 1.0]]).set_requires_grad(true);
        let p = t(&[[1.0, 0.0], [2.0, 2.0]]);
        let n = t(&[[2.0, 2.0], [1.5, 1.0]]);
        triplet_loss(&a, &p, &n, 1.0).backward();
        let g: Vec<f32> = Vec::try_from(a.grad().flatten(0, -1)).unwrap();
        // Row 0 inactive. Row 1: ∂/∂a [‖a−p‖² − ‖a−n‖²] / N = (2(a−p) − 2(a−n)) / 2 = n − p.
        assert_eq!(&g[..2], &[0.0, 0.0]);
        approx::assert_abs_diff_eq!(g[2], -0.5, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(g[3], -1.0, epsilon = 1e-6);
    }
}

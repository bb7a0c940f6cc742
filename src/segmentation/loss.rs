//! The segmentation loss: cross-entropy weighted per class (ENet weights, see
//! [`super::labels::class_weights`]) over the labelled pixels only. Pixels labelled
//! [`super::IGNORE`] contribute neither to the sum nor to its normaliser, so a batch's loss is
//! the weighted mean over its labelled pixels, and a batch without any is 0 with zero gradient
//! (a random crop may miss the path).

use tch::{Kind, Tensor};

use super::labels::IGNORE;

/// `logits` N×K×H×W, `labels` N×H×W integer (values < K, or [`IGNORE`]), `weights` K floats:
/// Σ w_y · (−log softmax_y) / Σ w_y over the labelled pixels.
pub fn weighted_cross_entropy(logits: &Tensor, labels: &Tensor, weights: &Tensor) -> Tensor {
    let labels = labels.to_kind(Kind::Int64);
    let labelled = labels.ne(IGNORE as i64);
    let safe = labels.where_self(&labelled, &labels.zeros_like());
    let log_p = logits.log_softmax(1, Kind::Float);
    let nll = -log_p.gather(1, &safe.unsqueeze(1), false).squeeze_dim(1);
    let w = weights.index_select(0, &safe.flatten(0, -1)).view_as(&safe)
        * labelled.to_kind(Kind::Float);
    (nll * &w).sum(Kind::Float) / w.sum(Kind::Float).clamp_min(1e-12)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn logits() -> Tensor {
        tch::manual_seed(3);
        Tensor::randn([2, 3, 4, 5], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true)
    }

    fn labels() -> Tensor {
        // Half the pixels ignored, the rest cycling through the classes.
        let values: Vec<i64> = (0..40)
            .map(|i| {
                if i % 2 == 0 {
                    IGNORE as i64
                } else {
                    (i / 2) % 3
                }
            })
            .collect();
        Tensor::from_slice(&values).view([2, 4, 5])
    }

    #[test]
    fn ignored_pixels_get_exactly_zero_gradient() {
        let x = logits();
        let y = labels();
        let w = Tensor::from_slice(&[1.0f32, 2.0, 0.5]);
        let loss = weighted_cross_entropy(&x, &y, &w);
        loss.backward();
        let grad = x.grad();
        let ignored = y.eq(IGNORE as i64).unsqueeze(1).expand_as(&grad);
        let at_ignored = grad.masked_select(&ignored).abs().max().double_value(&[]);
        let at_labelled = grad
            .masked_select(&ignored.logical_not())
            .abs()
            .max()
            .double_value(&[]);
        assert_eq!(at_ignored, 0.0);
        assert!(at_labelled > 1e-4, "{at_labelled}");
    }

    #[test]
    fn changing_ignored_logits_leaves_the_loss_unchanged() {
        let x = logits();
        let y = labels();
        let w = Tensor::from_slice(&[1.0f32, 2.0, 0.5]);
        let before = weighted_cross_entropy(&x, &y, &w).double_value(&[]);
        let ignored = y.eq(IGNORE as i64).unsqueeze(1).expand_as(&x);
        let noisy = x.detach() + Tensor::randn_like(&x) * 10.0 * ignored.to_kind(Kind::Float);
        let after = weighted_cross_entropy(&noisy, &y, &w).double_value(&[]);
        assert_relative_eq!(before, after, epsilon = 1e-6);
    }

    #[test]
    fn matches_the_weighted_mean_of_per_pixel_nll() {
        let x = Tensor::from_slice(&[2.0f32, 0.0, 0.0, 1.0]).view([1, 2, 1, 2]);
        let y = Tensor::from_slice(&[0i64, 1]).view([1, 1, 2]);
        let w = Tensor::from_slice(&[1.0f32, 3.0]);
        // Pixel 0: logits (2, 0), class 0; pixel 1: logits (0, 1), class 1.
        let nll0 = -(2f64.exp() / (2f64.exp() + 1.0)).ln();
        let nll1 = -(1f64.exp() / (1.0 + 1f64.exp())).ln();
        let want = (nll0 + 3.0 * nll1) / 4.0;
        let got = weighted_cross_entropy(&x, &y, &w).double_value(&[]);
        assert_relative_eq!(got, want, epsilon = 1e-5);
    }

    #[test]
    fn a_batch_without_labels_has_zero_loss() {
        let x = logits();
        let y = Tensor::full([2, 4, 5], IGNORE as i64, (Kind::Int64, tch::Device::Cpu));
        let loss =
            weighted_cross_entropy(&x, &y, &Tensor::ones([3], (Kind::Float, tch::Device::Cpu)));
        assert_eq!(loss.double_value(&[]), 0.0);
    }
}

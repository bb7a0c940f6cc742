//! Label images for the segmentation network. A weak label image carries, on each BEV pixel of
//! the robot's later path, the audio cluster of the clip recorded there (paper §III-E); every
//! other pixel is [`IGNORE`] and takes no part in the loss. Dense label images (the supervised
//! reference) come from the simulator's ground-truth masks.
//!
//! Class weights follow ENet's rule on the label frequencies (Paszke et al. 2016), the
//! log-scale weighting the paper cites: w_k = 1 / ln(c + p_k) with c = [`WEIGHT_C`] = 1.02 and
//! p_k the share of labelled pixels in class k, so rare classes weigh up to 1 / ln 1.02 ≈ 50.5
//! and a class holding every pixel weighs 1 / ln 2.02 ≈ 1.42.

use crate::geometry::path::NO_CLIP;

/// Label value of pixels the loss ignores (unlabelled, unseen, unassigned clip).
pub const IGNORE: u8 = 255;
/// ENet's constant c in w = 1 / ln(c + p).
pub const WEIGHT_C: f64 = 1.02;

/// Which cluster each clip of a recording belongs to, by clip index (`None`: no cluster).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClipClusters {
    clusters: Vec<Option<u8>>,
}

impl ClipClusters {
    /// From `(clip_index, cluster)` pairs; clusters ≥ 255 cannot be stored in a u8 label image
    /// and count as unassigned.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (usize, Option<usize>)>) -> Self {
        let mut clusters = Vec::new();
        for (clip, cluster) in pairs {
            if clip >= clusters.len() {
                clusters.resize(clip + 1, None);
            }
            clusters[clip] = cluster.and_then(|c| u8::try_from(c).ok().filter(|&c| c != IGNORE));
        }
        Self { clusters }
    }

    pub fn cluster_of(&self, clip: u32) -> Option<u8> {
        if clip == NO_CLIP {
            return None;
        }
        self.clusters.get(clip as usize).copied().flatten()
    }
}

/// A frame's weak label image: the cluster of the clip covering each pixel, [`IGNORE`] where no
/// clip covers it or the clip has no cluster.
pub fn weak_label_image(clip_labels: &[u32], clusters: &ClipClusters) -> Vec<u8> {
    clip_labels
        .iter()
        .map(|&clip| clusters.cluster_of(clip).unwrap_or(IGNORE))
        .collect()
}

/// Self-training labels for one frame: its weak labels where it has them, elsewhere the
/// model's own prediction where that is at least `min_confidence` sure (its max softmax),
/// [`IGNORE`] where it is less sure or the pixel is unseen. `predicted` and `confidence` are
/// the model's, row-major like `weak`.
pub fn pseudo_labels(
    weak: &[u8],
    predicted: &[u8],
    confidence: &[f32],
    min_confidence: f32,
) -> Vec<u8> {
    weak.iter()
        .zip(predicted.iter().zip(confidence))
        .map(|(&w, (&p, &c))| {
            if w != IGNORE {
                w
            } else if p != IGNORE && c >= min_confidence {
                p
            } else {
                IGNORE
            }
        })
        .collect()
}

/// A dense ground-truth mask as labels: classes below `num_classes` kept, everything else
/// (the simulator's unseen 255 included) ignored.
pub fn dense_labels(mask: &[u8], num_classes: usize) -> Vec<u8> {
    mask.iter()
        .map(|&c| {
            if (c as usize) < num_classes {
                c
            } else {
                IGNORE
            }
        })
        .collect()
}

/// Labelled pixels per class over label images (values ≥ `num_classes` are not counted).
pub fn class_histogram<'a>(
    labels: impl IntoIterator<Item = &'a [u8]>,
    num_classes: usize,
) -> Vec<u64> {
    let mut counts = vec![0u64; num_classes];
    for image in labels {
        for &l in image {
            if let Some(c) = counts.get_mut(l as usize) {
                *c += 1;
            }
        }
    }
    counts
}

/// ENet class weights w_k = 1 / ln(c + p_k) from a histogram; an empty histogram gives every
/// class the weight of p = 0.
pub fn class_weights(histogram: &[u64], c: f64) -> Vec<f32> {
    let total: u64 = histogram.iter().sum();
    histogram
        .iter()
        .map(|&n| {
            let p = if total == 0 {
                0.0
            } else {
                n as f64 / total as f64
            };
            (1.0 / (c + p).ln()) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn weak_labels_carry_the_cluster_of_each_clip_and_ignore_the_rest() {
        let clusters = ClipClusters::from_pairs([(0, Some(2)), (1, None), (3, Some(0))]);
        let labels = weak_label_image(&[0, 1, 2, 3, NO_CLIP, 99], &clusters);
        assert_eq!(labels, vec![2, IGNORE, IGNORE, 0, IGNORE, IGNORE]);
    }

    #[test]
    fn pseudo_labels_keep_weak_labels_and_add_only_confident_seen_predictions() {
        let weak = [3, IGNORE, IGNORE, IGNORE, 1];
        let predicted = [0, 2, 2, IGNORE, 4];
        let confidence = [0.99, 0.95, 0.5, 0.0, 0.99];
        assert_eq!(
            pseudo_labels(&weak, &predicted, &confidence, 0.9),
            vec![3, 2, IGNORE, IGNORE, 1]
        );
    }

    #[test]
    fn clusters_that_do_not_fit_a_u8_label_are_unassigned() {
        let clusters = ClipClusters::from_pairs([(0, Some(255)), (1, Some(300)), (2, Some(254))]);
        assert_eq!(clusters.cluster_of(0), None);
        assert_eq!(clusters.cluster_of(1), None);
        assert_eq!(clusters.cluster_of(2), Some(254));
    }

    #[test]
    fn class_weights_on_a_known_histogram() {
        // p = (0.5, 0.25, 0.25, 0): w = 1/ln(1.52), 1/ln(1.27), 1/ln(1.27), 1/ln(1.02).
        let w = class_weights(&[200, 100, 100, 0], WEIGHT_C);
        assert_relative_eq!(w[0], 2.388_f32, epsilon = 1e-3);
        assert_relative_eq!(w[1], 4.184_f32, epsilon = 1e-3);
        assert_eq!(w[1], w[2]);
        assert_relative_eq!(w[3], 50.498_f32, epsilon = 1e-2);
        assert!(w[0] < w[1] && w[1] < w[3], "rarer classes weigh more");
    }

    #[test]
    fn histogram_counts_labels_below_k_only() {
        let a: &[u8] = &[0, 1, 1, IGNORE, 7];
        let b: &[u8] = &[2, 2, 2];
        assert_eq!(class_histogram([a, b], 3), vec![1, 2, 3]);
    }

    #[test]
    fn dense_labels_ignore_unseen_and_out_of_range_classes() {
        assert_eq!(dense_labels(&[0, 4, 5, 255], 5), vec![0, 4, IGNORE, IGNORE]);
    }
}

//! The paper's yardsticks: how well unsupervised audio clusters and the segmentation trained on
//! them agree with the (simulated) ground truth.
//!
//! Clusters carry no names, so every score first matches predicted clusters to true classes with
//! the Hungarian (Kuhn–Munkres) algorithm on the clips' count matrix; masks, weak labels and maps
//! are then scored through that same matching. NMI uses the arithmetic mean of the two entropies
//! as normaliser, NMI = I(U; V) / ((H(U) + H(V)) / 2), scikit-learn's default for
//! `normalized_mutual_info_score` (natural logarithms; the base cancels).

use serde::Serialize;

use crate::planning::{path_cost, plan_route, Algorithm, ClassGrid, CostTable, PlanError};

/// A mask or raster value with no class.
pub const IGNORE: u8 = 255;

/// Why a score cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    #[error("{predicted} predictions but {truth} ground-truth labels")]
    LengthMismatch { predicted: usize, truth: usize },
    #[error("nothing to score: no clips")]
    Empty,
    #[error("the predicted mask has {predicted} pixels, the ground truth {truth}")]
    MaskSizeMismatch { predicted: usize, truth: usize },
    #[error("route path is empty")]
    EmptyRoute,
    #[error("no optimal ground-truth route: {0}")]
    NoOptimalRoute(#[from] PlanError),
}

/// Which true class each predicted cluster stands for; `None` for clusters left over when there
/// are more clusters than classes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Matching {
    pub cluster_to_class: Vec<Option<usize>>,
    pub num_classes: usize,
}

impl Matching {
    /// The class a predicted cluster index stands for (`None`: unmatched or out of range).
    pub fn class_of(&self, cluster: u8) -> Option<usize> {
        self.cluster_to_class
            .get(cluster as usize)
            .copied()
            .flatten()
    }
}

/// Counts `counts[p][t]` of items in predicted cluster `p` and true class `t`.
pub fn contingency(predicted: &[usize], truth: &[usize]) -> Result<Vec<Vec<u64>>, MetricError> {
    if predicted.len() != truth.len() {
        return Err(MetricError::LengthMismatch {
            predicted: predicted.len(),
            truth: truth.len(),
        });
    }
    let k_pred = predicted.iter().max().map_or(0, |m| m + 1);
    let k_true = truth.iter().max().map_or(0, |m| m + 1);
    let mut counts = vec![vec![0u64; k_true]; k_pred];
    for (p, t) in predicted.iter().zip(truth) {
        counts[*p][*t] += 1;
    }
    Ok(counts)
}

/// The assignment of rows to columns that maximises the sum of the matched counts
/// (Kuhn–Munkres with potentials on the square matrix padded with zeros, O(n³)). Rows and
/// columns may differ in number; `result[row]` is its column, `None` where it has none.
pub fn hungarian_max(counts: &[Vec<u64>]) -> Vec<Option<usize>> {
    let rows = counts.len();
    let cols = counts.iter().map(Vec::len).max().unwrap_or(0);
    let n = rows.max(cols);
    if n == 0 {
        return Vec::new();
    }
    let max = counts.iter().flatten().copied().max().unwrap_or(0) as i64;
    // Minimise max − count; padding cells count 0.
    let cost = |r: usize, c: usize| -> i64 {
        max - counts
            .get(r)
            .and_then(|row| row.get(c))
            .copied()
            .unwrap_or(0) as i64
    };
    // 1-based potentials u (rows), v (columns); owner[c] = row matched to column c (0 = none).
    let mut u = vec![0i64; n + 1];
    let mut v = vec![0i64; n + 1];
    let mut owner = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    for row in 1..=n {
        owner[0] = row;
        let mut col0 = 0usize;
        let mut min_slack = vec![i64::MAX; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[col0] = true;
            let r0 = owner[col0];
            let mut delta = i64::MAX;
            let mut col1 = 0usize;
            for c in 1..=n {
                if used[c] {
                    continue;
                }
                let slack = cost(r0 - 1, c - 1) - u[r0] - v[c];
                if slack < min_slack[c] {
                    min_slack[c] = slack;
                    way[c] = col0;
                }
                if min_slack[c] < delta {
                    delta = min_slack[c];
                    col1 = c;
                }
            }
            for c in 0..=n {
                if used[c] {
                    u[owner[c]] += delta;
                    v[c] -= delta;
                } else {
                    min_slack[c] -= delta;
                }
            }
            col0 = col1;
            if owner[col0] == 0 {
                break;
            }
        }
        // Augment along the alternating path.
        loop {
            let prev = way[col0];
            owner[col0] = owner[prev];
            col0 = prev;
            if col0 == 0 {
                break;
            }
        }
    }
    let mut result = vec![None; rows];
    for (c, &r) in owner.iter().enumerate().skip(1) {
        if (1..=rows).contains(&r) && c <= cols {
            result[r - 1] = Some(c - 1);
        }
    }
    result
}

/// Clip clustering scores.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClusteringScores {
    pub clips: usize,
    /// Share of clips whose cluster's matched class is their true class.
    pub accuracy: f64,
    pub nmi: f64,
    pub matching: Matching,
}

/// Accuracy under the best one-to-one matching of clusters to classes, and NMI.
/// `num_classes` is the number of true classes (the matching covers at least these).
pub fn score_clustering(
    predicted: &[usize],
    truth: &[usize],
    num_classes: usize,
) -> Result<ClusteringScores, MetricError> {
    if predicted.is_empty() && truth.is_empty() {
        return Err(MetricError::Empty);
    }
    let mut counts = contingency(predicted, truth)?;
    // Classes no clip has still take part in the matching, so that a cluster no clip has
    // (but masks or the map may use) can stand for one of them; with no evidence either way
    // the pairing among such clusters and classes is arbitrary.
    for row in &mut counts {
        if row.len() < num_classes {
            row.resize(num_classes, 0);
        }
    }
    let assignment = hungarian_max(&counts);
    let matched: u64 = assignment
        .iter()
        .enumerate()
        .filter_map(|(p, t)| t.map(|t| counts[p][t]))
        .sum();
    Ok(ClusteringScores {
        clips: predicted.len(),
        accuracy: matched as f64 / predicted.len() as f64,
        nmi: nmi_from_counts(&counts),
        matching: Matching {
            cluster_to_class: assignment,
            num_classes: num_classes.max(truth.iter().max().map_or(0, |m| m + 1)),
        },
    })
}

/// Normalised mutual information, arithmetic normalisation. Like scikit-learn, two labelings
/// that each put everything in one group score 1, and zero mutual information scores 0.
pub fn nmi(predicted: &[usize], truth: &[usize]) -> Result<f64, MetricError> {
    Ok(nmi_from_counts(&contingency(predicted, truth)?))
}

fn nmi_from_counts(counts: &[Vec<u64>]) -> f64 {
    let total: u64 = counts.iter().flatten().sum();
    if total == 0 {
        return 1.0;
    }
    let n = total as f64;
    let row_sums: Vec<f64> = counts
        .iter()
        .map(|r| r.iter().sum::<u64>() as f64)
        .collect();
    let cols = counts.iter().map(Vec::len).max().unwrap_or(0);
    let col_sums: Vec<f64> = (0..cols)
        .map(|c| {
            counts
                .iter()
                .map(|r| r.get(c).copied().unwrap_or(0))
                .sum::<u64>() as f64
        })
        .collect();
    let used_rows = row_sums.iter().filter(|s| **s > 0.0).count();
    let used_cols = col_sums.iter().filter(|s| **s > 0.0).count();
    if used_rows == 1 && used_cols == 1 {
        return 1.0;
    }
    let entropy = |sums: &[f64]| -> f64 {
        sums.iter()
            .filter(|s| **s > 0.0)
            .map(|s| -(s / n) * (s / n).ln())
            .sum()
    };
    let mut mutual = 0.0;
    for (r, row) in counts.iter().enumerate() {
        for (c, count) in row.iter().enumerate() {
            if *count > 0 {
                let p = *count as f64 / n;
                mutual += p * (p * n * n / (row_sums[r] * col_sums[c])).ln();
            }
        }
    }
    if mutual <= 0.0 {
        return 0.0;
    }
    let normaliser = 0.5 * (entropy(&row_sums) + entropy(&col_sums));
    (mutual / normaliser).min(1.0)
}

/// Accumulates the confusion of many masks against their ground truth: per-class IoU, pixel
/// accuracy and where each class's errors go.
#[derive(Debug, Clone)]
pub struct SegmentationAccumulator {
    matching: Matching,
    /// `confusion[t][p]`: pixels of true class `t` predicted as class `p`; column
    /// `num_classes` holds those of an unmatched cluster.
    confusion: Vec<Vec<u64>>,
    masks: usize,
}

/// Per-class IoU, their mean and pixel accuracy of BEV masks against dense ground truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentationScores {
    pub masks: usize,
    /// Pixels known in both the prediction and the ground truth.
    pub pixels: u64,
    pub pixel_accuracy: f64,
    /// IoU per true class; `None` for a class absent from both prediction and ground truth.
    pub per_class_iou: Vec<Option<f64>>,
    /// Mean over the classes with an IoU.
    pub miou: f64,
    /// `confusion[t][p]`: scored pixels of true class `t` predicted as class `p` (through the
    /// matching); the last column counts those predicted as an unmatched cluster.
    pub confusion: Vec<Vec<u64>>,
}

impl SegmentationScores {
    /// Of true class `t`'s scored pixels, the share predicted as each class (the last entry:
    /// unmatched clusters); `None` if the ground truth has none of `t`.
    pub fn confusion_row_shares(&self, t: usize) -> Option<Vec<f64>> {
        let row = self.confusion.get(t)?;
        let total: u64 = row.iter().sum();
        (total > 0).then(|| row.iter().map(|&n| ratio(n, total)).collect())
    }
}

impl SegmentationAccumulator {
    pub fn new(matching: Matching) -> Self {
        let k = matching.num_classes;
        Self {
            matching,
            confusion: vec![vec![0; k + 1]; k],
            masks: 0,
        }
    }

    /// Adds one mask of predicted cluster indices against its ground-truth class mask; pixels
    /// that are 255 in either are ignored, and so are true classes beyond the matching's. A
    /// pixel of an unmatched cluster is wrong for its true class and counts against no other
    /// class.
    pub fn add(&mut self, predicted: &[u8], truth: &[u8]) -> Result<(), MetricError> {
        if predicted.len() != truth.len() {
            return Err(MetricError::MaskSizeMismatch {
                predicted: predicted.len(),
                truth: truth.len(),
            });
        }
        let k = self.matching.num_classes;
        for (p, t) in predicted.iter().zip(truth) {
            if *p == IGNORE || *t == IGNORE {
                continue;
            }
            let Some(row) = self.confusion.get_mut(*t as usize) else {
                continue;
            };
            let p = self.matching.class_of(*p).filter(|p| *p < k).unwrap_or(k);
            row[p] += 1;
        }
        self.masks += 1;
        Ok(())
    }

    pub fn finish(&self) -> SegmentationScores {
        let k = self.matching.num_classes;
        let m = &self.confusion;
        let per_class_iou: Vec<Option<f64>> = (0..k)
            .map(|c| {
                let true_pos = m[c][c];
                let false_neg: u64 = m[c].iter().sum::<u64>() - true_pos;
                let false_pos: u64 = (0..k).filter(|&t| t != c).map(|t| m[t][c]).sum();
                let union = true_pos + false_pos + false_neg;
                (union > 0).then(|| true_pos as f64 / union as f64)
            })
            .collect();
        let present: Vec<f64> = per_class_iou.iter().flatten().copied().collect();
        let correct: u64 = (0..k).map(|c| m[c][c]).sum();
        let scored: u64 = m.iter().flatten().sum();
        SegmentationScores {
            masks: self.masks,
            pixels: scored,
            pixel_accuracy: ratio(correct, scored),
            miou: if present.is_empty() {
                0.0
            } else {
                present.iter().sum::<f64>() / present.len() as f64
            },
            per_class_iou,
            confusion: m.clone(),
        }
    }
}

fn ratio(num: u64, den: u64) -> f64 {
    if den == 0 {
        0.0
    } else {
        num as f64 / den as f64
    }
}

/// Recall of the weak (path) labels: of the labelled pixels that the ground truth knows, the
/// share whose label, mapped by the matching, is the true class.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct WeakLabelScores {
    pub masks: usize,
    pub labelled_pixels: u64,
    pub recall: f64,
    #[serde(skip)]
    correct: u64,
}

impl WeakLabelScores {
    pub fn add(
        &mut self,
        labels: &[u8],
        truth: &[u8],
        matching: &Matching,
    ) -> Result<(), MetricError> {
        if labels.len() != truth.len() {
            return Err(MetricError::MaskSizeMismatch {
                predicted: labels.len(),
                truth: truth.len(),
            });
        }
        for (l, t) in labels.iter().zip(truth) {
            if *l == IGNORE || *t == IGNORE {
                continue;
            }
            self.labelled_pixels += 1;
            if matching.class_of(*l) == Some(*t as usize) {
                self.correct += 1;
            }
        }
        self.masks += 1;
        self.recall = ratio(self.correct, self.labelled_pixels);
        Ok(())
    }
}

/// A predicted map against the ground-truth world raster.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapScores {
    /// Known map cells whose centre lies on a known ground-truth cell.
    pub compared_cells: u64,
    /// Share of the compared cells whose class, mapped by the matching, is the true one.
    pub accuracy: f64,
    /// Area of the compared cells over the area of the known ground-truth cells.
    pub coverage: f64,
}

/// Scores each known cell of `predicted` at its centre against the ground-truth cell that holds
/// that world point, so the two rasters may differ in resolution and extent.
pub fn score_map(predicted: &ClassGrid, truth: &ClassGrid, matching: &Matching) -> MapScores {
    let geo = *predicted.georef();
    let (mut compared, mut correct) = (0u64, 0u64);
    for (i, cluster) in predicted.cells().iter().enumerate() {
        if *cluster == IGNORE {
            continue;
        }
        let cell = crate::planning::GridCell {
            row: i / geo.width,
            col: i % geo.width,
        };
        let [x, y] = geo.cell_centre(cell);
        let Some(t) = truth.class_at(x, y).filter(|t| *t != IGNORE) else {
            continue;
        };
        compared += 1;
        if matching.class_of(*cluster) == Some(t as usize) {
            correct += 1;
        }
    }
    let truth_known = truth.cells().iter().filter(|t| **t != IGNORE).count() as f64;
    let truth_area = truth_known * truth.georef().resolution.powi(2);
    let compared_area = compared as f64 * geo.resolution.powi(2);
    MapScores {
        compared_cells: compared,
        accuracy: ratio(correct, compared),
        coverage: if truth_area > 0.0 {
            compared_area / truth_area
        } else {
            0.0
        },
    }
}

/// A route's ground-truth cost against the optimum on the ground truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RouteScores {
    /// `None` when the route crosses a cell impassable on the ground truth or leaves its map.
    pub route_cost: Option<f64>,
    pub optimal_cost: f64,
    /// route_cost / optimal_cost (1 when both are 0); `None` when the route is not traversable
    /// (or costs something where the optimum costs 0).
    pub ratio: Option<f64>,
    pub traversable: bool,
    pub route_length_m: f64,
    pub optimal_length_m: f64,
}

/// Evaluates a route (world points, e.g. the service's cell centres) on the ground-truth raster
/// by the contract's cost rule, and plans the optimal ground-truth route between the cells
/// holding its two ends with the same costs.
pub fn score_route(
    path: &[[f64; 2]],
    truth: &ClassGrid,
    class_costs: &CostTable,
) -> Result<RouteScores, MetricError> {
    let (Some(first), Some(last)) = (path.first(), path.last()) else {
        return Err(MetricError::EmptyRoute);
    };
    let route_cost = path_cost(truth, class_costs, path);
    let optimal = plan_route(truth, class_costs, *first, *last, Algorithm::AStar)?;
    let ratio = route_cost.and_then(|cost| {
        if optimal.cost > 0.0 {
            Some(cost / optimal.cost)
        } else {
            (cost == 0.0).then_some(1.0)
        }
    });
    Ok(RouteScores {
        route_cost,
        optimal_cost: optimal.cost,
        ratio,
        traversable: route_cost.is_some(),
        route_length_m: crate::planning::polyline_length(path),
        optimal_length_m: optimal.length_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::GridGeoref;
    use approx::assert_abs_diff_eq;

    #[test]
    fn a_permuted_perfect_clustering_scores_one() {
        let truth = [0, 0, 1, 1, 2, 2, 2, 3];
        let predicted = [2, 2, 0, 0, 3, 3, 3, 1];
        let s = score_clustering(&predicted, &truth, 4).unwrap();
        assert_eq!(s.accuracy, 1.0);
        assert_abs_diff_eq!(s.nmi, 1.0, epsilon = 1e-12);
        assert_eq!(
            s.matching.cluster_to_class,
            vec![Some(1), Some(3), Some(0), Some(2)]
        );
    }

    #[test]
    fn a_known_2x2_confusion_gives_the_known_numbers() {
        // Cluster 0 holds 3 of class 0 and 1 of class 1; cluster 1 holds 1 of class 0 and
        // 3 of class 1 (N = 8). Accuracy = (3 + 3) / 8 = 0.75.
        // Marginals are all 1/2, so H(U) = H(V) = ln 2 and
        // I = 2·(3/8)·ln((3/8)/(1/4)) + 2·(1/8)·ln((1/8)/(1/4)) = (3/4)·ln 1.5 − (1/4)·ln 2
        //   = 0.304099 − 0.173287 = 0.130812; NMI = I / ln 2 = 0.188722
        // (the same formula in Python's math module: 0.18872187554086714).
        let truth = [0, 0, 0, 1, 0, 1, 1, 1];
        let predicted = [0, 0, 0, 0, 1, 1, 1, 1];
        let s = score_clustering(&predicted, &truth, 2).unwrap();
        assert_abs_diff_eq!(s.accuracy, 0.75, epsilon = 1e-12);
        let expected = (0.75 * 1.5f64.ln() - 0.25 * 2f64.ln()) / 2f64.ln();
        assert_abs_diff_eq!(s.nmi, expected, epsilon = 1e-12);
        assert_abs_diff_eq!(s.nmi, 0.18872187554086714, epsilon = 1e-12);
    }

    #[test]
    fn a_known_3x2_confusion_with_more_clusters_than_classes() {
        // Counts [cluster][class]: [[4, 0], [1, 3], [0, 2]], N = 10.
        // Best matching: cluster 0 → class 0 (4), cluster 1 → class 1 (3); cluster 2 unmatched.
        // Accuracy = 7 / 10. Rows p = (0.4, 0.4, 0.2), columns q = (0.5, 0.5).
        // H(U) = −2·0.4 ln 0.4 − 0.2 ln 0.2 = 1.054920, H(V) = ln 2 = 0.693147.
        // I = 0.4 ln(0.4/0.2) + 0.1 ln(0.1/0.2) + 0.3 ln(0.3/0.2) + 0.2 ln(0.2/0.1)
        //   = 0.277259 − 0.069315 + 0.121640 + 0.138629 = 0.468213.
        // NMI = I / ((H(U) + H(V)) / 2) = 0.468213 / 0.874034 = 0.535692 (Python: 0.5356923154).
        let mut predicted = Vec::new();
        let mut truth = Vec::new();
        for (p, t, n) in [(0, 0, 4), (1, 0, 1), (1, 1, 3), (2, 1, 2)] {
            predicted.extend(std::iter::repeat_n(p, n));
            truth.extend(std::iter::repeat_n(t, n));
        }
        let s = score_clustering(&predicted, &truth, 2).unwrap();
        assert_abs_diff_eq!(s.accuracy, 0.7, epsilon = 1e-12);
        assert_eq!(s.matching.cluster_to_class, vec![Some(0), Some(1), None]);
        assert_abs_diff_eq!(s.nmi, 0.535692, epsilon = 1e-6);
    }

    #[test]
    fn classes_without_clips_still_take_part_in_the_matching() {
        // Clusters 0, 1, 3 hold classes 1, 0, 2; cluster 2 and class 3 have no clip.
        let s = score_clustering(&[0, 1, 3, 3], &[1, 0, 2, 2], 4).unwrap();
        assert_eq!(s.accuracy, 1.0);
        assert_eq!(
            s.matching.cluster_to_class,
            vec![Some(1), Some(0), Some(3), Some(2)]
        );
    }

    #[test]
    fn hungarian_beats_greedy_matching() {
        // Greedy (largest count first) would take (0,0)=5 then (1,1)=0: total 5.
        // Optimal: (0,1)=4 + (1,0)=4 = 8.
        let counts = vec![vec![5, 4], vec![4, 0]];
        assert_eq!(hungarian_max(&counts), vec![Some(1), Some(0)]);
    }

    /// The largest total of a matching of rows to distinct columns (a row may stay unmatched),
    /// by trying every matching.
    fn brute_force_max(counts: &[Vec<u64>], row: usize, used: &mut Vec<bool>) -> u64 {
        let Some(values) = counts.get(row) else {
            return 0;
        };
        let mut best = brute_force_max(counts, row + 1, used);
        for (c, &count) in values.iter().enumerate() {
            if !used[c] {
                used[c] = true;
                best = best.max(count + brute_force_max(counts, row + 1, used));
                used[c] = false;
            }
        }
        best
    }

    #[test]
    fn hungarian_matches_brute_force_on_random_matrices() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for trial in 0..600 {
            let (rows, cols) = (rng.random_range(1..=6), rng.random_range(1..=6));
            // Small values make ties common; large ones make them rare.
            let top = if trial % 2 == 0 { 4 } else { 1000 };
            let counts: Vec<Vec<u64>> = (0..rows)
                .map(|_| (0..cols).map(|_| rng.random_range(0..=top)).collect())
                .collect();
            let matching = hungarian_max(&counts);
            assert_eq!(matching.len(), rows);
            let mut seen = vec![false; cols];
            let mut total = 0;
            for (r, c) in matching.iter().enumerate() {
                if let Some(c) = *c {
                    assert!(!seen[c], "column {c} matched twice in {counts:?}");
                    seen[c] = true;
                    total += counts[r][c];
                }
            }
            let best = brute_force_max(&counts, 0, &mut vec![false; cols]);
            assert_eq!(total, best, "{counts:?} -> {matching:?}");
        }
    }

    #[test]
    fn hungarian_with_fewer_clusters_than_classes() {
        let counts = vec![vec![1, 7, 2]];
        assert_eq!(hungarian_max(&counts), vec![Some(1)]);
    }

    #[test]
    fn single_group_labelings_follow_scikit_learn() {
        assert_eq!(nmi(&[0, 0, 0], &[1, 1, 1]).unwrap(), 1.0);
        // Independent labelings: I = 0.
        assert_eq!(nmi(&[0, 0, 1, 1], &[0, 1, 0, 1]).unwrap(), 0.0);
    }

    #[test]
    fn iou_of_a_known_mask_pair() {
        // Cluster 1 stands for class 0, cluster 0 for class 1.
        let matching = Matching {
            cluster_to_class: vec![Some(1), Some(0)],
            num_classes: 2,
        };
        // Predicted (clusters) and truth (classes); pixel 5 is unseen in the prediction,
        // pixel 6 unknown in the truth: both ignored.
        let predicted = [1, 1, 1, 0, 0, 255, 0];
        let truth = [0, 0, 1, 1, 0, 0, 255];
        let mut acc = SegmentationAccumulator::new(matching);
        acc.add(&predicted, &truth).unwrap();
        let s = acc.finish();
        // Mapped prediction [0, 0, 0, 1, 1]; truth [0, 0, 1, 1, 0].
        // Class 0: TP 2, FP 1, FN 1 → 2/4. Class 1: TP 1, FP 1, FN 1 → 1/3.
        assert_eq!(s.pixels, 5);
        assert_abs_diff_eq!(s.pixel_accuracy, 0.6, epsilon = 1e-12);
        assert_abs_diff_eq!(s.per_class_iou[0].unwrap(), 0.5, epsilon = 1e-12);
        assert_abs_diff_eq!(s.per_class_iou[1].unwrap(), 1.0 / 3.0, epsilon = 1e-12);
        assert_abs_diff_eq!(s.miou, (0.5 + 1.0 / 3.0) / 2.0, epsilon = 1e-12);
        // Rows: truth; columns: predicted class, then unmatched.
        assert_eq!(s.confusion, vec![vec![2, 1, 0], vec![1, 1, 0]]);
        assert_eq!(
            s.confusion_row_shares(0).unwrap(),
            vec![2.0 / 3.0, 1.0 / 3.0, 0.0]
        );
    }

    #[test]
    fn unmatched_clusters_count_only_against_the_true_class() {
        let matching = Matching {
            cluster_to_class: vec![Some(0), None],
            num_classes: 2,
        };
        let mut acc = SegmentationAccumulator::new(matching);
        acc.add(&[0, 1], &[0, 1]).unwrap();
        let s = acc.finish();
        assert_eq!(s.per_class_iou, vec![Some(1.0), Some(0.0)]);
        assert_eq!(s.confusion, vec![vec![1, 0, 0], vec![0, 0, 1]]);
        assert!(acc.add(&[0], &[0, 1]).is_err());
    }

    #[test]
    fn weak_label_recall_counts_labelled_pixels_only() {
        let matching = Matching {
            cluster_to_class: vec![Some(2), Some(0)],
            num_classes: 3,
        };
        let mut w = WeakLabelScores::default();
        // Labelled pixels 0..4 (255 elsewhere); pixel 3 has unknown truth.
        w.add(&[0, 1, 0, 1, 255, 255], &[2, 0, 1, 255, 0, 1], &matching)
            .unwrap();
        assert_eq!(w.labelled_pixels, 3);
        assert_abs_diff_eq!(w.recall, 2.0 / 3.0, epsilon = 1e-12);
    }

    fn raster(resolution: f64, width: usize, height: usize, cells: Vec<u8>) -> ClassGrid {
        let georef = GridGeoref {
            resolution,
            origin: [0.0, 0.0],
            width,
            height,
        };
        ClassGrid::new(georef, cells).unwrap()
    }

    #[test]
    fn map_accuracy_resamples_by_cell_centres() {
        // Truth: 2 x 2 cells of 1 m, classes [[0, 1], [1, 0]] (row 0 at the top).
        let truth = raster(1.0, 2, 2, vec![0, 1, 1, 0]);
        // Prediction: 4 x 4 cells of 0.5 m, cluster 1 = class 0, cluster 0 = class 1.
        #[rustfmt::skip]
        let predicted = raster(0.5, 4, 4, vec![
            1,   1,   0, 0,
            1,   0,   0, 255,
            0,   0,   1, 1,
            255, 255, 1, 1,
        ]);
        let matching = Matching {
            cluster_to_class: vec![Some(1), Some(0)],
            num_classes: 2,
        };
        let s = score_map(&predicted, &truth, &matching);
        // 13 known cells; wrong: (1,1) in the top-left truth cell (class 0, predicted 1) and
        // none elsewhere: the top-right is all class 1, the bottom-left known cells class 1,
        // the bottom-right all class 0.
        assert_eq!(s.compared_cells, 13);
        assert_abs_diff_eq!(s.accuracy, 12.0 / 13.0, epsilon = 1e-12);
        assert_abs_diff_eq!(s.coverage, 13.0 * 0.25 / 4.0, epsilon = 1e-12);
    }

    #[test]
    fn route_ratio_against_the_ground_truth_optimum() {
        // Row 0 grass (class 1, cost 10), row 1 asphalt (class 0, cost 1); 1 m cells.
        let truth = raster(1.0, 4, 2, vec![1, 1, 1, 1, 0, 0, 0, 0]);
        let mut costs = CostTable::default();
        costs.set(1, Some(10.0)).unwrap();
        // Straight through the grass from the centre of (0,0) to (0,3): 3 moves at 10 = 30.
        let path = [[0.5, 1.5], [1.5, 1.5], [2.5, 1.5], [3.5, 1.5]];
        let s = score_route(&path, &truth, &costs).unwrap();
        assert_abs_diff_eq!(s.route_cost.unwrap(), 30.0, epsilon = 1e-12);
        // Optimum: down (5.5), 3 along the asphalt (3), up (5.5) = 14.
        assert_abs_diff_eq!(s.optimal_cost, 14.0, epsilon = 1e-12);
        assert_abs_diff_eq!(s.ratio.unwrap(), 30.0 / 14.0, epsilon = 1e-12);
        assert_abs_diff_eq!(s.optimal_length_m, 5.0, epsilon = 1e-12);
        // Through a grass cell made impassable: not traversable, no ratio.
        costs.set(1, None).unwrap();
        let detour = [[0.5, 0.5], [1.5, 1.5], [2.5, 0.5]];
        let s = score_route(&detour, &truth, &costs).unwrap();
        assert_eq!((s.route_cost, s.ratio, s.traversable), (None, None, false));
        assert_abs_diff_eq!(s.optimal_cost, 2.0, epsilon = 1e-12);
    }
}

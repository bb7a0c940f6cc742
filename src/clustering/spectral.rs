//! Self-tuning spectral clustering (Zelnik-Manor and Perona, NIPS 2004, over the embedding of
//! Ng, Jordan and Weiss, NIPS 2001), at several scales and their consensus (evidence
//! accumulation, Fred and Jain, TPAMI 2005). At one scale the affinity of clips i and j is
//! exp(−d²ᵢⱼ / (σᵢσⱼ)), σᵢ the distance from i to its s-th nearest clip, so a terrain whose
//! clips spread wide (grass and gravel, whose sound moves with speed) and a tight one are both
//! one cluster; k-means on the K leading eigenvectors of D^−½ W D^−½, rows scaled to unit
//! length, labels the clips. k-means on the embedding itself prefers to cut a wide terrain in
//! two and merge two tight ones. Each scale s fails on some drives (a terrain with two modes at
//! small s, two terrains touching at large s), so every scale of `scale_neighbours` labels
//! the clips and the share of scales that put i and j together is the affinity clustered
//! last, the same way (docs/results/clustering-campuses.md).
//!
//! At most `max_points` clips (a seeded sample) are clustered so; every other clip, and any
//! clip seen later, takes the vote of its `vote_neighbours` nearest clustered clips.

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::kmeans::{check_restarts, check_rows, fit_kmeans, ClusteringError, KMeansParams};
use super::terrains::Assignment;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpectralParams {
    /// Number of clusters.
    pub k: usize,
    /// The scales: σᵢ is the distance to the s-th nearest neighbour, for each s (the paper
    /// has one, 7). One scale is plain self-tuning spectral clustering.
    pub scale_neighbours: Vec<usize>,
    /// Clips clustered spectrally at most (the affinity is dense: memory and time grow with
    /// its square); the others are voted.
    pub max_points: usize,
    /// Clustered clips that vote on a clip outside the sample.
    pub vote_neighbours: usize,
    /// k-means restarts on the spectral coordinates.
    pub n_runs: usize,
    /// Seeds the sample and the k-means.
    pub seed: u64,
}

impl Default for SpectralParams {
    fn default() -> Self {
        Self {
            k: 2,
            scale_neighbours: vec![5, 7, 10, 15, 20, 30],
            max_points: 3000,
            vote_neighbours: 7,
            n_runs: 20,
            seed: 0,
        }
    }
}

impl SpectralParams {
    pub fn with_k(k: usize) -> Self {
        Self {
            k,
            ..Self::default()
        }
    }

    pub fn check(&self) -> Result<&Self, ClusteringError> {
        check_restarts(self.k, self.n_runs, 1, 1.0)?;
        let invalid = |field, reason| Err(ClusteringError::InvalidParam { field, reason });
        if self.scale_neighbours.is_empty() || self.scale_neighbours.contains(&0) {
            return invalid(
                "scale_neighbours",
                "must list at least one scale, each at least 1",
            );
        }
        if self.vote_neighbours == 0 {
            return invalid("vote_neighbours", "must be at least 1");
        }
        if self.max_points <= self.largest_scale() || self.max_points < self.k {
            return invalid("max_points", "must exceed every scale and be at least k");
        }
        Ok(self)
    }

    fn largest_scale(&self) -> usize {
        self.scale_neighbours.iter().copied().max().unwrap_or(0)
    }
}

/// The clustered clips and their labels: what votes on any other clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpectralModel {
    pub k: usize,
    pub vote_neighbours: usize,
    pub members: Vec<Vec<f32>>,
    pub labels: Vec<usize>,
}

/// The result of [`fit_spectral`].
#[derive(Debug, Clone, PartialEq)]
pub struct SpectralFit {
    pub assignments: Vec<usize>,
    pub model: SpectralModel,
    /// λ_K − λ_{K+1} of the last affinity clustered (the consensus with several scales), as
    /// D^−½ W D^−½: how clearly it has K groups.
    pub eigengap: f64,
}

pub fn fit_spectral(
    embeddings: &[Vec<f32>],
    params: &SpectralParams,
) -> Result<SpectralFit, ClusteringError> {
    params.check()?;
    let dim = check_rows(embeddings)?;
    let n = embeddings.len();
    if n < params.k.max(2) {
        return Err(ClusteringError::TooFewSamples {
            samples: n,
            k: params.k.max(2),
        });
    }
    let members: Vec<Vec<f32>> = if n > params.max_points {
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        let mut picked = sample(&mut rng, n, params.max_points).into_vec();
        picked.sort_unstable();
        picked.into_iter().map(|i| embeddings[i].clone()).collect()
    } else {
        embeddings.to_vec()
    };
    let scales = usable_scales(&params.scale_neighbours, members.len());
    let (labels, eigengap) = consensus_labels(&members, dim, &scales, params)?;
    let model = SpectralModel {
        k: params.k,
        vote_neighbours: params.vote_neighbours,
        members,
        labels,
    };
    let assignments = if n > params.max_points {
        model
            .assign_with_confidence(embeddings)?
            .into_iter()
            .map(|a| a.cluster)
            .collect()
    } else {
        model.labels.clone()
    };
    Ok(SpectralFit {
        assignments,
        model,
        eigengap,
    })
}

/// The scales, each at most the m − 1 other clips there are to measure it by, once each: a
/// recording with few clips is clustered at the scales it has.
fn usable_scales(scales: &[usize], m: usize) -> Vec<usize> {
    let mut usable: Vec<usize> = scales.iter().map(|&s| s.min(m - 1)).collect();
    usable.sort_unstable();
    usable.dedup();
    usable
}

/// The labels of the members by every scale, then by their consensus (one scale: its own
/// labels), and the eigengap of the last affinity clustered. In f64 on the CPU (LAPACK's syevd
/// through libtorch).
fn consensus_labels(
    members: &[Vec<f32>],
    dim: usize,
    scales: &[usize],
    params: &SpectralParams,
) -> Result<(Vec<usize>, f64), ClusteringError> {
    let m = members.len() as i64;
    let flat: Vec<f32> = members.iter().flatten().copied().collect();
    let x = Tensor::from_slice(&flat)
        .view([m, dim as i64])
        .to_kind(Kind::Double);
    let sq = x.square().sum_dim_intlist(1, false, Kind::Double);
    let d2 = (sq.unsqueeze(1) + sq.unsqueeze(0) - x.matmul(&x.tr()) * 2.0).clamp_min(0.0);
    // Column 0 of each sorted row is the clip itself.
    let (sorted, _) = d2.sort(1, false);
    let mut by_scale = Vec::with_capacity(scales.len());
    let mut gap = 0.0;
    for &s in scales {
        let sigma = sorted.select(1, s as i64).sqrt().clamp_min(1e-12);
        let mut w = (-(&d2) / sigma.unsqueeze(1).matmul(&sigma.unsqueeze(0))).exp();
        let _ = w.fill_diagonal_(0.0, false);
        let (labels, g) = cluster_affinity(&w, params)?;
        by_scale.push(labels);
        gap = g;
    }
    if by_scale.len() == 1 {
        return Ok((by_scale.remove(0), gap));
    }
    cluster_affinity(&co_association(&by_scale, params.k), params)
}

/// The share of labellings that put clips i and j in one cluster, as an m × m tensor.
fn co_association(labellings: &[Vec<usize>], k: usize) -> Tensor {
    let m = labellings[0].len();
    let width = k * labellings.len();
    let mut one_hot = vec![0.0f64; m * width];
    for (l, labels) in labellings.iter().enumerate() {
        for (i, &c) in labels.iter().enumerate() {
            one_hot[i * width + l * k + c] = 1.0;
        }
    }
    let h = Tensor::from_slice(&one_hot).view([m as i64, width as i64]);
    h.matmul(&h.tr()) / labellings.len() as f64
}

/// k-means on the rows of the K leading eigenvectors of D^−½ W D^−½, each scaled to unit
/// length; and the eigengap after the K-th eigenvalue.
fn cluster_affinity(
    w: &Tensor,
    params: &SpectralParams,
) -> Result<(Vec<usize>, f64), ClusteringError> {
    let m = w.size()[0];
    let inv_sqrt_deg = w
        .sum_dim_intlist(1, false, Kind::Double)
        .clamp_min(1e-300)
        .rsqrt();
    let normalised = inv_sqrt_deg.unsqueeze(1) * w * inv_sqrt_deg.unsqueeze(0);
    let (values, vectors) = normalised.linalg_eigh("L");
    let k = params.k as i64;
    // Ascending eigenvalues: the K leading are the last K.
    let leading = vectors.narrow(1, m - k, k);
    let unit = &leading / leading.norm_scalaropt_dim(2.0, [1], true).clamp_min(1e-12);
    let eigengap = if m > k {
        values.double_value(&[m - k]) - values.double_value(&[m - k - 1])
    } else {
        0.0
    };
    let unit = unit.to_kind(Kind::Float).contiguous();
    let rows: Vec<f32> = Vec::try_from(unit.flatten(0, -1))
        .map_err(|e: tch::TchError| ClusteringError::Fit(e.to_string()))?;
    let coordinates: Vec<Vec<f32>> = rows.chunks(params.k).map(<[f32]>::to_vec).collect();
    let labels = fit_kmeans(
        &coordinates,
        &KMeansParams {
            k: params.k,
            n_runs: params.n_runs,
            seed: params.seed,
            ..KMeansParams::default()
        },
    )?
    .assignments;
    Ok((labels, eigengap))
}

impl SpectralModel {
    /// The mean of each cluster's clustered clips (zeros for an empty cluster).
    pub fn centroids(&self) -> Vec<Vec<f32>> {
        let dim = self.members.first().map_or(0, Vec::len);
        let mut sums = vec![vec![0.0f64; dim]; self.k];
        let mut counts = vec![0usize; self.k];
        for (m, &label) in self.members.iter().zip(&self.labels) {
            counts[label] += 1;
            for (s, &v) in sums[label].iter_mut().zip(m) {
                *s += f64::from(v);
            }
        }
        sums.into_iter()
            .zip(counts)
            .map(|(s, c)| s.iter().map(|v| (v / c.max(1) as f64) as f32).collect())
            .collect()
    }

    /// Each embedding's cluster by the vote of its nearest members, and the winning share of
    /// that vote as its confidence. A member itself (distance 0) keeps its own label.
    pub fn assign_with_confidence(
        &self,
        embeddings: &[Vec<f32>],
    ) -> Result<Vec<Assignment>, ClusteringError> {
        let dim = self.members.first().ok_or(ClusteringError::Empty)?.len();
        embeddings
            .iter()
            .enumerate()
            .map(|(row, e)| {
                if e.len() != dim {
                    return Err(ClusteringError::RaggedEmbedding {
                        row,
                        expected: dim,
                        found: e.len(),
                    });
                }
                Ok(self.vote(e))
            })
            .collect()
    }

    fn vote(&self, e: &[f32]) -> Assignment {
        let mut near: Vec<(f32, usize)> = self
            .members
            .iter()
            .zip(&self.labels)
            .map(|(m, &label)| {
                let d: f32 = m.iter().zip(e).map(|(a, b)| (a - b) * (a - b)).sum();
                (d, label)
            })
            .collect();
        let v = self.vote_neighbours.min(near.len());
        near.select_nth_unstable_by(v - 1, |a, b| a.0.total_cmp(&b.0));
        near.truncate(v);
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut votes = vec![0usize; self.k];
        for &(_, label) in &near {
            votes[label] += 1;
        }
        let exact = near[0].0 == 0.0;
        let cluster = if exact {
            near[0].1
        } else {
            // The most votes; a tie goes to the label of the nearest among the tied.
            let most = votes.iter().copied().max().unwrap_or(0);
            near.iter()
                .find(|(_, label)| votes[*label] == most)
                .map_or(0, |&(_, label)| label)
        };
        Assignment {
            cluster,
            confidence: votes[cluster] as f32 / v as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// A tight blob and a wide one beside it, close enough that k-means cuts the wide one.
    fn tight_and_wide(seed: u64) -> (Vec<Vec<f32>>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut rows = Vec::new();
        let mut truth = Vec::new();
        for (label, centre, spread, count) in [(0, [0.0, 0.0], 0.05, 60), (1, [1.2, 0.0], 1.0, 60)]
        {
            for _ in 0..count {
                let a = rng.random_range(0.0..std::f32::consts::TAU);
                let r = spread * rng.random::<f32>().sqrt();
                rows.push(vec![centre[0] + r * a.cos(), centre[1] + r * a.sin()]);
                truth.push(label);
            }
        }
        (rows, truth)
    }

    fn agreement(a: &[usize], truth: &[usize]) -> f64 {
        // Two clusters: the better of the two matchings.
        let same = a.iter().zip(truth).filter(|(x, y)| x == y).count();
        same.max(a.len() - same) as f64 / a.len() as f64
    }

    #[test]
    fn a_tight_and_a_wide_terrain_are_two_clusters() {
        let (rows, truth) = tight_and_wide(3);
        let kmeans = fit_kmeans(
            &rows,
            &KMeansParams {
                n_runs: 20,
                ..KMeansParams::with_k(2)
            },
        )
        .unwrap();
        let fit = fit_spectral(&rows, &SpectralParams::with_k(2)).unwrap();
        let (by_kmeans, by_spectral) = (
            agreement(&kmeans.assignments, &truth),
            agreement(&fit.assignments, &truth),
        );
        assert!(
            by_kmeans < 0.95 && by_spectral > 0.97,
            "{by_kmeans} {by_spectral}"
        );
        assert!(fit.eigengap > 0.0);
        // Members keep their labels when assigned again, with the vote as the confidence.
        let again = fit.model.assign_with_confidence(&rows).unwrap();
        assert!(again
            .iter()
            .zip(&fit.assignments)
            .all(|(a, &c)| a.cluster == c));
        assert!(again.iter().all(|a| (0.0..=1.0).contains(&a.confidence)));
    }

    #[test]
    fn clips_outside_the_sample_are_voted_by_their_neighbours() {
        let (rows, truth) = tight_and_wide(5);
        let params = SpectralParams {
            max_points: 40,
            ..SpectralParams::with_k(2)
        };
        let fit = fit_spectral(&rows, &params).unwrap();
        assert_eq!(fit.model.members.len(), 40);
        assert_eq!(fit.assignments.len(), rows.len());
        assert!(agreement(&fit.assignments, &truth) > 0.9, "{fit:?}");
    }

    #[test]
    fn a_recording_with_fewer_clips_than_the_largest_scale_is_clustered() {
        let rows: Vec<Vec<f32>> = (0..12)
            .map(|i| vec![if i < 6 { 0.0 } else { 5.0 }, i as f32 * 0.01])
            .collect();
        let fit = fit_spectral(&rows, &SpectralParams::with_k(2)).unwrap();
        let truth: Vec<usize> = (0..12).map(|i| usize::from(i >= 6)).collect();
        assert_eq!(agreement(&fit.assignments, &truth), 1.0);
    }

    #[test]
    fn bad_input_is_named() {
        let p = SpectralParams::with_k(3);
        assert!(matches!(
            fit_spectral(&vec![vec![0.0, 1.0]; 2], &p),
            Err(ClusteringError::TooFewSamples { samples: 2, k: 3 })
        ));
        let mut rows = vec![vec![0.0f32, 1.0]; 20];
        rows[3] = vec![0.0];
        assert!(matches!(
            fit_spectral(&rows, &p),
            Err(ClusteringError::RaggedEmbedding { row: 3, .. })
        ));
        let bad = SpectralParams {
            scale_neighbours: vec![7, 0],
            ..p
        };
        assert!(matches!(
            fit_spectral(&rows, &bad),
            Err(ClusteringError::InvalidParam {
                field: "scale_neighbours",
                ..
            })
        ));
    }
}

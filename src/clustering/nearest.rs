//! Exact nearest neighbours in embedding space, by brute force.
//!
//! Triplet forming asks, for each anchor clip, for its nearest (or farthest) clips among a few
//! thousand 1280-d patch embeddings: a scan is exact and fast enough. Squared distances come
//! from precomputed squared norms, `|q − x|² = |q|² + |x|² − 2 q·x`, so each comparison is one
//! dot product; queries run in parallel with rayon.

use rayon::prelude::*;

use super::ClusteringError;

/// A point of the index and its squared Euclidean distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub sq_dist: f32,
}

/// Embeddings stored row-major with their squared norms.
#[derive(Debug, Clone)]
pub struct NeighbourIndex {
    dim: usize,
    data: Vec<f32>,
    sq_norms: Vec<f32>,
}

impl NeighbourIndex {
    /// Builds the index; all embeddings must have the same, non-zero dimension and be finite.
    pub fn new(embeddings: &[Vec<f32>]) -> Result<Self, ClusteringError> {
        let dim = embeddings.first().ok_or(ClusteringError::Empty)?.len();
        if dim == 0 {
            return Err(ClusteringError::ZeroDimensions);
        }
        let mut data = Vec::with_capacity(embeddings.len() * dim);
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
            data.extend_from_slice(e);
        }
        let sq_norms = data.chunks_exact(dim).map(|r| dot(r, r)).collect();
        Ok(Self {
            dim,
            data,
            sq_norms,
        })
    }

    pub fn len(&self) -> usize {
        self.sq_norms.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sq_norms.is_empty()
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// Squared distance between points `i` and `j` of the index (clamped at 0 against
    /// rounding).
    pub fn sq_dist(&self, i: usize, j: usize) -> f32 {
        (self.sq_norms[i] + self.sq_norms[j] - 2.0 * dot(self.row(i), self.row(j))).max(0.0)
    }

    /// Squared distances from point `i` to every point of the index (itself included, ≈ 0).
    pub fn sq_dists_from(&self, i: usize) -> Vec<f32> {
        let q = self.row(i);
        let qn = self.sq_norms[i];
        self.data
            .chunks_exact(self.dim)
            .zip(&self.sq_norms)
            .map(|(x, &xn)| (qn + xn - 2.0 * dot(q, x)).max(0.0))
            .collect()
    }

    /// The nearest point to point `i` among those `keep` accepts (`i` itself is never
    /// returned); ties go to the lower index. `None` if `keep` accepts no other point.
    pub fn nearest_where(&self, i: usize, keep: impl Fn(usize) -> bool) -> Option<Neighbour> {
        let mut best: Option<Neighbour> = None;
        for (j, d) in self.sq_dists_from(i).into_iter().enumerate() {
            if j == i || !keep(j) {
                continue;
            }
            if best.is_none_or(|b| d < b.sq_dist) {
                best = Some(Neighbour {
                    index: j,
                    sq_dist: d,
                });
            }
        }
        best
    }

    /// The nearest other point of each of `queries`, in parallel.
    pub fn nearest_of(&self, queries: &[usize]) -> Vec<Option<Neighbour>> {
        queries
            .par_iter()
            .map(|&i| self.nearest_where(i, |_| true))
            .collect()
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent accumulators let the compiler vectorise the sum.
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_points(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect()
    }

    fn naive_sq_dist(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
    }

    #[test]
    fn matches_a_naive_scan() {
        let points = random_points(60, 37, 5);
        let index = NeighbourIndex::new(&points).unwrap();
        assert_eq!((index.len(), index.dim()), (60, 37));
        let queries: Vec<usize> = (0..60).collect();
        for (i, found) in index.nearest_of(&queries).into_iter().enumerate() {
            let found = found.unwrap();
            let (best, best_d) = (0..60)
                .filter(|&j| j != i)
                .map(|j| (j, naive_sq_dist(&points[i], &points[j])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert_eq!(found.index, best);
            assert!((found.sq_dist - best_d).abs() < 1e-4);
            assert!((index.sq_dist(i, best) - best_d).abs() < 1e-4);
        }
    }

    #[test]
    fn filter_and_degenerate_cases() {
        let points = vec![vec![0.0, 0.0], vec![1.0, 0.0], vec![3.0, 0.0]];
        let index = NeighbourIndex::new(&points).unwrap();
        assert_eq!(index.nearest_where(0, |j| j != 1).unwrap().index, 2);
        assert_eq!(index.nearest_where(0, |_| false), None);
        assert_eq!(index.sq_dists_from(2), vec![9.0, 4.0, 0.0]);
        assert!(matches!(
            NeighbourIndex::new(&[vec![1.0], vec![1.0, 2.0]]),
            Err(ClusteringError::RaggedEmbedding { row: 1, .. })
        ));
        assert!(matches!(
            NeighbourIndex::new(&[]),
            Err(ClusteringError::Empty)
        ));
    }
}

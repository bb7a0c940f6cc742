//! Exact nearest neighbours in embedding space, by brute force.
//!
//! Triplet forming asks, for each anchor clip, for its nearest (or farthest) clips among a few
//! thousand 1280-d patch embeddings: a scan is exact and fast enough. Squared distances come
//! from precomputed squared norms, `|q − x|² = |q|² + |x|² − 2 q·x`, so each comparison is one
//! dot product, and blocks of queries become one matrix product (ndarray's cache-blocked
//! kernel) run in parallel with rayon.

use ndarray::{Array2, Axis};
use rayon::prelude::*;

use super::ClusteringError;

/// A point of the index and its squared Euclidean distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub sq_dist: f32,
}

/// Embeddings as an `n × d` array with their squared norms.
#[derive(Debug, Clone)]
pub struct NeighbourIndex {
    data: Array2<f32>,
    sq_norms: Vec<f32>,
}

/// Queries per distance block: one `QUERY_BLOCK × n` matrix product (a few MB for thousands of
/// points), enough to keep the product in the fast, cache-blocked kernel.
const QUERY_BLOCK: usize = 128;

impl NeighbourIndex {
    /// Builds the index; all embeddings must have the same, non-zero dimension and be finite.
    pub fn new(embeddings: &[Vec<f32>]) -> Result<Self, ClusteringError> {
        let dim = super::kmeans::check_rows(embeddings)?;
        let mut flat = Vec::with_capacity(embeddings.len() * dim);
        for e in embeddings {
            flat.extend_from_slice(e);
        }
        let data = Array2::from_shape_vec((embeddings.len(), dim), flat)
            .map_err(|e| ClusteringError::Fit(e.to_string()))?;
        let sq_norms = data.rows().into_iter().map(|r| r.dot(&r)).collect();
        Ok(Self { data, sq_norms })
    }

    pub fn len(&self) -> usize {
        self.sq_norms.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sq_norms.is_empty()
    }

    pub fn dim(&self) -> usize {
        self.data.ncols()
    }

    /// Squared distance between points `i` and `j` of the index (clamped at 0 against
    /// rounding).
    pub fn sq_dist(&self, i: usize, j: usize) -> f32 {
        let dot = self.data.row(i).dot(&self.data.row(j));
        (self.sq_norms[i] + self.sq_norms[j] - 2.0 * dot).max(0.0)
    }

    /// Squared distances from point `i` to every point of the index (itself included, ≈ 0).
    pub fn sq_dists_from(&self, i: usize) -> Vec<f32> {
        self.sq_dists_block(&[i]).into_raw_vec_and_offset().0
    }

    /// Squared distances from each of `queries` (rows) to every point (columns), by one
    /// matrix product.
    fn sq_dists_block(&self, queries: &[usize]) -> Array2<f32> {
        let q = self.data.select(Axis(0), queries);
        let mut dists = q.dot(&self.data.t());
        for (mut row, &i) in dists.rows_mut().into_iter().zip(queries) {
            let qn = self.sq_norms[i];
            for (d, &xn) in row.iter_mut().zip(&self.sq_norms) {
                *d = (qn + xn - 2.0 * *d).max(0.0);
            }
        }
        dists
    }

    /// `f(query, distances from it to every point)` for each of `queries`, in order; blocks of
    /// queries run in parallel.
    pub fn map_queries<T, F>(&self, queries: &[usize], f: F) -> Vec<T>
    where
        T: Send,
        F: Fn(usize, &[f32]) -> T + Sync,
    {
        queries
            .par_chunks(QUERY_BLOCK)
            .flat_map_iter(|block| {
                let dists = self.sq_dists_block(block);
                block
                    .iter()
                    .zip(dists.rows())
                    .map(|(&i, row)| match row.as_slice() {
                        Some(dists) => f(i, dists),
                        // A fresh product is row-major, so this copy is only a fallback.
                        None => f(i, &row.to_vec()),
                    })
                    .collect::<Vec<T>>()
            })
            .collect()
    }

    /// The nearest point to point `i` among those `keep` accepts (`i` itself is never
    /// returned); ties go to the lower index. `None` if `keep` accepts no other point.
    pub fn nearest_where(&self, i: usize, keep: impl Fn(usize) -> bool) -> Option<Neighbour> {
        nearest_in_row(i, &self.sq_dists_from(i), keep)
    }

    /// The nearest other point of each of `queries`.
    pub fn nearest_of(&self, queries: &[usize]) -> Vec<Option<Neighbour>> {
        self.map_queries(queries, |i, dists| nearest_in_row(i, dists, |_| true))
    }
}

/// The nearest point other than `i` in a row of distances from `i`, among those `keep`
/// accepts; ties go to the lower index.
pub fn nearest_in_row(i: usize, dists: &[f32], keep: impl Fn(usize) -> bool) -> Option<Neighbour> {
    let mut best: Option<Neighbour> = None;
    for (j, &d) in dists.iter().enumerate() {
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

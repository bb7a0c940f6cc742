//! Principal component analysis of embeddings (the eigenvectors of their covariance, from
//! `nalgebra`'s symmetric eigendecomposition), kept so that new embeddings project alike.

use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

use super::ClusteringError;

/// A fitted projection onto the leading principal components.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pca {
    /// Mean of the fitted embeddings.
    pub mean: Vec<f64>,
    /// Unit principal axes, largest variance first; each of the embeddings' dimension.
    pub axes: Vec<Vec<f64>>,
}

impl Pca {
    /// Fits the `components` leading axes (at most the embeddings' dimension).
    pub fn fit(rows: &[Vec<f32>], components: usize) -> Result<Self, ClusteringError> {
        let dim = super::kmeans::check_rows(rows)?;
        let n = rows.len() as f64;
        let mut mean = vec![0.0f64; dim];
        for r in rows {
            for (m, &v) in mean.iter_mut().zip(r) {
                *m += f64::from(v) / n;
            }
        }
        let centred = DMatrix::from_fn(rows.len(), dim, |i, j| f64::from(rows[i][j]) - mean[j]);
        let covariance = centred.transpose() * &centred / n.max(1.0);
        let eigen = SymmetricEigen::new(covariance);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
        let axes = order
            .iter()
            .take(components.min(dim))
            .map(|&c| {
                let axis: Vec<f64> = eigen.eigenvectors.column(c).iter().copied().collect();
                // A sign convention, so that the same data always gives the same axes.
                let flip = axis
                    .iter()
                    .max_by(|a, b| a.abs().total_cmp(&b.abs()))
                    .is_some_and(|v| *v < 0.0);
                axis.into_iter()
                    .map(|v| if flip { -v } else { v })
                    .collect()
            })
            .collect();
        Ok(Self { mean, axes })
    }

    /// Number of components kept.
    pub fn components(&self) -> usize {
        self.axes.len()
    }

    /// Coordinates of `x` on the axes.
    pub fn project(&self, x: &[f32]) -> Result<Vec<f64>, ClusteringError> {
        if x.len() != self.mean.len() {
            return Err(ClusteringError::RaggedEmbedding {
                row: 0,
                expected: self.mean.len(),
                found: x.len(),
            });
        }
        Ok(self
            .axes
            .iter()
            .map(|axis| {
                axis.iter()
                    .zip(x.iter().zip(&self.mean))
                    .map(|(a, (&v, m))| a * (f64::from(v) - m))
                    .sum()
            })
            .collect())
    }

    /// The embedding-space point with coordinates `coords`.
    pub fn reconstruct(&self, coords: &[f64]) -> Vec<f32> {
        let mut out = self.mean.clone();
        for (axis, &c) in self.axes.iter().zip(coords) {
            for (o, a) in out.iter_mut().zip(axis) {
                *o += c * a;
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_axis_of_largest_variance_and_round_trips() {
        // Points along (1, 1, 0) with a little spread along (1, -1, 0).
        let rows: Vec<Vec<f32>> = (0..50)
            .map(|i| {
                let t = i as f32 - 25.0;
                let s = if i % 2 == 0 { 0.1 } else { -0.1 };
                vec![t + s + 3.0, t - s, 1.0]
            })
            .collect();
        let pca = Pca::fit(&rows, 2).unwrap();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        // The ±0.1 alternation tilts the axis by a few 1e-4.
        for (got, want) in pca.axes[0].iter().zip([h, h, 0.0]) {
            assert!((got - want).abs() < 1e-3, "{:?}", pca.axes[0]);
        }
        // Two components span the data: projecting and reconstructing gives it back.
        for r in &rows {
            let back = pca.reconstruct(&pca.project(r).unwrap());
            for (a, b) in back.iter().zip(r) {
                assert!((a - b).abs() < 1e-4, "{back:?} vs {r:?}");
            }
        }
        assert_eq!(Pca::fit(&rows, 10).unwrap().components(), 3);
        assert!(matches!(
            Pca::fit(&[vec![1.0, 2.0], vec![1.0]], 1),
            Err(ClusteringError::RaggedEmbedding { row: 1, .. })
        ));
    }
}

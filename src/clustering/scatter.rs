//! Pictures and lookups over a clustering's embeddings: nearest-centroid assignment of new
//! clips (recordings outside the clustered dataset), and a 2-D PCA scatter of the embeddings
//! colored by cluster, so people can see how well the terrain classes separate.

use image::{Rgb, RgbImage};

use super::pca::Pca;

/// Index of the centroid nearest to `x` (squared Euclidean); `None` without centroids.
pub fn nearest_centroid(centroids: &[Vec<f32>], x: &[f32]) -> Option<usize> {
    centroids
        .iter()
        .map(|c| c.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum::<f32>())
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// Projects the rows onto their first two principal components ([`Pca`]: nalgebra's
/// symmetric eigendecomposition, with a sign convention, so deterministic). Rows that cannot
/// be fitted (none, ragged, non-finite) give no points; a single dimension gives 0 on the
/// second axis.
pub fn pca_2d(rows: &[Vec<f32>]) -> Vec<[f64; 2]> {
    let Ok(pca) = Pca::fit(rows, 2) else {
        return Vec::new();
    };
    rows.iter()
        .filter_map(|r| pca.project(r).ok())
        .map(|c| [c[0], c.get(1).copied().unwrap_or(0.0)])
        .collect()
}

pub use crate::palette::cluster_color;

/// A `side × side` scatter of 2-D points colored by cluster on white, with a margin.
pub fn scatter_image(points: &[[f64; 2]], clusters: &[usize], side: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(side, side, Rgb([255, 255, 255]));
    if points.is_empty() || side < 8 {
        return img;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let margin = side as f64 * 0.05;
    let span = (side as f64 - 2.0 * margin).max(1.0);
    let scale = |v: f64, a: usize| {
        let range = (hi[a] - lo[a]).max(1e-12);
        margin + (v - lo[a]) / range * span
    };
    for (p, &c) in points.iter().zip(clusters) {
        let (x, y) = (scale(p[0], 0), side as f64 - scale(p[1], 1));
        let color = Rgb(cluster_color(c));
        for dy in -2i64..=2 {
            for dx in -2i64..=2 {
                let (px, py) = (x as i64 + dx, y as i64 + dy);
                if dx * dx + dy * dy <= 4
                    && (0..side as i64).contains(&px)
                    && (0..side as i64).contains(&py)
                {
                    img.put_pixel(px as u32, py as u32, color);
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_centroid_picks_the_closest() {
        let c = vec![vec![0.0, 0.0], vec![10.0, 0.0], vec![0.0, 10.0]];
        assert_eq!(nearest_centroid(&c, &[9.0, 1.0]), Some(1));
        assert_eq!(nearest_centroid(&c, &[1.0, 8.0]), Some(2));
        assert_eq!(nearest_centroid(&[], &[1.0]), None);
    }

    #[test]
    fn pca_finds_the_axis_of_largest_variance() {
        // Points along (1, 1, 0) with small noise along z: PC1 carries the spread.
        let rows: Vec<Vec<f32>> = (0..50)
            .map(|i| {
                let t = i as f32 - 25.0;
                vec![t, t, if i % 2 == 0 { 0.1 } else { -0.1 }]
            })
            .collect();
        let p = pca_2d(&rows);
        let var = |a: usize| p.iter().map(|q| q[a] * q[a]).sum::<f64>() / p.len() as f64;
        assert!(var(0) > 100.0 * var(1), "{} vs {}", var(0), var(1));
        // The first coordinate is ± (t − mean t)·√2; t runs −25..24, its mean is −0.5.
        assert!(
            (p[0][0].abs() - 24.5 * 2f64.sqrt()).abs() < 1e-4,
            "{}",
            p[0][0]
        );
    }

    #[test]
    fn scatter_draws_each_cluster_in_its_color() {
        let img = scatter_image(&[[0.0, 0.0], [1.0, 1.0]], &[0, 1], 100);
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has(cluster_color(0)) && has(cluster_color(1)));
    }
}

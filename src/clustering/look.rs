//! Audio clusters merged by the look of their ground: k-means at K + 1, then the two clusters
//! whose terrain patches the camera cannot tell apart joined into one.
//!
//! Why: on short drives k-means at K would rather cut one terrain in two by the robot's speed (a
//! slow stretch sounds quieter and duller) and merge two small terrains than keep every terrain
//! whole; the two solutions are close in inertia. One cluster more gives k-means room for the
//! speed cut and the small terrains both; the cut is then undone by the paper's own premise read
//! backwards: clips whose ground looks the same are one terrain. "Looks the same" is measured
//! locally, as how mixed the two clusters' patches are among each other's nearest neighbours, so
//! that two terrains whose patches are alike on average (asphalt and gravel, both grey) but
//! apart up close still count as two (docs/embedding.md measures it).

use super::kmeans::cluster_sizes;
use super::{fit_kmeans, ClusteringError, KMeansParams};

/// Whether the `cluster` job's k-means merges by look by default (`kmeans.merge_by_look`).
pub const MERGE_BY_LOOK: bool = true;

/// Nearest patches each patch is compared with when two clusters' mixing is measured.
pub const LOOK_NEIGHBOURS: usize = 10;

/// How mixed the patches of clusters `a` and `b` are: for each clip of either with a patch, the
/// share of its [`LOOK_NEIGHBOURS`] nearest patches (by cosine, among the two clusters' clips)
/// that belong to the other cluster, averaged within each cluster and then over the two. Near
/// 0.5 for one terrain cut in two at random, near 0 for two terrains the camera tells apart;
/// `None` when either cluster has no patch.
pub fn patch_mixing(
    patches: &[Option<Vec<f32>>],
    clusters: &[usize],
    a: usize,
    b: usize,
) -> Option<f64> {
    unit_mixing(&unit_patches(patches), clusters, a, b)
}

/// Every patch scaled to unit length once, so that each pair's cosines are dot products.
fn unit_patches(patches: &[Option<Vec<f32>>]) -> Vec<Option<Vec<f32>>> {
    patches.iter().map(|p| p.as_deref().map(unit)).collect()
}

/// [`patch_mixing`] of patches already of unit length.
fn unit_mixing(
    patches: &[Option<Vec<f32>>],
    clusters: &[usize],
    a: usize,
    b: usize,
) -> Option<f64> {
    let members: Vec<(bool, &[f32])> = patches
        .iter()
        .zip(clusters)
        .filter(|&(_, &c)| c == a || c == b)
        .filter_map(|(p, &c)| p.as_deref().map(|p| (c == b, p)))
        .collect();
    let in_b = members.iter().filter(|(is_b, _)| *is_b).count();
    if in_b == 0 || in_b == members.len() {
        return None;
    }
    let neighbours = LOOK_NEIGHBOURS.min(members.len() - 1);
    let mut cross = [0.0f64; 2];
    for (i, (is_b, p)) in members.iter().enumerate() {
        let mut similar: Vec<(f32, bool)> = members
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, (other_b, q))| (dot(p, q), *other_b))
            .collect();
        // Most similar first; ties broken by cluster so the share does not hang on the sort.
        similar.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        let other = similar[..neighbours]
            .iter()
            .filter(|(_, other_b)| other_b != is_b)
            .count();
        cross[usize::from(*is_b)] += other as f64 / neighbours as f64;
    }
    let in_a = members.len() - in_b;
    Some(0.5 * (cross[0] / in_a as f64 + cross[1] / in_b as f64))
}

/// The two clusters (`a < b`) whose patches mix most, and their mixing.
pub fn least_separable_pair(
    patches: &[Option<Vec<f32>>],
    clusters: &[usize],
    k: usize,
) -> Option<(usize, usize, f64)> {
    let unit = unit_patches(patches);
    let mut best: Option<(usize, usize, f64)> = None;
    for a in 0..k {
        for b in a + 1..k {
            if let Some(m) = unit_mixing(&unit, clusters, a, b) {
                if best.is_none_or(|(_, _, top)| m > top) {
                    best = Some((a, b, m));
                }
            }
        }
    }
    best
}

/// k-means merged by look: what [`fit_kmeans_merged_by_look`] gives.
#[derive(Debug, Clone, PartialEq)]
pub struct MergedKMeansFit {
    /// Terrain cluster of each embedding, in `[0, k)`.
    pub assignments: Vec<usize>,
    /// The K + 1 centroids k-means found.
    pub centroids: Vec<Vec<f32>>,
    /// The terrain cluster of each centroid: two share one.
    pub cluster_of: Vec<usize>,
    /// The k-means inertia at K + 1.
    pub inertia: f64,
    /// The merged pair's patch mixing.
    pub mixing: f64,
}

/// k-means at `params.k + 1` on `embeddings`, the pair of clusters whose `patches` (one per
/// embedding, `None` where the camera saw no patch) mix most merged into one. `None` when no two
/// clusters both have patches; the caller then keeps plain k-means.
pub fn fit_kmeans_merged_by_look(
    embeddings: &[Vec<f32>],
    patches: &[Option<Vec<f32>>],
    params: &KMeansParams,
) -> Result<Option<MergedKMeansFit>, ClusteringError> {
    if patches.len() != embeddings.len() {
        return Err(ClusteringError::PatchCount {
            embeddings: embeddings.len(),
            patches: patches.len(),
        });
    }
    let over = KMeansParams {
        k: params.k + 1,
        ..params.clone()
    };
    let fit = fit_kmeans(embeddings, &over)?;
    let Some((a, b, mixing)) = least_separable_pair(patches, &fit.assignments, over.k) else {
        return Ok(None);
    };
    // Centroid b joins a; the ones after b move down one.
    let cluster_of: Vec<usize> = (0..over.k)
        .map(|c| match c {
            c if c == b => a,
            c if c > b => c - 1,
            c => c,
        })
        .collect();
    let assignments = fit.assignments.iter().map(|&c| cluster_of[c]).collect();
    Ok(Some(MergedKMeansFit {
        assignments,
        centroids: fit.centroids,
        cluster_of,
        inertia: fit.inertia,
        mixing,
    }))
}

impl MergedKMeansFit {
    pub fn cluster_sizes(&self, k: usize) -> Vec<usize> {
        cluster_sizes(&self.assignments, k)
    }
}

fn unit(v: &[f32]) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter().map(|x| x / norm).collect()
    } else {
        v.to_vec()
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A patch of look `look` with a little per-clip variation.
    fn patch(look: usize, i: usize) -> Option<Vec<f32>> {
        let mut v = vec![0.0; 4];
        v[look] = 1.0;
        v[(look + 1) % 4] = 0.05 * (i % 5) as f32;
        Some(v)
    }

    #[test]
    fn one_look_cut_in_two_mixes_and_two_looks_do_not() {
        // Clusters 0 and 1 share look 0; cluster 2 has look 1.
        let mut patches = Vec::new();
        let mut clusters = Vec::new();
        for i in 0..30 {
            patches.extend([patch(0, i), patch(0, i + 2), patch(1, i)]);
            clusters.extend([0, 1, 2]);
        }
        let same = patch_mixing(&patches, &clusters, 0, 1).unwrap();
        let apart = patch_mixing(&patches, &clusters, 0, 2).unwrap();
        assert!(same > 0.3, "{same}");
        assert!(apart < 0.05, "{apart}");
        assert_eq!(
            least_separable_pair(&patches, &clusters, 3).map(|(a, b, _)| (a, b)),
            Some((0, 1))
        );
    }

    #[test]
    fn clusters_without_patches_have_no_mixing() {
        let patches = vec![patch(0, 0), None, patch(1, 0)];
        assert_eq!(patch_mixing(&patches, &[0, 1, 2], 0, 1), None);
        assert_eq!(
            least_separable_pair(&patches, &[0, 1, 2], 3).map(|(a, b, _)| (a, b)),
            Some((0, 2))
        );
        assert_eq!(least_separable_pair(&[None, None], &[0, 1], 2), None);
    }

    /// Three sound groups, two of one look: k-means at K = 2 + 1 finds the three and the two
    /// that look alike become one terrain.
    #[test]
    fn the_sound_groups_that_look_alike_are_merged() {
        let mut embeddings = Vec::new();
        let mut patches = Vec::new();
        for i in 0..20 {
            let j = 0.01 * i as f32;
            embeddings.extend([vec![0.0 + j, 0.0], vec![5.0 + j, 0.0], vec![0.0 + j, 5.0]]);
            patches.extend([patch(0, i), patch(0, i + 1), patch(2, i)]);
        }
        let params = KMeansParams {
            n_runs: 10,
            ..KMeansParams::with_k(2)
        };
        let fit = fit_kmeans_merged_by_look(&embeddings, &patches, &params)
            .unwrap()
            .unwrap();
        assert_eq!(fit.centroids.len(), 3);
        let mut sizes = fit.cluster_sizes(2);
        sizes.sort_unstable();
        assert_eq!(sizes, [20, 40]);
        let (x, y, z) = (fit.assignments[0], fit.assignments[1], fit.assignments[2]);
        assert_eq!(x, y);
        assert_ne!(x, z);
        assert!(fit.mixing > 0.3);
        assert_eq!(
            fit_kmeans_merged_by_look(&embeddings, &patches[1..], &params),
            Err(ClusteringError::PatchCount {
                embeddings: 60,
                patches: 59
            })
        );
    }
}

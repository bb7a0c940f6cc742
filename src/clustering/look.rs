//! Audio clusters merged by the look of their ground: k-means with a few clusters more than
//! there are terrains, then the clusters whose terrain patches the camera cannot tell apart
//! joined until K are left.
//!
//! Why: on short drives k-means at K would rather cut one terrain in two by the robot's speed (a
//! slow stretch sounds quieter and duller) and merge two small terrains than keep every terrain
//! whole; the two solutions are close in inertia. Clusters beyond K give k-means room for the
//! speed cuts and the small terrains both; the cuts are then undone by the paper's own premise
//! read backwards: clips whose ground looks the same are one terrain. "Looks the same" is
//! measured locally, as how mixed two clusters' patches are among each other's nearest
//! neighbours, so that two terrains whose patches are alike on average (asphalt and gravel, both
//! grey) but apart up close still count as two. How many clusters beyond K is read from the
//! merges themselves: when there were fewer cuts than extra clusters, the last merges must join
//! terrains the camera tells apart, and their mixing says so (docs/embedding.md measures it).

use std::collections::HashMap;

use ndarray::Array2;

use super::{fit_kmeans, ClusteringError, KMeansFit, KMeansParams};

/// Whether the `cluster` job's k-means merges by look by default (`kmeans.merge_by_look`).
pub const MERGE_BY_LOOK: bool = true;

/// Nearest patches each patch is compared with when two clusters' mixing is measured.
pub const LOOK_NEIGHBOURS: usize = 10;

/// The most patches of one cluster that its mixing with another is measured on.
pub const MAX_MIXING_PATCHES: usize = 500;

/// The most clusters beyond K that k-means is given for cuts of one terrain (K + 1 up to
/// K + this are each fitted and merged back).
pub const MAX_EXTRA_CLUSTERS: usize = 3;

/// The least patch mixing of a merge that joins parts of one terrain. Parts of one terrain
/// cut by speed mixed 0.14–0.5 on the drives of docs/results/clustering-merge-by-look.md; a
/// merge forced to join two terrains, 0.05–0.10.
pub const MIN_MERGE_MIXING: f64 = 0.15;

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
    let of_a = sampled_patches(patches, clusters, a);
    let of_b = sampled_patches(patches, clusters, b);
    if of_a.is_empty() || of_b.is_empty() {
        return None;
    }
    let (in_a, in_b) = (of_a.len(), of_b.len());
    let members = stacked(of_a.into_iter().chain(of_b));
    // Every cosine among the members in one matrix product: 10–20 × the pair-by-pair dot
    // products, which took most of the `cluster` stage on 15-minute drives.
    let cosines = members.dot(&members.t());
    let neighbours = LOOK_NEIGHBOURS.min(in_a + in_b - 1);
    let in_cluster_b = |j: usize| j >= in_a;
    let mut cross = [0.0f64; 2];
    let mut similar: Vec<(f32, bool)> = Vec::with_capacity(in_a + in_b);
    for (i, row) in cosines.outer_iter().enumerate() {
        similar.clear();
        similar.extend(
            row.iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(j, &cosine)| (cosine, in_cluster_b(j))),
        );
        // Most similar first; ties broken by cluster so the share does not hang on the order.
        // Only which ones are nearest matters, not their order among themselves.
        similar.select_nth_unstable_by(neighbours - 1, |x, y| {
            y.0.total_cmp(&x.0).then(x.1.cmp(&y.1))
        });
        let is_b = in_cluster_b(i);
        let other = similar[..neighbours]
            .iter()
            .filter(|(_, other_b)| *other_b != is_b)
            .count();
        cross[usize::from(is_b)] += other as f64 / neighbours as f64;
    }
    Some(0.5 * (cross[0] / in_a as f64 + cross[1] / in_b as f64))
}

/// Rows of equal length as one matrix.
fn stacked<'p>(rows: impl Iterator<Item = &'p [f32]>) -> Array2<f32> {
    let rows: Vec<&[f32]> = rows.collect();
    let dim = rows.first().map_or(0, |r| r.len());
    Array2::from_shape_fn((rows.len(), dim), |(i, j)| {
        rows[i].get(j).copied().unwrap_or(0.0)
    })
}

/// The patches of `cluster`'s clips, at most [`MAX_MIXING_PATCHES`] of them evenly spread over
/// the clips: mixing is a mean over the clips, and all pairs of a whole fleet's clips would cost
/// quadratic time for no better a mean.
fn sampled_patches<'p>(
    patches: &'p [Option<Vec<f32>>],
    clusters: &[usize],
    cluster: usize,
) -> Vec<&'p [f32]> {
    let all: Vec<&[f32]> = patches
        .iter()
        .zip(clusters)
        .filter(|&(_, &c)| c == cluster)
        .filter_map(|(p, _)| p.as_deref())
        .collect();
    if all.len() <= MAX_MIXING_PATCHES {
        return all;
    }
    (0..MAX_MIXING_PATCHES)
        .map(|i| all[i * all.len() / MAX_MIXING_PATCHES])
        .collect()
}

/// The two clusters (`a < b`) whose patches mix most, and their mixing.
pub fn least_separable_pair(
    patches: &[Option<Vec<f32>>],
    clusters: &[usize],
    k: usize,
) -> Option<(usize, usize, f64)> {
    let unit = unit_patches(patches);
    most_mixed_pair(k, |a, b| unit_mixing(&unit, clusters, a, b))
}

/// The pair (`a < b`) of `k` clusters with the highest `mixing`, the first such pair on ties.
fn most_mixed_pair(
    k: usize,
    mut mixing: impl FnMut(usize, usize) -> Option<f64>,
) -> Option<(usize, usize, f64)> {
    let mut best: Option<(usize, usize, f64)> = None;
    for a in 0..k {
        for b in a + 1..k {
            if let Some(m) = mixing(a, b) {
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
    /// The K + extra centroids k-means found.
    pub centroids: Vec<Vec<f32>>,
    /// The terrain cluster of each centroid: merged ones share one.
    pub cluster_of: Vec<usize>,
    /// The k-means inertia at K + extra.
    pub inertia: f64,
    /// The patch mixing of each merge, in the order they were made.
    pub mixings: Vec<f64>,
}

impl MergedKMeansFit {
    /// Clusters k-means was given beyond K.
    pub fn extra_clusters(&self) -> usize {
        self.mixings.len()
    }

    /// Whether every merge joined clusters the camera could not tell apart.
    fn every_merge_confirmed(&self) -> bool {
        self.mixings.iter().all(|&m| m >= MIN_MERGE_MIXING)
    }
}

/// k-means at `params.k + extra` for every `extra` up to [`MAX_EXTRA_CLUSTERS`], each merged
/// back to K by look ([`merge_down_by_look`]); the fit with the most extra clusters whose every
/// merge mixes at least [`MIN_MERGE_MIXING`] is kept, else the one at K + 1. `patches` holds
/// one slot per embedding (`None` where the camera saw no patch). `None` when no two clusters
/// both have patches; the caller then keeps plain k-means.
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
    let unit = unit_patches(patches);
    let mut merged = Vec::new();
    for extra in 1..=MAX_EXTRA_CLUSTERS {
        let over = KMeansParams {
            k: params.k + extra,
            ..params.clone()
        };
        if over.k > embeddings.len() {
            break;
        }
        let fit = fit_kmeans(embeddings, &over)?;
        merged.extend(merge_down_by_look(fit, &unit, params.k));
    }
    Ok(kept_fit(merged))
}

/// Of fits with ever more extra clusters, the last whose every merge is confirmed by look,
/// else the first.
fn kept_fit(fits: Vec<MergedKMeansFit>) -> Option<MergedKMeansFit> {
    let confirmed = fits
        .iter()
        .rposition(MergedKMeansFit::every_merge_confirmed);
    fits.into_iter().nth(confirmed.unwrap_or(0))
}

/// `fit`'s clusters merged, the pair that mixes most first, until `k` are left. `None` when a
/// merge finds no two clusters that both have patches.
fn merge_down_by_look(
    fit: KMeansFit,
    unit: &[Option<Vec<f32>>],
    k: usize,
) -> Option<MergedKMeansFit> {
    let mut cluster_of: Vec<usize> = (0..fit.centroids.len()).collect();
    let mut assignments = fit.assignments;
    let mut mixings = Vec::new();
    // A merge changes only the pairs with the merged cluster: the others' mixings are kept,
    // keyed by the k-means clusters each side is made of.
    let mut known: HashMap<(Vec<usize>, Vec<usize>), Option<f64>> = HashMap::new();
    for clusters in (k + 1..=fit.centroids.len()).rev() {
        let made_of = |c: usize| -> Vec<usize> {
            (0..cluster_of.len())
                .filter(|&o| cluster_of[o] == c)
                .collect()
        };
        let (a, b, mixing) = most_mixed_pair(clusters, |a, b| {
            *known
                .entry((made_of(a), made_of(b)))
                .or_insert_with(|| unit_mixing(unit, &assignments, a, b))
        })?;
        // Cluster b joins a; the ones after b move down one.
        let joined = |c: usize| match c {
            c if c == b => a,
            c if c > b => c - 1,
            c => c,
        };
        cluster_of.iter_mut().for_each(|c| *c = joined(*c));
        assignments.iter_mut().for_each(|c| *c = joined(*c));
        mixings.push(mixing);
    }
    Some(MergedKMeansFit {
        assignments,
        centroids: fit.centroids,
        cluster_of,
        inertia: fit.inertia,
        mixings,
    })
}

fn unit(v: &[f32]) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter().map(|x| x / norm).collect()
    } else {
        v.to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::super::kmeans::cluster_sizes;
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
        assert_eq!(fit.centroids.len(), 2 + fit.extra_clusters());
        assert_eq!(fit.cluster_of.len(), fit.centroids.len());
        let mut sizes = cluster_sizes(&fit.assignments, 2);
        sizes.sort_unstable();
        assert_eq!(sizes, [20, 40]);
        let (x, y, z) = (fit.assignments[0], fit.assignments[1], fit.assignments[2]);
        assert_eq!(x, y);
        assert_ne!(x, z);
        assert!(
            fit.mixings.iter().all(|&m| m >= MIN_MERGE_MIXING),
            "{:?}",
            fit.mixings
        );
        assert_eq!(
            fit_kmeans_merged_by_look(&embeddings, &patches[1..], &params),
            Err(ClusteringError::PatchCount {
                embeddings: 60,
                patches: 59
            })
        );
    }

    /// One terrain cut in three by speed: K + 1 cannot undo it, K + 2 can.
    #[test]
    fn a_terrain_cut_in_three_is_made_whole() {
        let mut embeddings = Vec::new();
        let mut patches = Vec::new();
        for i in 0..20 {
            let j = 0.01 * i as f32;
            for (x, y, look) in [
                (0.0, 0.0, 0),
                (4.0, 0.0, 0),
                (8.0, 0.0, 0),
                (0.0, 6.0, 1),
                (0.0, 12.0, 2),
            ] {
                embeddings.push(vec![x + j, y]);
                patches.push(patch(look, i + x as usize));
            }
        }
        let params = KMeansParams {
            n_runs: 10,
            ..KMeansParams::with_k(3)
        };
        let fit = fit_kmeans_merged_by_look(&embeddings, &patches, &params)
            .unwrap()
            .unwrap();
        assert!(fit.extra_clusters() >= 2, "{:?}", fit.mixings);
        let terrain = |group: usize| fit.assignments[group];
        assert_eq!(terrain(0), terrain(1));
        assert_eq!(terrain(0), terrain(2));
        assert_ne!(terrain(0), terrain(3));
        assert_ne!(terrain(3), terrain(4));
        assert_ne!(terrain(0), terrain(4));
    }

    #[test]
    fn large_clusters_are_measured_on_an_even_sample() {
        let (mut patches, mut clusters) = (Vec::new(), Vec::new());
        for i in 0..1200 {
            patches.extend([patch(0, i), patch(0, i + 2), patch(1, i)]);
            clusters.extend([0, 1, 2]);
        }
        assert_eq!(
            sampled_patches(&patches, &clusters, 0).len(),
            MAX_MIXING_PATCHES
        );
        let same = patch_mixing(&patches, &clusters, 0, 1).unwrap();
        let apart = patch_mixing(&patches, &clusters, 0, 2).unwrap();
        assert!(same > 0.3 && apart < 0.05, "{same} {apart}");
    }

    fn merged_with(mixings: &[f64]) -> MergedKMeansFit {
        MergedKMeansFit {
            assignments: vec![0],
            centroids: vec![vec![0.0]; 1 + mixings.len()],
            cluster_of: vec![0; 1 + mixings.len()],
            inertia: 0.0,
            mixings: mixings.to_vec(),
        }
    }

    #[test]
    fn the_most_extra_clusters_whose_merges_all_look_alike_are_kept() {
        let extra = |fits: Vec<MergedKMeansFit>| kept_fit(fits).map(|f| f.extra_clusters());
        assert_eq!(
            extra(vec![
                merged_with(&[0.4]),
                merged_with(&[0.4, 0.3]),
                merged_with(&[0.4, 0.3, 0.06])
            ]),
            Some(2)
        );
        // A later fit may be kept past an earlier one whose merges were not all confirmed.
        assert_eq!(
            extra(vec![
                merged_with(&[0.4]),
                merged_with(&[0.4, 0.1]),
                merged_with(&[0.4, 0.3, 0.2])
            ]),
            Some(3)
        );
        // None confirmed: K + 1.
        assert_eq!(
            extra(vec![merged_with(&[0.05]), merged_with(&[0.3, 0.05])]),
            Some(1)
        );
        assert_eq!(extra(Vec::new()), None);
    }
}

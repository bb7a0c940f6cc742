//! The `cluster` stage's k-means merged by look (`clustering::look`) on a synthetic 15-minute
//! drive's worth of clips: 1800 SE-R-sized embeddings (128-d) and EfficientNet-sized patch
//! features (1280-d) in 5 terrains, one of them cut in two by speed, k-means with the pipeline's
//! 100 restarts. Prints the seconds of plain k-means at K + 1..K + 3 and of the whole merged fit.
//!
//!     cargo bench --bench clustering
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use terrasense::clustering::look::fit_kmeans_merged_by_look;
use terrasense::clustering::{fit_kmeans, KMeansParams};

const CLIPS: usize = 1800;
const TERRAINS: usize = 5;

fn blob(rng: &mut ChaCha8Rng, centre: &[f32], spread: f32) -> Vec<f32> {
    let noise = Normal::new(0.0f32, spread).expect("a finite spread");
    centre.iter().map(|c| c + noise.sample(rng)).collect()
}

fn centres(rng: &mut ChaCha8Rng, count: usize, dim: usize) -> Vec<Vec<f32>> {
    (0..count)
        .map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect()
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    // Terrain 0 sounds two ways (slow and fast stretches): six sound groups, five looks.
    let sounds = centres(&mut rng, TERRAINS + 1, 128);
    let looks = centres(&mut rng, TERRAINS, 1280);
    let (mut embeddings, mut patches) = (Vec::new(), Vec::new());
    for clip in 0..CLIPS {
        let sound = clip % (TERRAINS + 1);
        embeddings.push(blob(&mut rng, &sounds[sound], 0.4));
        patches.push(Some(blob(&mut rng, &looks[sound % TERRAINS], 0.6)));
    }
    let params = KMeansParams {
        n_runs: 100,
        ..KMeansParams::with_k(TERRAINS)
    };
    let start = Instant::now();
    for extra in 1..=3 {
        let over = KMeansParams {
            k: TERRAINS + extra,
            ..params.clone()
        };
        fit_kmeans(&embeddings, &over).expect("k-means fits");
    }
    let kmeans_s = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let merged = fit_kmeans_merged_by_look(&embeddings, &patches, &params)
        .expect("the merged fit runs")
        .expect("clusters have patches");
    let merged_s = start.elapsed().as_secs_f64();
    println!(
        "{{\"clips\": {CLIPS}, \"kmeans_s\": {kmeans_s:.2}, \"merged_by_look_s\": {merged_s:.2}, \
         \"look_s\": {:.2}, \"extra_clusters\": {}, \"mixings\": {:?}}}",
        merged_s - kmeans_s,
        merged.extra_clusters(),
        merged.mixings
    );
}

//! The triplet-forming mechanisms on toy visual embeddings where the answer is known: three
//! well-separated Gaussian blobs in 8-D whose blob index is the ground-truth class, with a few
//! clips that have no visual embedding.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use terrasense::clustering::KMeansParams;
use terrasense::embedding::triplets::{
    correct_share, form_triplets, unit_rows, ClipTime, PositiveGap, Triplet, TripletError,
    TripletFormer, TripletMechanism, TripletParams,
};
use terrasense::evaluate::metrics::score_clustering;

const CLASSES: usize = 3;

/// Clip embeddings (every seventh clip has none) and labels; blobs of `sizes[c]` clips around
/// centres 10 apart per axis, standard deviation `sigma`.
fn toy_clips(
    sizes: [usize; CLASSES],
    sigma: f32,
    seed: u64,
) -> (Vec<Option<Vec<f32>>>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0f32, sigma).unwrap();
    let mut labels: Vec<usize> = (0..CLASSES).flat_map(|c| vec![c; sizes[c]]).collect();
    for i in (1..labels.len()).rev() {
        labels.swap(i, rng.random_range(0..=i));
    }
    let embeddings = labels
        .iter()
        .enumerate()
        .map(|(clip, &c)| {
            let e: Vec<f32> = (0..8)
                .map(|d| if d % CLASSES == c { 10.0 } else { 0.0 } + noise.sample(&mut rng))
                .collect();
            (clip % 7 != 3).then_some(e)
        })
        .collect();
    (embeddings, labels)
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn emb(embeddings: &[Option<Vec<f32>>], clip: usize) -> &[f32] {
    embeddings[clip]
        .as_deref()
        .expect("triplet names a clip without an embedding")
}

/// The true nearest clip (with an embedding) to `clip`, among those `keep` accepts.
fn naive_nearest(
    embeddings: &[Option<Vec<f32>>],
    clip: usize,
    keep: impl Fn(usize) -> bool,
) -> usize {
    (0..embeddings.len())
        .filter(|&j| j != clip && embeddings[j].is_some() && keep(j))
        .min_by(|&i, &j| {
            sq_dist(emb(embeddings, clip), emb(embeddings, i))
                .total_cmp(&sq_dist(emb(embeddings, clip), emb(embeddings, j)))
        })
        .unwrap()
}

fn kmeans3() -> KMeansParams {
    KMeansParams {
        seed: 11,
        ..KMeansParams::with_k(CLASSES)
    }
}

fn former(embeddings: &[Option<Vec<f32>>], labels: &[usize], m: TripletMechanism) -> TripletFormer {
    TripletFormer::new(embeddings, Some(labels), m, &kmeans3()).unwrap()
}

fn assert_nearest_positives(triplets: &[Triplet], embeddings: &[Option<Vec<f32>>]) {
    for t in triplets {
        assert_eq!(
            t.positive,
            naive_nearest(embeddings, t.anchor, |_| true),
            "{t:?}"
        );
    }
}

fn check_distinct_and_embedded(triplets: &[Triplet], embeddings: &[Option<Vec<f32>>]) {
    for t in triplets {
        assert!(
            t.anchor != t.positive && t.anchor != t.negative && t.positive != t.negative,
            "{t:?}"
        );
        for c in [t.anchor, t.positive, t.negative] {
            assert!(embeddings[c].is_some(), "clip {c} has no embedding: {t:?}");
        }
    }
}

#[test]
fn visual_clusters_recover_the_blobs() {
    let (embeddings, labels) = toy_clips([40, 40, 40], 1.0, 1);
    let f = former(
        &embeddings,
        &labels,
        TripletMechanism::NearestDifferentCluster,
    );
    let clusters = f.visual_clusters().unwrap();
    let (pred, truth): (Vec<usize>, Vec<usize>) = clusters
        .iter()
        .zip(&labels)
        .filter_map(|(c, &l)| c.map(|c| (c, l)))
        .unzip();
    assert_eq!(pred.len(), embeddings.iter().flatten().count());
    for (clip, c) in clusters.iter().enumerate() {
        assert_eq!(c.is_some(), embeddings[clip].is_some());
    }
    assert_eq!(
        score_clustering(&pred, &truth, CLASSES).unwrap().accuracy,
        1.0
    );
}

#[test]
fn nearest_different_cluster_nearest_positive_other_cluster_negative() {
    let (embeddings, labels) = toy_clips([40, 40, 40], 1.0, 2);
    let f = former(
        &embeddings,
        &labels,
        TripletMechanism::NearestDifferentCluster,
    );
    assert_eq!(f.mechanism(), TripletMechanism::NearestDifferentCluster);
    let clusters = f.visual_clusters().unwrap();
    let triplets = f.form(500, 5).unwrap();
    assert_eq!(triplets.len(), 500);
    check_distinct_and_embedded(&triplets, &embeddings);
    assert_nearest_positives(&triplets, &embeddings);
    for t in &triplets {
        assert_ne!(clusters[t.negative], clusters[t.anchor], "{t:?}");
    }
    assert_eq!(correct_share(&triplets, &labels).unwrap(), 1.0);
    // Anchors are spread over the clips, not a few favourites.
    let mut anchors: Vec<usize> = triplets.iter().map(|t| t.anchor).collect();
    anchors.sort_unstable();
    anchors.dedup();
    assert!(anchors.len() > 90, "{} distinct anchors", anchors.len());
}

/// Clip `c` heard at `c` seconds, driven at 0.2 + 0.1 (c mod 9) m/s (clip 7's speed unknown);
/// clips from 100 on belong to a second recording.
fn clip_times(n: usize) -> Vec<ClipTime> {
    (0..n)
        .map(|c| ClipTime {
            recording: usize::from(c >= 100),
            t_mid_s: c as f64,
            speed_m_s: (c != 7).then_some(0.2 + 0.1 * (c % 9) as f64),
        })
        .collect()
}

#[test]
fn positives_are_the_nearest_clip_heard_far_enough_from_the_anchor() {
    let (embeddings, labels) = toy_clips([50, 50, 50], 1.0, 2);
    let times = clip_times(embeddings.len());
    let gap = PositiveGap {
        times: times.clone(),
        min_gap_s: 8.0,
        min_speed_diff_m_s: 0.0,
    };
    let mechanism = TripletMechanism::default();
    let f = TripletFormer::apart(&embeddings, Some(&labels), mechanism, &kmeans3(), &gap).unwrap();
    let triplets = f.form(400, 5).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    let far = |a: usize, j: usize| {
        times[a].recording != times[j].recording
            || (times[a].t_mid_s - times[j].t_mid_s).abs() >= 8.0
    };
    let mut moved = 0;
    for t in &triplets {
        assert_eq!(
            t.positive,
            naive_nearest(&embeddings, t.anchor, |j| far(t.anchor, j)),
            "{t:?}"
        );
        moved += usize::from(t.positive != naive_nearest(&embeddings, t.anchor, |_| true));
    }
    // The gap changes some positives (a blob's clips are spread over the whole time line, so
    // about one nearest neighbour in ten lies within 8 s).
    assert!(moved > 10, "only {moved} positives moved");
    // A gap of 0 is the plain nearest neighbour.
    let none = PositiveGap {
        times,
        min_gap_s: 0.0,
        min_speed_diff_m_s: 0.0,
    };
    let f0 =
        TripletFormer::apart(&embeddings, Some(&labels), mechanism, &kmeans3(), &none).unwrap();
    assert_eq!(
        f0.form(400, 5).unwrap(),
        former(&embeddings, &labels, mechanism)
            .form(400, 5)
            .unwrap()
    );
    // Wrong lengths and gaps are named.
    let short = PositiveGap {
        times: clip_times(10),
        min_gap_s: 1.0,
        min_speed_diff_m_s: 0.0,
    };
    assert_eq!(
        TripletFormer::apart(&embeddings, None, mechanism, &kmeans3(), &short).unwrap_err(),
        TripletError::TimeCount {
            times: 10,
            clips: 150
        }
    );
    let negative = PositiveGap {
        times: clip_times(150),
        min_gap_s: -1.0,
        min_speed_diff_m_s: 0.0,
    };
    assert_eq!(
        TripletFormer::apart(&embeddings, None, mechanism, &kmeans3(), &negative).unwrap_err(),
        TripletError::InvalidGap(-1.0)
    );
}

#[test]
fn positives_are_the_nearest_clip_driven_at_another_speed() {
    let (embeddings, labels) = toy_clips([50, 50, 50], 1.0, 2);
    let times = clip_times(embeddings.len());
    let gap = PositiveGap {
        times: times.clone(),
        min_gap_s: 0.0,
        min_speed_diff_m_s: 0.25,
    };
    let mechanism = TripletMechanism::default();
    let f = TripletFormer::apart(&embeddings, Some(&labels), mechanism, &kmeans3(), &gap).unwrap();
    let triplets = f.form(400, 5).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    let other_speed = |a: usize, j: usize| match (times[a].speed_m_s, times[j].speed_m_s) {
        (Some(x), Some(y)) => (x - y).abs() >= 0.25,
        _ => false,
    };
    for t in triplets.iter().filter(|t| t.anchor != 7) {
        assert!(other_speed(t.anchor, t.positive), "{t:?}");
        assert_eq!(
            t.positive,
            naive_nearest(&embeddings, t.anchor, |j| other_speed(t.anchor, j)),
            "{t:?}"
        );
    }
    // Clip 7, of unknown speed, is never a positive under the rule; as an anchor it has no
    // qualifying clip and takes its plain nearest neighbour.
    assert!(triplets.iter().all(|t| t.positive != 7));
    for t in triplets.iter().filter(|t| t.anchor == 7) {
        assert_eq!(t.positive, naive_nearest(&embeddings, 7, |_| true));
    }
    let bad = PositiveGap {
        times,
        min_gap_s: 0.0,
        min_speed_diff_m_s: f64::NAN,
    };
    assert!(matches!(
        TripletFormer::apart(&embeddings, None, mechanism, &kmeans3(), &bad).unwrap_err(),
        TripletError::InvalidSpeedDiff(d) if d.is_nan()
    ));
}

#[test]
fn unit_rows_keep_directions_and_missing_patches() {
    let rows = vec![Some(vec![3.0, 4.0]), None, Some(vec![0.0, 0.0])];
    assert_eq!(
        unit_rows(&rows),
        vec![Some(vec![0.6, 0.8]), None, Some(vec![0.0, 0.0])]
    );
    // Scaling a patch's features does not change its triplets once normalised.
    let (embeddings, labels) = toy_clips([30, 30, 30], 1.0, 4);
    let scaled: Vec<Option<Vec<f32>>> = embeddings
        .iter()
        .enumerate()
        .map(|(c, e)| {
            e.as_ref()
                .map(|v| v.iter().map(|x| x * (1.0 + c as f32)).collect())
        })
        .collect();
    let m = TripletMechanism::default();
    assert_eq!(
        former(&unit_rows(&scaled), &labels, m)
            .form(200, 3)
            .unwrap(),
        former(&unit_rows(&embeddings), &labels, m)
            .form(200, 3)
            .unwrap()
    );
}

#[test]
fn cluster_cluster_stays_within_and_leaves_the_cluster() {
    let (embeddings, labels) = toy_clips([30, 50, 20], 1.0, 3);
    let f = former(&embeddings, &labels, TripletMechanism::ClusterCluster);
    let clusters = f.visual_clusters().unwrap();
    let triplets = f.form(400, 1).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    for t in &triplets {
        assert_eq!(clusters[t.positive], clusters[t.anchor], "{t:?}");
        assert_ne!(clusters[t.negative], clusters[t.anchor], "{t:?}");
    }
    // Positives are random members, not always the nearest.
    let nearest = triplets
        .iter()
        .filter(|t| t.positive == naive_nearest(&embeddings, t.anchor, |_| true))
        .count();
    assert!(
        nearest < 100,
        "{nearest} of 400 positives are nearest neighbours"
    );
}

#[test]
fn distance_distance_nearest_positive_farthest_decile_negative() {
    let (embeddings, labels) = toy_clips([40, 40, 40], 1.0, 4);
    let f = former(&embeddings, &labels, TripletMechanism::DistanceDistance);
    assert!(f.visual_clusters().is_none());
    let triplets = f.form(300, 2).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    assert_nearest_positives(&triplets, &embeddings);
    let embedded = embeddings.iter().flatten().count();
    let decile = (embedded - 1).div_ceil(10);
    for t in &triplets {
        let a = emb(&embeddings, t.anchor);
        let d_neg = sq_dist(a, emb(&embeddings, t.negative));
        let farther = (0..embeddings.len())
            .filter(|&j| embeddings[j].is_some() && sq_dist(a, emb(&embeddings, j)) > d_neg)
            .count();
        assert!(
            farther < decile,
            "{farther} clips farther than the negative of {t:?}"
        );
    }
    assert_eq!(correct_share(&triplets, &labels).unwrap(), 1.0);
}

#[test]
fn nearest_random_nearest_positive_any_other_negative() {
    let (embeddings, labels) = toy_clips([40, 40, 40], 1.0, 6);
    let f = former(&embeddings, &labels, TripletMechanism::NearestRandom);
    assert!(f.visual_clusters().is_none());
    let triplets = f.form(600, 3).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    assert_nearest_positives(&triplets, &embeddings);
    // No clustering decides the negative: about one in three shares the anchor's blob.
    let same = triplets
        .iter()
        .filter(|t| labels[t.negative] == labels[t.anchor])
        .count();
    assert!(
        (120..=280).contains(&same),
        "{same} of 600 negatives in the anchor's blob"
    );
    assert_eq!(
        TripletMechanism::from_name("nearest_random"),
        Some(TripletMechanism::NearestRandom)
    );
}

#[test]
fn cluster_distance_random_positive_nearest_other_cluster_negative() {
    let (embeddings, labels) = toy_clips([40, 40, 40], 1.0, 5);
    let f = former(&embeddings, &labels, TripletMechanism::ClusterDistance);
    let clusters = f.visual_clusters().unwrap();
    let triplets = f.form(300, 3).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    for t in &triplets {
        assert_eq!(clusters[t.positive], clusters[t.anchor], "{t:?}");
        let expected = naive_nearest(&embeddings, t.anchor, |j| clusters[j] != clusters[t.anchor]);
        assert_eq!(t.negative, expected, "{t:?}");
    }
}

#[test]
fn ground_truth_triplets_are_all_correct_even_on_overlapping_blobs() {
    // With sigma 6 the blobs overlap, so visual mechanisms err but ground truth cannot.
    let (embeddings, labels) = toy_clips([40, 60, 30], 6.0, 6);
    let params = TripletParams {
        mechanism: TripletMechanism::GroundTruth,
        count: 1000,
        seed: 4,
        kmeans: kmeans3(),
        ..TripletParams::default()
    };
    let triplets = form_triplets(&embeddings, Some(&labels), &params).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    assert_eq!(correct_share(&triplets, &labels).unwrap(), 1.0);
    let visual = TripletParams {
        mechanism: TripletMechanism::NearestDifferentCluster,
        ..params
    };
    let share = correct_share(
        &form_triplets(&embeddings, Some(&labels), &visual).unwrap(),
        &labels,
    )
    .unwrap();
    assert!(
        share < 0.99,
        "visual triplets on overlapping blobs scored {share}"
    );
}

#[test]
fn random_triplets_score_what_chance_predicts() {
    let sizes = [60, 100, 40];
    let (embeddings, labels) = toy_clips(sizes, 1.0, 7);
    let counts: Vec<f64> = (0..CLASSES)
        .map(|c| {
            (0..labels.len())
                .filter(|&i| labels[i] == c && embeddings[i].is_some())
                .count() as f64
        })
        .collect();
    let n: f64 = counts.iter().sum();
    // Anchor of class c, positive of c among the n − 1 others, negative outside c among n − 2.
    let chance: f64 = counts
        .iter()
        .map(|&nc| nc / n * (nc - 1.0) / (n - 1.0) * (n - nc) / (n - 2.0))
        .sum();
    let params = TripletParams {
        mechanism: TripletMechanism::Random,
        count: 20_000,
        seed: 8,
        kmeans: kmeans3(),
        ..TripletParams::default()
    };
    let triplets = form_triplets(&embeddings, None, &params).unwrap();
    check_distinct_and_embedded(&triplets, &embeddings);
    let share = correct_share(&triplets, &labels).unwrap();
    // Binomial standard deviation is about 0.003 here; allow five.
    assert!(
        (share - chance).abs() < 0.015,
        "share {share}, chance {chance}"
    );
}

#[test]
fn deterministic_per_seed() {
    let (embeddings, labels) = toy_clips([20, 20, 20], 1.0, 9);
    for m in TripletMechanism::ALL {
        let params = TripletParams {
            mechanism: m,
            count: 200,
            seed: 12,
            kmeans: kmeans3(),
            ..TripletParams::default()
        };
        let a = form_triplets(&embeddings, Some(&labels), &params).unwrap();
        let b = form_triplets(&embeddings, Some(&labels), &params).unwrap();
        assert_eq!(a, b, "{}", m.name());
        let other = form_triplets(
            &embeddings,
            Some(&labels),
            &TripletParams { seed: 13, ..params },
        )
        .unwrap();
        assert_ne!(a, other, "{}", m.name());
    }
}

#[test]
fn errors_name_what_is_wrong() {
    let (embeddings, labels) = toy_clips([10, 10, 10], 1.0, 10);
    let gt = TripletParams {
        mechanism: TripletMechanism::GroundTruth,
        count: 5,
        ..TripletParams::default()
    };
    assert_eq!(
        form_triplets(&embeddings, None, &gt),
        Err(TripletError::MissingLabels {
            mechanism: TripletMechanism::GroundTruth
        })
    );
    assert_eq!(
        form_triplets(&embeddings, Some(&labels[1..]), &gt),
        Err(TripletError::LabelCount {
            labels: 29,
            clips: 30
        })
    );
    assert_eq!(
        form_triplets(&[None, None], None, &TripletParams::default()),
        Err(TripletError::NoEmbeddings)
    );
    let mut ragged = embeddings.clone();
    ragged[5] = Some(vec![1.0; 7]);
    assert_eq!(
        form_triplets(&ragged, None, &TripletParams::default()),
        Err(TripletError::RaggedEmbedding {
            clip: 5,
            expected: 8,
            found: 7
        })
    );
    // Every clip of one class: no negative outside the anchor's class.
    let one_class = vec![0; labels.len()];
    assert!(matches!(
        form_triplets(&embeddings, Some(&one_class), &gt),
        Err(TripletError::NoEligibleAnchor { .. })
    ));
    let bad_k = TripletParams {
        mechanism: TripletMechanism::NearestDifferentCluster,
        kmeans: KMeansParams {
            n_runs: 0,
            ..KMeansParams::with_k(3)
        },
        ..TripletParams::default()
    };
    let message = form_triplets(&embeddings, None, &bad_k)
        .unwrap_err()
        .to_string();
    assert!(message.contains("n_runs"), "{message}");
}

#[test]
fn correct_share_hand_worked() {
    let labels = [0, 0, 1, 1];
    let t = |anchor, positive, negative| Triplet {
        anchor,
        positive,
        negative,
    };
    let triplets = [t(0, 1, 2), t(0, 2, 3), t(2, 3, 2), t(3, 2, 0)];
    assert_eq!(correct_share(&triplets, &labels).unwrap(), 0.5);
    assert_eq!(correct_share(&[], &labels), Err(TripletError::NoTriplets));
    assert_eq!(
        correct_share(&[t(0, 1, 9)], &labels),
        Err(TripletError::ClipOutOfRange {
            triplet: 0,
            clip: 9,
            labels: 4
        })
    );
}

#[test]
fn mechanisms_serialise_by_their_paper_names() {
    for m in TripletMechanism::ALL {
        let json = serde_json::to_string(&m).unwrap();
        assert_eq!(json, format!("\"{}\"", m.name()));
        assert_eq!(serde_json::from_str::<TripletMechanism>(&json).unwrap(), m);
    }
    let p: TripletParams = serde_json::from_str(
        r#"{"mechanism": "cluster_distance", "count": 7, "kmeans": {"k": 4}}"#,
    )
    .unwrap();
    assert_eq!(p.mechanism, TripletMechanism::ClusterDistance);
    assert_eq!((p.count, p.kmeans.k, p.kmeans.n_runs), (7, 4, 10));
    assert_eq!(
        TripletParams::default().mechanism,
        TripletMechanism::DistanceDistance
    );
}

/// Timing on the sizes the method meets (a 15-minute drive: a few thousand clips with 1280-d
/// patch embeddings). Run with `cargo test --test triplets -- --ignored --nocapture timing`.
#[test]
#[ignore]
fn timing_on_drive_sized_embeddings() {
    use std::time::Instant;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let noise = Normal::new(0.0f32, 1.0).unwrap();
    let centres: Vec<Vec<f32>> = (0..6)
        .map(|_| (0..1280).map(|_| 2.0 * noise.sample(&mut rng)).collect())
        .collect();
    let embeddings: Vec<Option<Vec<f32>>> = (0..3000)
        .map(|i| {
            Some(
                centres[i % 6]
                    .iter()
                    .map(|c| c + noise.sample(&mut rng))
                    .collect(),
            )
        })
        .collect();
    let points: Vec<Vec<f32>> = embeddings.iter().flatten().cloned().collect();
    let start = Instant::now();
    let fit = terrasense::clustering::fit_kmeans(&points, &KMeansParams::with_k(6)).unwrap();
    println!(
        "k-means k=6, 10 runs, 3000 x 1280: {:.2?} (inertia {:.0})",
        start.elapsed(),
        fit.inertia
    );
    let index = terrasense::clustering::NeighbourIndex::new(&points).unwrap();
    let queries: Vec<usize> = (0..points.len()).collect();
    let start = Instant::now();
    let nearest = index.nearest_of(&queries);
    println!(
        "nearest neighbour of all 3000: {:.2?} ({} found)",
        start.elapsed(),
        nearest.len()
    );
    for m in TripletMechanism::ALL {
        let labels: Vec<usize> = (0..3000).map(|i| i % 6).collect();
        let start = Instant::now();
        let f =
            TripletFormer::new(&embeddings, Some(&labels), m, &KMeansParams::with_k(6)).unwrap();
        let triplets = f.form(10_000, 1).unwrap();
        let share = correct_share(&triplets, &labels).unwrap();
        println!(
            "{}: 10000 triplets in {:.2?}, correct share {share:.3}",
            m.name(),
            start.elapsed()
        );
    }
}

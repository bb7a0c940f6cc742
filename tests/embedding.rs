//! SE / SE-R end to end on tiny synthetic spectrograms: training separates two "terrains",
//! is deterministic for a seed, and a saved model version embeds exactly as before.

use std::cell::{Cell, RefCell};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tch::Device;
use terrasense::audio::{NormStats, Spectrogram};
use terrasense::clustering::KMeansParams;
use terrasense::embedding::triplets::{TripletFormer, TripletMechanism};
use terrasense::embedding::{
    train, EmbeddingConfig, EmbeddingError, EpochLoss, EpochTriplets, InputFeatures, NetConfig,
    NoProgress, Reconstruct, SpectrumAugment, TrainConfig, TrainProgress, TrainedEmbedding,
    Triplet,
};

const BANDS: usize = 24;
const FRAMES: usize = 8;

/// Log-power spectrograms of two noise colors: white (flat) and a steeper, pink-like roll-off,
/// each with a random loudness per clip and unit noise per cell.
fn two_terrains(per_class: usize, seed: u64) -> (Vec<Spectrogram>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cell = Normal::new(0.0f32, 1.0).unwrap();
    let gain = Normal::new(0.0f32, 1.0).unwrap();
    let mut clips = Vec::new();
    let mut labels = Vec::new();
    for i in 0..2 * per_class {
        let class = i % 2;
        let slope = if class == 0 { 0.0 } else { -0.2 };
        let g = gain.sample(&mut rng);
        let data = (0..BANDS * FRAMES)
            .map(|k| g + slope * (k / FRAMES) as f32 + cell.sample(&mut rng))
            .collect();
        clips.push(Spectrogram {
            bands: BANDS,
            frames: FRAMES,
            data,
        });
        labels.push(class);
    }
    (clips, labels)
}

/// Ground-truth triplets: a random anchor, a random other clip of its class, one of the other.
fn label_triplets(labels: &[usize], count: usize, seed: u64) -> Vec<Triplet> {
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    while out.len() < count {
        let (a, p, n) = (
            rng.random_range(0..labels.len()),
            rng.random_range(0..labels.len()),
            rng.random_range(0..labels.len()),
        );
        if a != p && labels[a] == labels[p] && labels[a] != labels[n] {
            out.push(Triplet {
                anchor: a,
                positive: p,
                negative: n,
            });
        }
    }
    out
}

fn tiny_config(beta: f64, epochs: usize, seed: u64) -> EmbeddingConfig {
    EmbeddingConfig {
        net: NetConfig {
            bands: BANDS,
            frames: FRAMES,
            input: InputFeatures::Linear,
            channels: vec![4, 8],
            embedding_dim: 8,
            l2_normalize: true,
        },
        train: TrainConfig {
            epochs,
            batch_size: 16,
            beta,
            seed,
            ..TrainConfig::default()
        },
    }
}

/// Trains on one fixed triplet set on the CPU, with no progress reports.
fn train_fixed(
    clips: &[Spectrogram],
    triplets: &[Triplet],
    config: &EmbeddingConfig,
) -> TrainedEmbedding {
    train(
        clips,
        EpochTriplets::Fixed(triplets),
        config,
        Device::Cpu,
        &NoProgress,
    )
    .unwrap()
}

fn distance2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
}

/// Accuracy of the nearest class centroid (centroids from `fit`, scored on `test`).
fn nearest_centroid_accuracy(
    fit: &[Vec<f32>],
    fit_labels: &[usize],
    test: &[Vec<f32>],
    test_labels: &[usize],
) -> f64 {
    let dim = fit[0].len();
    let mut centroids = vec![vec![0.0f32; dim]; 2];
    let mut counts = [0usize; 2];
    for (e, &l) in fit.iter().zip(fit_labels) {
        for (c, v) in centroids[l].iter_mut().zip(e) {
            *c += v;
        }
        counts[l] += 1;
    }
    for (c, n) in centroids.iter_mut().zip(counts) {
        c.iter_mut().for_each(|v| *v /= n as f32);
    }
    let correct = test
        .iter()
        .zip(test_labels)
        .filter(|(e, &l)| {
            let guess = usize::from(distance2(e, &centroids[1]) < distance2(e, &centroids[0]));
            guess == l
        })
        .count();
    correct as f64 / test.len() as f64
}

#[test]
fn se_r_separates_two_noise_colors() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(40, 1);
    let triplets = label_triplets(&labels, 320, 2);
    let model = train_fixed(&clips, &triplets, &tiny_config(0.5, 20, 3));
    let curve = &model.curve.epochs;
    assert_eq!(curve.len(), 20);
    assert!(curve.iter().all(|e| e.reconstruction > 0.0));
    assert!(
        curve[19].triplet < 0.5 * curve[0].triplet,
        "triplet loss did not fall: {curve:?}"
    );
    // Scored on clips the model never saw.
    let (held_out, held_labels) = two_terrains(40, 99);
    let accuracy = nearest_centroid_accuracy(
        &model.embed(&clips).unwrap(),
        &labels,
        &model.embed(&held_out).unwrap(),
        &held_labels,
    );
    eprintln!("held-out nearest-centroid accuracy {accuracy}");
    assert!(accuracy > 0.9, "held-out accuracy {accuracy}");
}

#[test]
fn the_same_seed_gives_the_same_weights() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(12, 5);
    let triplets = label_triplets(&labels, 48, 6);
    let config = tiny_config(0.5, 2, 7);
    let a = train_fixed(&clips, &triplets, &config);
    let b = train_fixed(&clips, &triplets, &config);
    let (va, vb) = (a.var_store().variables(), b.var_store().variables());
    assert_eq!(va.len(), vb.len());
    for (name, t) in &va {
        assert!(t.equal(&vb[name]), "{name} differs");
    }
    assert_eq!(a.curve, b.curve);
    // Another seed gives other weights (so the comparison above can fail).
    let c = train_fixed(&clips, &triplets, &tiny_config(0.5, 2, 8));
    let vc = c.var_store().variables();
    assert!(va.iter().any(|(name, t)| !t.equal(&vc[name])));
}

#[test]
fn a_saved_version_embeds_identically() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(10, 11);
    let triplets = label_triplets(&labels, 30, 12);
    let model = train_fixed(&clips, &triplets, &tiny_config(0.5, 2, 13));
    let dir = tempfile::tempdir().unwrap();
    let version = dir.path().join("v1");
    model.save(&version).unwrap();
    for file in ["weights.safetensors", "config.json", "curve.json"] {
        assert!(version.join(file).is_file(), "{file} missing");
    }
    let loaded = TrainedEmbedding::load(&version, Device::Cpu).unwrap();
    assert_eq!(loaded.config, model.config);
    assert_eq!(loaded.norm, model.norm);
    // JSON keeps the curve to within a unit in the last place.
    assert_eq!(loaded.curve.epochs.len(), model.curve.epochs.len());
    for (l, m) in loaded.curve.epochs.iter().zip(&model.curve.epochs) {
        assert_eq!(l.epoch, m.epoch);
        approx::assert_relative_eq!(l.total, m.total, max_relative = 1e-12);
        approx::assert_relative_eq!(l.triplet, m.triplet, max_relative = 1e-12);
        approx::assert_relative_eq!(l.reconstruction, m.reconstruction, max_relative = 1e-12);
    }
    let (before, after) = (model.embed(&clips).unwrap(), loaded.embed(&clips).unwrap());
    assert_eq!(before.len(), clips.len());
    assert_eq!(before[0].len(), 8);
    assert_eq!(before, after);
    // Eval mode: an embedding does not depend on the batch it is in (up to the summation
    // order of a different batch size).
    for (x, y) in model.embed(&clips[3..4]).unwrap()[0].iter().zip(&before[3]) {
        approx::assert_abs_diff_eq!(x, y, epsilon = 1e-5);
    }
    // On the unit sphere by default.
    for z in &before {
        let norm = z.iter().map(|v| v * v).sum::<f32>().sqrt();
        approx::assert_abs_diff_eq!(norm, 1.0, epsilon = 1e-5);
    }

    // A version saved before `l2_normalize` existed embedded raw outputs, and still does.
    let config_path = version.join("config.json");
    let mut saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&config_path).unwrap()).unwrap();
    saved["config"]["net"]
        .as_object_mut()
        .unwrap()
        .remove("l2_normalize");
    std::fs::write(&config_path, saved.to_string()).unwrap();
    let legacy = TrainedEmbedding::load(&version, Device::Cpu).unwrap();
    assert!(!legacy.config.net.l2_normalize);
    let raw = legacy.embed(&clips).unwrap();
    for (r, unit) in raw.iter().zip(&before) {
        let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        for (x, y) in r.iter().zip(unit) {
            approx::assert_abs_diff_eq!(x / norm, y, epsilon = 1e-4);
        }
    }
    assert!(raw.iter().any(|r| {
        let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        (norm - 1.0).abs() > 1e-3
    }));
}

#[test]
fn redrawn_triplets_change_every_epoch_and_train_like_fixed_ones() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(12, 41);
    let embeddings: Vec<Option<Vec<f32>>> = labels
        .iter()
        .enumerate()
        .map(|(i, &l)| Some(vec![l as f32 * 10.0 + (i % 5) as f32 * 0.1, 0.0]))
        .collect();
    let former = TripletFormer::new(
        &embeddings,
        None,
        TripletMechanism::NearestDifferentCluster,
        &KMeansParams::with_k(2),
    )
    .unwrap();
    assert_ne!(former.form(20, 7).unwrap(), former.form(20, 8).unwrap());
    let redrawn = EpochTriplets::Redrawn {
        former: &former,
        count: 20,
        seed: 7,
    };
    let fixed = former.form(20, 7).unwrap();
    let config = tiny_config(0.5, 3, 42);
    let a = train(&clips, redrawn, &config, Device::Cpu, &NoProgress).unwrap();
    let b = train_fixed(&clips, &fixed, &config);
    // Epoch 0 draws with the base seed, so both runs start alike and then part.
    approx::assert_relative_eq!(
        a.curve.epochs[0].total,
        b.curve.epochs[0].total,
        max_relative = 1e-9
    );
    assert_ne!(a.curve.epochs[2].total, b.curve.epochs[2].total);
}

#[test]
fn se_trains_without_a_decoder_and_the_autoencoder_without_triplets() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(8, 21);
    let triplets = label_triplets(&labels, 16, 22);
    let se = train_fixed(&clips, &triplets, &tiny_config(1.0, 2, 23));
    assert!(se.curve.epochs.iter().all(|e| e.reconstruction == 0.0));
    assert!(se.reconstruct(&clips).unwrap().is_none());
    let ae = train_fixed(&clips, &[], &tiny_config(0.0, 6, 24));
    let curve = &ae.curve.epochs;
    assert!(curve.iter().all(|e| e.triplet == 0.0));
    assert!(
        curve[5].reconstruction < curve[0].reconstruction,
        "{curve:?}"
    );
}

/// Mean squared reconstruction error of `clips` in the encoder's normalised input units
/// (the linear input view is the stored spectrogram, normalised by statistics fitted on
/// `fitted`, the training set, as training fits them).
fn reconstruction_error(
    model: &TrainedEmbedding,
    fitted: &[Spectrogram],
    clips: &[Spectrogram],
) -> f64 {
    let norm = NormStats::fit(fitted).unwrap();
    let decoded = model.reconstruct(clips).unwrap().unwrap();
    let decoded: Vec<f32> = decoded.flatten(0, -1).try_into().unwrap();
    let mut sum = 0.0f64;
    for (i, clip) in clips.iter().enumerate() {
        let mut x = clip.clone();
        norm.apply(&mut x);
        let out = &decoded[i * x.data.len()..(i + 1) * x.data.len()];
        sum += x
            .data
            .iter()
            .zip(out)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>();
    }
    sum / (clips.len() * clips[0].data.len()) as f64
}

#[test]
fn se_r_reconstructs_the_anchors_by_default_or_every_triplet_member() {
    tch::set_num_threads(1);
    // Anchors of one color; positives and negatives of the other.
    let (clips, labels) = two_terrains(16, 41);
    let of =
        |class: usize| -> Vec<usize> { (0..clips.len()).filter(|&i| labels[i] == class).collect() };
    let (anchors, others) = (of(0), of(1));
    let triplets: Vec<Triplet> = anchors
        .iter()
        .enumerate()
        .map(|(k, &a)| Triplet {
            anchor: a,
            positive: others[k],
            negative: others[(k + 1) % others.len()],
        })
        .collect();
    let pick =
        |idx: &[usize]| -> Vec<Spectrogram> { idx.iter().map(|&i| clips[i].clone()).collect() };
    let (anchor_clips, other_clips) = (pick(&anchors), pick(&others));
    let mut errors = Vec::new();
    for reconstruct in [Reconstruct::Anchors, Reconstruct::All] {
        let mut config = tiny_config(0.1, 40, 42);
        config.train.reconstruct = reconstruct;
        let model = train_fixed(&clips, &triplets, &config);
        errors.push([
            reconstruction_error(&model, &clips, &anchor_clips),
            reconstruction_error(&model, &clips, &other_clips),
        ]);
    }
    assert_eq!(TrainConfig::default().reconstruct, Reconstruct::Anchors);
    let [[anchors_only_a, anchors_only_o], [all_a, all_o]] = [errors[0], errors[1]];
    // Reconstructing only the anchors leaves the other color badly decoded; reconstructing
    // every member decodes both alike.
    assert!(anchors_only_o > 1.3 * anchors_only_a, "{errors:?}");
    assert!(all_o < 0.8 * anchors_only_o, "{errors:?}");
    assert!(all_o < 1.3 * all_a, "{errors:?}");
}

struct StopAfter {
    epochs: usize,
    seen: RefCell<Vec<EpochLoss>>,
    asked: Cell<usize>,
}

impl TrainProgress<EpochLoss> for StopAfter {
    fn epoch_done(&self, done: usize, epochs: usize, loss: &EpochLoss) {
        assert_eq!(epochs, 5);
        assert_eq!(done, loss.epoch + 1);
        self.seen.borrow_mut().push(loss.clone());
    }
    fn cancelled(&self) -> bool {
        self.asked.set(self.asked.get() + 1);
        self.seen.borrow().len() >= self.epochs
    }
}

#[test]
fn progress_is_told_per_epoch_and_can_cancel() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(6, 31);
    let triplets = label_triplets(&labels, 12, 32);
    let progress = StopAfter {
        epochs: 2,
        seen: RefCell::new(Vec::new()),
        asked: Cell::new(0),
    };
    let err = train(
        &clips,
        EpochTriplets::Fixed(&triplets),
        &tiny_config(0.5, 5, 33),
        Device::Cpu,
        &progress,
    )
    .unwrap_err();
    assert!(
        matches!(err, EmbeddingError::Cancelled { epoch: 2 }),
        "{err}"
    );
    assert_eq!(progress.seen.borrow().len(), 2);
    assert_eq!(progress.asked.get(), 3);
}

#[test]
fn bad_inputs_are_named() {
    let (clips, labels) = two_terrains(4, 41);
    let config = tiny_config(0.5, 1, 0);
    let err = train(
        &clips,
        EpochTriplets::Fixed(&[Triplet {
            anchor: 0,
            positive: 1,
            negative: 8,
        }]),
        &config,
        Device::Cpu,
        &NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            EmbeddingError::TripletIndex {
                triplet: 0,
                clip: 8,
                clips: 8
            }
        ),
        "{err}"
    );
    let err = train(
        &clips,
        EpochTriplets::Fixed(&[]),
        &config,
        Device::Cpu,
        &NoProgress,
    )
    .unwrap_err();
    assert!(matches!(err, EmbeddingError::NoTriplets), "{err}");
    let mut wrong = clips.clone();
    wrong[2].frames = 7;
    let triplets = label_triplets(&labels, 4, 42);
    let err = train(
        &wrong,
        EpochTriplets::Fixed(&triplets),
        &config,
        Device::Cpu,
        &NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            EmbeddingError::Shape {
                index: 2,
                frames: 7,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn spectrum_augmentation_is_seeded_and_applied_on_either_input() {
    tch::set_num_threads(1);
    let (clips, labels) = two_terrains(12, 51);
    let triplets = label_triplets(&labels, 48, 52);
    let run = |config: &EmbeddingConfig| {
        train(
            &clips,
            EpochTriplets::Fixed(&triplets),
            config,
            Device::Cpu,
            &NoProgress,
        )
    };
    // On by default.
    assert_eq!(TrainConfig::default().augment, SpectrumAugment::default());
    assert!(SpectrumAugment::default().is_active());
    let mut mel = tiny_config(0.5, 2, 53);
    mel.net.input = InputFeatures::Mel { bands: 8 };
    mel.train.augment = SpectrumAugment::none();
    let plain = run(&mel).unwrap();
    mel.train.augment = SpectrumAugment {
        frequency_scale: 1.25,
        gain_db: 6.0,
    };
    let (a, b) = (run(&mel).unwrap(), run(&mel).unwrap());
    assert_eq!(a.curve, b.curve, "augmented training is not deterministic");
    // The first batch's loss already differs: its inputs were scaled and shifted.
    assert_ne!(a.curve, plain.curve);
    // Inference sees the clips as they are, whatever the training views were.
    let again = a.embed(&clips[..2]).unwrap();
    assert_eq!(again, a.embed(&clips[..2]).unwrap());

    let mut linear = tiny_config(0.5, 2, 53);
    linear.train.augment = SpectrumAugment::none();
    let plain = run(&linear).unwrap();
    linear.train.augment = mel.train.augment.clone();
    assert_ne!(run(&linear).unwrap().curve, plain.curve);
    linear.train.augment.gain_db = -1.0;
    let err = run(&linear).unwrap_err();
    assert!(
        matches!(
            err,
            EmbeddingError::Config {
                field: "train.augment.gain_db",
                ..
            }
        ),
        "{err}"
    );
}

/// Records when each epoch ended.
struct EpochClock(RefCell<Vec<std::time::Instant>>);

impl TrainProgress<EpochLoss> for EpochClock {
    fn epoch_done(&self, _: usize, _: usize, _: &EpochLoss) {
        self.0.borrow_mut().push(std::time::Instant::now());
    }
    fn cancelled(&self) -> bool {
        false
    }
}

/// The speed figure of docs/embedding.md: SE-R at the default size (stored 513 × 42, channels
/// 16-32-64-128-128, embedding 128, batches of 32 triplets) on random spectrograms, torch
/// threads from `EMBED_BENCH_THREADS` (default 1), input from `EMBED_BENCH_INPUT` (`mel`, the
/// default 64 mel bands, or `linear`, all 513 bins). Run with
/// `cargo test --test embedding -- --ignored --nocapture`.
#[test]
#[ignore]
fn default_size_training_speed() {
    let threads = std::env::var("EMBED_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1);
    tch::set_num_threads(threads);
    let clips_n = 256;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let normal = Normal::new(0.0f32, 1.0).unwrap();
    let clips: Vec<Spectrogram> = (0..clips_n)
        .map(|_| Spectrogram {
            bands: 513,
            frames: 42,
            data: (0..513 * 42).map(|_| normal.sample(&mut rng)).collect(),
        })
        .collect();
    let labels: Vec<usize> = (0..clips_n).map(|i| i % 2).collect();
    let triplets = label_triplets(&labels, 256, 1);
    let linear = std::env::var("EMBED_BENCH_INPUT").is_ok_and(|v| v == "linear");
    let mut config = EmbeddingConfig {
        train: TrainConfig {
            epochs: if linear { 4 } else { 8 },
            ..TrainConfig::default()
        },
        ..EmbeddingConfig::default()
    };
    if linear {
        config.net.input = InputFeatures::Linear;
    }
    if let Some(b) = std::env::var("EMBED_BENCH_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        config.train.batch_size = b;
    }
    if let Some(m) = std::env::var("EMBED_BENCH_MEL")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        config.net.input = InputFeatures::Mel { bands: m };
    }
    if std::env::var("EMBED_BENCH_RECONSTRUCT").is_ok_and(|v| v == "all") {
        config.train.reconstruct = Reconstruct::All;
    }
    let input = format!(
        "{:?} batch {}, reconstructing {:?}",
        config.net.input, config.train.batch_size, config.train.reconstruct
    );
    let clock = EpochClock(RefCell::new(vec![std::time::Instant::now()]));
    train(
        &clips,
        EpochTriplets::Fixed(&triplets),
        &config,
        Device::Cpu,
        &clock,
    )
    .unwrap();
    let times = clock.0.borrow();
    // The first epoch includes allocator and kernel warm-up; the rest are steady.
    let rates: Vec<f64> = times
        .windows(2)
        .map(|w| triplets.len() as f64 / (w[1] - w[0]).as_secs_f64())
        .collect();
    eprintln!("SE-R {input}, {threads} thread(s): triplets/s per epoch {rates:.1?}");
}

//! The deep-clustering baselines on toy spectrograms (a tiny DEC, IDEC and DCEC run cluster
//! three well-separated "terrains"), and the clustering experiment's library path on a tiny
//! simulated drive with a tiny net: its clusters beat chance clearly and its assignments files
//! cover every clip.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tch::Device;
use terrasense::audio::Spectrogram;
use terrasense::embedding::{
    fine_tune, train, DeepClusteringConfig, DeepClusteringMethod, EmbeddingConfig, EmbeddingError,
    EpochTriplets, InputFeatures, NetConfig, NoProgress, SpectrumAugment, TrainConfig,
};
use terrasense::evaluate::metrics::score_clustering;
use terrasense::experiment::clustering::{self, ClusteringExperiment};
use terrasense::experiment::{read_assignments, DriveSpec};
use terrasense::vision::efficientnet::{weights_path, EfficientNetLite0, VisionError};

const BANDS: usize = 16;
const FRAMES: usize = 6;

/// Three classes of log spectra: flat, falling and rising with frequency, random loudness per
/// clip and unit noise per cell.
fn three_terrains(per_class: usize, seed: u64) -> (Vec<Spectrogram>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cell = Normal::new(0.0f32, 0.3).unwrap();
    let gain = Normal::new(0.0f32, 0.5).unwrap();
    let mut clips = Vec::new();
    let mut labels = Vec::new();
    for i in 0..3 * per_class {
        let class = i % 3;
        let slope = [0.0, -0.6, 0.6][class];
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

fn autoencoder_config(embedding_dim: i64, beta: f64) -> EmbeddingConfig {
    EmbeddingConfig {
        net: NetConfig {
            bands: BANDS,
            frames: FRAMES,
            input: InputFeatures::Linear,
            channels: vec![4, 8],
            embedding_dim,
            // The autoencoder baselines embed without normalising (as the experiment's do).
            l2_normalize: beta > 0.0,
        },
        train: TrainConfig {
            epochs: 15,
            batch_size: 16,
            beta,
            seed: 5,
            // Pretrained as the clustering experiment pretrains the baselines: as their methods
            // define them, without the spectrum augmentation.
            augment: SpectrumAugment::none(),
            ..TrainConfig::default()
        },
    }
}

fn tiny_tuning(method: DeepClusteringMethod) -> DeepClusteringConfig {
    DeepClusteringConfig {
        update_interval: 10,
        max_iterations: 60,
        batch_size: 32,
        ..DeepClusteringConfig::for_method(method, 3, 7)
    }
}

#[test]
fn tiny_dec_idec_and_dcec_cluster_separable_toy_data() {
    tch::set_num_threads(1);
    let (clips, labels) = three_terrains(30, 1);
    for method in [
        DeepClusteringMethod::Dec,
        DeepClusteringMethod::Idec,
        DeepClusteringMethod::Dcec,
    ] {
        let config = autoencoder_config(method.embedding_dim(8), 0.0);
        let pretrained = train(
            &clips,
            EpochTriplets::Fixed(&[]),
            &config,
            Device::Cpu,
            &NoProgress,
        )
        .unwrap();
        let tuned = fine_tune(pretrained, &clips, &tiny_tuning(method)).unwrap();
        let scores = score_clustering(&tuned.assignments, &labels, 3).unwrap();
        assert!(
            scores.accuracy >= 0.9,
            "{}: accuracy {} after {} iterations",
            method.name(),
            scores.accuracy,
            tuned.iterations
        );
        assert!(!tuned.updates.is_empty());
        assert_eq!(tuned.centres.len(), 3);
        // The learned centres assign the clips as the fine-tuning ended.
        assert_eq!(tuned.assign(&clips).unwrap(), tuned.assignments);
    }
}

#[test]
fn idec_refuses_an_encoder_without_decoder() {
    let (clips, _) = three_terrains(4, 2);
    let mut config = autoencoder_config(4, 1.0);
    config.train.epochs = 1;
    let triplets = vec![terrasense::embedding::Triplet {
        anchor: 0,
        positive: 3,
        negative: 1,
    }];
    let se = train(
        &clips,
        EpochTriplets::Fixed(&triplets),
        &config,
        Device::Cpu,
        &NoProgress,
    )
    .unwrap();
    let err = fine_tune(se, &clips, &tiny_tuning(DeepClusteringMethod::Idec)).unwrap_err();
    assert!(
        matches!(
            err,
            EmbeddingError::Config {
                field: "train.beta",
                ..
            }
        ),
        "{err}"
    );
}

/// The test fails, naming the file, when the ImageNet weights are absent.
fn require_efficientnet() {
    match EfficientNetLite0::load(weights_path(), Device::Cpu) {
        Ok(_) => {}
        Err(e @ VisionError::WeightsMissing { .. }) => {
            panic!("{e}: the ImageNet weights are this test's prerequisite; `make setup` installs them")
        }
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn experiment_on_a_tiny_drive_beats_chance_and_writes_assignments() {
    require_efficientnet();
    tch::set_num_threads(1);
    let work = tempfile::tempdir().unwrap();
    let mut exp = ClusteringExperiment::quick(work.path().to_path_buf());
    exp.ablation = false;
    exp.triplet_fractions = vec![1.0];
    exp.snr_db = Vec::new();
    let held_out = DriveSpec {
        condition: terrasense::simulate::Condition::Dusk,
        ..DriveSpec::day(7, 0.5)
    };
    exp.label_drives = vec![held_out];
    let mut checkpoints = 0;
    let report = clustering::run(&exp, &mut |_| checkpoints += 1).unwrap();
    assert!(checkpoints >= 2);
    let (_, scored, majority) = report.drives[0];
    assert!(scored > 50, "{scored} scored clips");
    let score = |method: &str| {
        report
            .runs
            .iter()
            .find(|r| r.method == method)
            .unwrap()
            .score
    };
    // Chance: one cluster for everything scores the majority share and NMI 0.
    for method in ["SE-R", "SE", "image k-means"] {
        let s = score(method);
        assert!(
            s.accuracy > majority + 0.08 && s.nmi > 0.3,
            "{method}: {s:?}, majority share {majority}"
        );
    }
    // Every clip of the training and the held-out drive has an SE-R and a DEC cluster entry.
    for path in &report.assignments_written {
        assert!(path.is_file(), "{}", path.display());
    }
    let drives_dir = work.path().join("drives");
    for entry in std::fs::read_dir(&drives_dir).unwrap() {
        let dir = entry.unwrap().path();
        let drive = terrasense::experiment::PreparedDrive {
            spec: DriveSpec::day(0, 1.0),
            dir,
        };
        for method in ["se-r", "dec"] {
            let assignments = read_assignments(&drive, method).unwrap();
            assert!(!assignments.is_empty());
            assert!(assignments
                .iter()
                .filter_map(|a| a.cluster)
                .all(|c| c < exp.k));
        }
    }
    let md = report.to_markdown(&exp, "test", 0.0);
    assert!(md.contains("| SE-R |"), "{md}");
}

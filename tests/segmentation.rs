//! The segmentation stage end to end on a tiny simulated drive: weak labels from the clips'
//! true classes, a short training run whose masks beat chance (on the path pixels it was
//! labelled on and on every visible pixel, most of which carry no label), and a saved
//! and reloaded model giving identical masks. Needs the ImageNet weights (`make setup`);
//! fails, naming the file, without them.

use std::sync::Arc;

use image::RgbImage;
use tch::Device;
use terrasense::device::Precision;
use terrasense::experiment::{prepare_drive, DriveSpec, PreparedDrive};
use terrasense::preprocess::PreprocessParams;
use terrasense::segmentation::{
    mask_png, train, weak_label_image, AugmentConfig, ClipClusters, Lineage, NoProgress,
    PseudoLabels, SegNetConfig, SegSample, SegmentationConfig, SegmentationError,
    SegmentationModel, SelfTraining, TrainConfig, IGNORE,
};
use terrasense::simulate::gt::GroundTruth;
use terrasense::vision::efficientnet::weights_path;
use terrasense::vision::{BevImage, ColorGains, GroundColor, LinearRgb};

fn drive(seed: u64) -> PreparedDrive {
    let work = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("segmentation");
    prepare_drive(
        &work,
        &DriveSpec::day(seed, 0.5),
        &PreprocessParams::default(),
        Device::Cpu,
    )
    .expect("drive")
}

/// (sample, dense truth) per kept frame, labelled with the clips' true classes.
fn samples(drive: &PreparedDrive) -> Vec<(SegSample, Vec<u8>)> {
    let artifacts = drive.artifacts().unwrap();
    let gt = GroundTruth::load(&drive.gt_dir()).unwrap();
    let clusters = ClipClusters::from_pairs(
        gt.clips
            .iter()
            .map(|c| (c.clip_index, Some(c.class as usize))),
    );
    let visible: Arc<[bool]> = image::open(artifacts.root.join("visibility.png"))
        .unwrap()
        .into_luma8()
        .pixels()
        .map(|p| p.0[0] > 0)
        .collect();
    artifacts
        .frames
        .iter()
        .filter(|f| f.kept)
        .map(|f| {
            let image = image::open(artifacts.bev_path(f.index))
                .unwrap()
                .into_rgb8();
            let labels = weak_label_image(&artifacts.labels(f.index).unwrap(), &clusters);
            let truth = gt.mask(f.index).unwrap().unwrap();
            (
                SegSample {
                    image,
                    labels,
                    visible: visible.clone(),
                    recording: 0,
                    pose: None,
                },
                truth,
            )
        })
        .collect()
}

/// libtorch seeds new networks from one process-wide generator: tests that build networks
/// hold this lock, so the training test's seeded run is not drawn from by a test beside it.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn torch_rng() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|p| p.into_inner())
}

/// A missing prerequisite is a test failure, never a silent pass.
fn require_weights() {
    assert!(
        weights_path().is_file(),
        "no ImageNet weights at {}: `make setup` installs them",
        weights_path().display()
    );
}

fn accuracy(model: &SegmentationModel, data: &[(SegSample, Vec<u8>)]) -> (f64, f64) {
    let (mut correct, mut total) = (0u64, 0u64);
    let mut counts = [0u64; 256];
    for (s, truth) in data {
        let p = model.predict(&s.image, &s.visible).unwrap();
        for (&c, &t) in p.classes.iter().zip(truth) {
            if t == IGNORE || c == IGNORE {
                continue;
            }
            total += 1;
            correct += (c == t) as u64;
            counts[t as usize] += 1;
        }
    }
    let majority = *counts.iter().max().unwrap() as f64 / total as f64;
    (correct as f64 / total as f64, majority)
}

/// Accuracy on the weakly labelled (path) pixels, and the majority label's share there.
fn path_accuracy(model: &SegmentationModel, data: &[(SegSample, Vec<u8>)]) -> (f64, f64) {
    let (mut correct, mut total) = (0u64, 0u64);
    let mut counts = [0u64; 256];
    for (s, _) in data {
        let p = model.predict(&s.image, &s.visible).unwrap();
        for (&c, &l) in p.classes.iter().zip(&s.labels) {
            if l != IGNORE {
                total += 1;
                correct += (c == l) as u64;
                counts[l as usize] += 1;
            }
        }
    }
    let majority = *counts.iter().max().unwrap() as f64 / total as f64;
    (correct as f64 / total as f64, majority)
}

#[test]
fn a_short_training_on_weak_labels_beats_chance_and_reloads_identically() {
    require_weights();
    tch::set_num_threads(1);
    let _rng = torch_rng();
    let train_data = samples(&drive(11));
    // Tiny drives see few classes, and another drive may see others: the masks are scored on
    // every visible pixel of the training drive's frames, of which the weak labels cover only
    // the path (the rest is what the network must generalise to).
    let test_data = train_data.clone();
    let labelled: usize = train_data
        .iter()
        .map(|(s, _)| s.labels.iter().filter(|&&l| l != IGNORE).count())
        .sum();
    assert!(labelled > 10_000, "{labelled} labelled pixels");
    let config = SegmentationConfig {
        net: SegNetConfig {
            num_classes: 5,
            decoder_channels: 32,
            skip_channels: 16,
            ..SegNetConfig::default()
        },
        train: TrainConfig {
            epochs: 5,
            batch_size: 4,
            seed: 5,
            frozen_blocks: 3,
            augment: AugmentConfig {
                crop_side: Some(112),
                ..AugmentConfig::default()
            },
            self_training: SelfTraining {
                epochs: 1,
                min_confidence: 0.6,
                // The frames here have no poses: each frame's own confident predictions.
                labels: PseudoLabels::Confident,
            },
            ..TrainConfig::default()
        },
        class_weights: Vec::new(),
        lineage: Lineage {
            labels: "ground-truth".into(),
            parent: None,
        },
        color_reference: None,
        class_colors: None,
    };
    let train_samples: Vec<SegSample> = train_data.iter().map(|(s, _)| s.clone()).collect();
    let started = std::time::Instant::now();
    let model = train(&train_samples, &config, None, Device::Cpu, &NoProgress).unwrap();
    eprintln!(
        "trained {} frames x {} epochs in {:.1} s; losses {:?}",
        train_samples.len(),
        config.train.epochs,
        started.elapsed().as_secs_f64(),
        model
            .curve
            .epochs
            .iter()
            .map(|e| e.loss)
            .collect::<Vec<_>>()
    );
    assert_eq!(model.config.class_weights.len(), 5);
    // The self-training epoch follows the five on the weak labels and sees more labelled
    // pixels: the path's plus the confident predictions off it.
    let curve = &model.curve.epochs;
    assert_eq!(curve.len(), 6);
    let weak_pixels = curve[4].labelled_pixels;
    assert!(
        curve[5].labelled_pixels as f64 > 1.3 * weak_pixels as f64,
        "self-training saw {} labelled pixels, the weak epochs {weak_pixels}",
        curve[5].labelled_pixels
    );
    let (path_acc, path_majority) = path_accuracy(&model, &train_data);
    eprintln!("path-pixel accuracy {path_acc:.3}, majority label share {path_majority:.3}");
    assert!(
        path_acc > path_majority + 0.1,
        "path accuracy {path_acc:.3}, chance {path_majority:.3}"
    );
    let (acc, majority) = accuracy(&model, &test_data);
    eprintln!("dense pixel accuracy {acc:.3}, majority class share {majority:.3}");
    assert!(
        acc > majority + 0.1,
        "accuracy {acc:.3}, chance {majority:.3}"
    );

    // Saved and reloaded: identical masks.
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let reloaded = SegmentationModel::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(reloaded.config, model.config);
    for (s, _) in test_data.iter().take(3) {
        let a = model.predict(&s.image, &s.visible).unwrap();
        let b = reloaded.predict(&s.image, &s.visible).unwrap();
        assert_eq!(a.classes, b.classes);
        assert_eq!(mask_png(&a).unwrap(), mask_png(&b).unwrap());
        // 255 exactly where the camera does not see the ground.
        for (c, v) in a.classes.iter().zip(s.visible.iter()) {
            assert_eq!(*c == IGNORE, !*v);
        }
    }

    // bf16 inference (the default on CPUs with native bf16) masks as the f32 model does
    // wherever the f32 model is sure; where it is not (this model trained for seconds), bf16's
    // rounding flips near ties. Such a copy is never saved as a model version.
    let bf16 = SegmentationModel::load(dir.path(), Device::Cpu)
        .unwrap()
        .in_precision(Precision::Bf16);
    assert_eq!(bf16.precision(), Precision::Bf16);
    let (mut same, mut seen, mut sure_same, mut sure) = (0usize, 0usize, 0usize, 0usize);
    for (s, _) in &test_data {
        let a = model.predict(&s.image, &s.visible).unwrap();
        let b = bf16.predict(&s.image, &s.visible).unwrap();
        for ((x, y), q) in a.classes.iter().zip(&b.classes).zip(&a.confidence) {
            if *x == IGNORE {
                continue;
            }
            seen += 1;
            same += usize::from(x == y);
            if *q >= 0.8 {
                sure += 1;
                sure_same += usize::from(x == y);
            }
        }
    }
    let agreement = same as f64 / seen as f64;
    let sure_agreement = sure_same as f64 / sure.max(1) as f64;
    eprintln!(
        "bf16 masks agree with f32 on {agreement:.4} of seen pixels, {sure_agreement:.4} of \
         the {sure} where f32 is at least 0.8 sure"
    );
    assert!(agreement > 0.9, "bf16 agreement {agreement:.4}");
    assert!(
        sure > 0 && sure_agreement > 0.995,
        "bf16 agreement where sure {sure_agreement:.4}"
    );
    assert!(matches!(
        bf16.save(tempfile::tempdir().unwrap().path()),
        Err(SegmentationError::InferenceOnly)
    ));

    // Color constancy: the reference is the mean ground color of the training frames, and a
    // recording under light three to five times dimmer and warmer is scaled back to it, so
    // its masks are closer to the day frames' masks than the dim frames' are.
    let mut day_color = GroundColor::default();
    for s in &train_samples {
        day_color.add(&s.image, &s.visible);
    }
    assert_eq!(model.config.color_reference, day_color.mean());
    let dimming = [0.33f32, 0.25, 0.2];
    let dim = ColorGains::toward(LinearRgb(dimming), LinearRgb([1.0; 3]));
    let dusk: Vec<RgbImage> = test_data
        .iter()
        .map(|(s, _)| dim.applied(&s.image))
        .collect();
    let mut dusk_color = GroundColor::default();
    for (image, (s, _)) in dusk.iter().zip(&test_data) {
        dusk_color.add(image, &s.visible);
    }
    let gains = model.color_gains(&dusk_color);
    for (g, d) in gains.gains().iter().zip(dimming) {
        assert!((g * d - 1.0).abs() < 0.05, "gain {g} for dimming {d}");
    }
    // Class by class (what the service serves): each class's training color against its
    // color in the dim frames' predictions, so the estimate does not lean on the mix.
    let classes_seen = model
        .config
        .class_colors
        .as_ref()
        .expect("color constancy keeps the classes' colors")
        .iter()
        .filter(|c| c.is_some())
        .count();
    assert!(classes_seen >= 2, "{:?}", model.config.class_colors);
    let dusk_sample: Vec<BevImage> = dusk
        .iter()
        .zip(&test_data)
        .map(|(image, (s, _))| BevImage {
            rgb: image.clone(),
            visible: s.visible.to_vec(),
        })
        .collect();
    let served_gains = model.recording_gains(&dusk_sample).unwrap();
    for (g, d) in served_gains.gains().iter().zip(dimming) {
        assert!((g * d - 1.0).abs() < 0.15, "class gain {g} for dimming {d}");
    }
    let agreement = |scale: ColorGains| {
        let (mut same, mut seen) = (0usize, 0usize);
        for (image, (s, _)) in dusk.iter().zip(&test_data).take(6) {
            let day = model.predict(&s.image, &s.visible).unwrap().classes;
            let other = model
                .predict(&scale.applied(image), &s.visible)
                .unwrap()
                .classes;
            for ((a, b), v) in day.iter().zip(&other).zip(s.visible.iter()) {
                seen += *v as usize;
                same += (*v && a == b) as usize;
            }
        }
        same as f64 / seen as f64
    };
    let (served, as_recorded) = (agreement(gains), agreement(ColorGains::IDENTITY));
    eprintln!(
        "gains {:?}; dusk masks agree with the day masks on {served:.3} of the pixels scaled \
         back, on {as_recorded:.3} as recorded",
        gains.gains()
    );
    // Not all agree (0.82 against 0.72 as recorded here): the dim frames lost detail to 8-bit
    // quantisation, and this tiny net is fragile.
    assert!(
        served > as_recorded,
        "dusk masks agree with the day masks on {served:.3} scaled back, {as_recorded:.3} as recorded"
    );

    // Fine-tuning starts from the given model: one epoch at a tiny learning rate stays close.
    // Its frames come from a dim recording of their own; the parent's reference is kept.
    let dim_samples: Vec<SegSample> = train_samples[..8]
        .iter()
        .map(|s| SegSample {
            image: dim.applied(&s.image),
            recording: 1,
            pose: None,
            ..s.clone()
        })
        .collect();
    let tuned_config = SegmentationConfig {
        train: TrainConfig {
            epochs: 1,
            lr: 1e-7,
            ..config.train.clone()
        },
        ..config.clone()
    };
    let tuned = train(
        &dim_samples,
        &tuned_config,
        Some(&model),
        Device::Cpu,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(tuned.config.color_reference, model.config.color_reference);
    assert_eq!(tuned.config.class_colors, model.config.class_colors);
    let (tuned_acc, _) = accuracy(&tuned, &test_data[..4]);
    let (base_acc, _) = accuracy(&model, &test_data[..4]);
    assert!(
        (tuned_acc - base_acc).abs() < 0.1,
        "{tuned_acc} vs {base_acc}"
    );
}

#[test]
fn an_untrained_model_masks_any_size_and_marks_unseen_pixels() {
    let model = {
        let _rng = torch_rng();
        SegmentationModel::untrained(&SegNetConfig::default(), None, 1, Device::Cpu).unwrap()
    };
    let image = image::RgbImage::from_pixel(37, 23, image::Rgb([90, 120, 60]));
    let mut visible = vec![true; 37 * 23];
    visible[..37].iter_mut().for_each(|v| *v = false);
    let p = model.predict(&image, &visible).unwrap();
    assert_eq!((p.width, p.height), (37, 23));
    assert!(p.classes[..37].iter().all(|&c| c == IGNORE));
    assert!(p.classes[37..].iter().all(|&c| c < 5));
    assert!(p.confidence[37..].iter().all(|&c| (0.2..=1.0).contains(&c)));
    let err = model.predict(&image, &visible[1..]).unwrap_err();
    assert!(err.to_string().contains("visibility"), "{err}");
}

#[test]
fn a_model_saved_before_color_constancy_loads_without_it() {
    let model = {
        let _rng = torch_rng();
        SegmentationModel::untrained(&SegNetConfig::default(), None, 1, Device::Cpu).unwrap()
    };
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let path = dir.path().join("config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(config
        .as_object_mut()
        .unwrap()
        .remove("color_reference")
        .is_some());
    std::fs::write(&path, config.to_string()).unwrap();
    let loaded = SegmentationModel::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(loaded.config.color_reference, None);
    assert!(!loaded.uses_color_constancy());
    let mut dim = GroundColor::default();
    dim.add(
        &RgbImage::from_pixel(2, 2, image::Rgb([20, 20, 20])),
        &[true; 4],
    );
    assert!(loaded.color_gains(&dim).is_identity());
}

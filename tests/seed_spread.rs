//! `experiment seg-seeds` on a tiny drive: one row per architecture, seed and served weights,
//! the last iterate and the weight average of one run told apart, every score a fraction, each
//! architecture's size and speed, and the report written. Needs the ImageNet weights
//! (`make setup`); fails without them.

use tch::Device;
use terrasense::experiment::perspective::View;
use terrasense::experiment::seed_spread::{self, SeedSpreadConfig, SpreadLabels, Weights};
use terrasense::segmentation::{Architecture, PseudoLabels, TrainConfig};
use terrasense::vision::efficientnet::weights_path;

/// One epoch on true clip labels of a half-minute drive (world 211, held out 212).
/// Each test prepares its drives in a folder of its own (`work`): tests run at once, and
/// two preparing one drive in one folder would write the same files together.
fn tiny_config(out: &std::path::Path, work: &str) -> SeedSpreadConfig {
    assert!(
        weights_path().is_file(),
        "no ImageNet weights at {}: `make setup` installs them",
        weights_path().display()
    );
    tch::set_num_threads(1);
    let mut train = TrainConfig {
        epochs: 1,
        ..TrainConfig::default()
    };
    train.self_training.epochs = 0;
    SeedSpreadConfig {
        work_dir: std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(work),
        out: out.join("seg-seeds.md"),
        minutes: 0.5,
        seed: 211,
        held_out_seed: 212,
        labels: SpreadLabels::TrueClips,
        seg_seeds: vec![0, 1],
        architectures: vec![Architecture::SkipDecoder, Architecture::FastScnn],
        views: vec![View::Bev],
        train,
        eval_stride: 4,
        device: Device::Cpu,
        command: "test".into(),
    }
}

#[test]
fn seed_spread_scores_both_weights_of_every_seed_and_writes_its_report() {
    let out = tempfile::tempdir().unwrap();
    let config = tiny_config(out.path(), "seed-spread");
    let report = seed_spread::run(&config, &|line| eprintln!("{line}")).unwrap();

    let weights: Vec<(Architecture, u64, Weights)> = report
        .rows
        .iter()
        .map(|r| (r.architecture, r.seg_seed, r.weights))
        .collect();
    let mut expected = Vec::new();
    for architecture in [Architecture::SkipDecoder, Architecture::FastScnn] {
        for seed in [0, 1] {
            for weights in [Weights::LastIterate, Weights::Average] {
                expected.push((architecture, seed, weights));
            }
        }
    }
    assert_eq!(weights, expected);
    // Fast-SCNN is the small one: about 1.2 M parameters against the encoder's 3.4 M and more.
    let costs: Vec<(Architecture, usize)> = report
        .costs
        .iter()
        .map(|c| (c.architecture, c.parameters))
        .collect();
    assert_eq!(costs.len(), 2, "{costs:?}");
    assert_eq!(costs[0].0, Architecture::SkipDecoder);
    assert_eq!(costs[1].0, Architecture::FastScnn);
    assert!(costs[1].1 < costs[0].1 / 2, "{costs:?}");
    assert!(report
        .costs
        .iter()
        .all(|c| c.inference_ms > 0.0 && c.inference_ms.is_finite()));
    for row in &report.rows {
        let s = &row.scores;
        for scores in [
            &s.day,
            &s.day_gray_world,
            &s.day_as_recorded,
            &s.dusk,
            &s.dusk_gray_world,
            &s.dusk_as_recorded,
        ] {
            assert!((0.0..=1.0).contains(&scores.miou), "{row:?}");
            assert!(scores.masks > 0);
        }
        // The held-out day and dusk drives are one world and path under two lights, so the
        // ratio of their gains is the simulator's ratio of the lights (day 3.0 / 3.0 / 2.9
        // over dusk 1.05 / 0.78 / 0.70, src/simulate/render.rs), whatever the training
        // drive's own light.
        let [day, dusk] = row.served_gains;
        for (c, light) in [3.0 / 1.05, 3.0 / 0.78, 2.9 / 0.70].into_iter().enumerate() {
            let ratio = dusk[c] / day[c];
            assert!(
                (ratio / light - 1.0).abs() < 0.1,
                "{row:?}: channel {c} {ratio} for {light}"
            );
        }
    }
    // The two models of one run differ (the average is not the last iterate), and the
    // seeds are different runs.
    assert_ne!(
        report.rows[0].scores.day.confusion,
        report.rows[1].scores.day.confusion
    );
    assert_ne!(
        report.rows[0].scores.day.confusion,
        report.rows[2].scores.day.confusion
    );
    let md = std::fs::read_to_string(&config.out).unwrap();
    for section in [
        "## Segmentation architectures",
        "Fast-SCNN (from scratch)",
        "## Held-out day recall per class",
        "## Held-out mIoU (%) per segmentation seed",
        "## Over the seeds",
        "## Color gains per channel",
    ] {
        assert!(md.contains(section), "{section} missing:\n{md}");
    }
    assert!(config.out.with_extension("json").is_file());
}

#[test]
fn the_perspective_view_trains_on_camera_frames_and_is_scored_on_the_same_cells() {
    let out = tempfile::tempdir().unwrap();
    let config = SeedSpreadConfig {
        seg_seeds: vec![0],
        architectures: vec![Architecture::SkipDecoder],
        views: vec![View::Bev, View::Perspective],
        ..tiny_config(out.path(), "seed-spread-perspective")
    };
    let report = seed_spread::run(&config, &|line| eprintln!("{line}")).unwrap();
    let views: Vec<(View, Weights)> = report.rows.iter().map(|r| (r.view, r.weights)).collect();
    assert_eq!(
        views,
        [
            (View::Bev, Weights::LastIterate),
            (View::Bev, Weights::Average),
            (View::Perspective, Weights::LastIterate),
            (View::Perspective, Weights::Average),
        ]
    );
    // Both views are scored in the BEV grid, on the same frames and nearly the same cells
    // (a perspective pixel may hold no visible cell's centre at the grid's edge).
    let (bev, perspective) = (&report.rows[1].scores.day, &report.rows[3].scores.day);
    assert_eq!(bev.masks, perspective.masks);
    let cells = |s: &terrasense::evaluate::metrics::SegmentationScores| -> u64 {
        s.confusion.iter().flatten().sum()
    };
    assert!(
        cells(perspective) as f64 > 0.98 * cells(bev) as f64,
        "{} of {} cells scored",
        cells(perspective),
        cells(bev)
    );
    assert!((0.0..=1.0).contains(&perspective.miou));
    assert_ne!(bev.confusion, perspective.confusion);
    // The perspective net sees 320 x 240 pixels against the grid's 200 x 200.
    assert_eq!(report.costs.len(), 2);
    assert_eq!(report.costs[1].view, View::Perspective);
    let md = std::fs::read_to_string(&config.out).unwrap();
    for section in [
        "## Perspective vs bird's-eye view",
        "EfficientNet-Lite0 + skip decoder (default), perspective",
        "Perspective view: each camera frame downscaled by 2",
    ] {
        assert!(md.contains(section), "{section} missing:\n{md}");
    }

    // Map self-training fuses BEV masks into a map: no perspective run may ask for it.
    let mut map_labels = SeedSpreadConfig {
        views: vec![View::Perspective],
        ..config
    };
    map_labels.train.self_training.epochs = 1;
    map_labels.train.self_training.labels = PseudoLabels::Map;
    let refused = seed_spread::run(&map_labels, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(refused.contains("--self-training-epochs 0"), "{refused}");
}

//! The ladder's library path on a tiny drive with tiny epochs: every rung is scored, the report
//! has its sections, and the rungs that are ground truth behave as ground truth must (the true
//! map's routes are the optimum, the true masks' map beats the learned one, dense supervision
//! is its own ceiling), and the masks are scored at dusk too. Needs the ImageNet weights (`make setup`); fails without them.

use tch::Device;
use terrasense::experiment::ladder::{self, LadderConfig, Rung, MAP_VARIANTS};
use terrasense::vision::efficientnet::weights_path;

#[test]
fn the_ladder_on_a_tiny_drive_scores_every_rung_and_writes_its_report() {
    // A missing prerequisite is a test failure, never a silent pass.
    assert!(
        weights_path().is_file(),
        "no ImageNet weights at {}: `make setup` installs them",
        weights_path().display()
    );
    tch::set_num_threads(1);
    let work = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("ladder");
    let out = tempfile::tempdir().unwrap();
    let mut config = LadderConfig::new(work, out.path().join("results").join("ladder.md"));
    config.minutes = 0.5;
    config.seeds = vec![201];
    config.held_out_seed = 204;
    config.embedding.train.epochs = 2;
    config.segmentation.epochs = 1;
    config.segmentation.self_training.epochs = 1;
    config.route_pairs = 4;
    config.eval_stride = 3;
    config.device = Device::Cpu;
    config.command = "test".into();
    let report = ladder::run(&config, &|line| eprintln!("{line}")).unwrap();

    assert_eq!(report.seeds.len(), 1);
    let seed = &report.seeds[0];
    assert_eq!(seed.pairs, 4, "a 30-second drive has room for 4 pairs");
    let rung = |r| seed.rung(r).unwrap();

    // The true map's routes are the optimum on the true map.
    let truth = rung(Rung::TrueMap).routes.as_ref().unwrap();
    assert_eq!(truth.failed, 0);
    for ratio in &truth.ratios {
        let ratio = ratio.unwrap();
        assert!((ratio - 1.0).abs() < 1e-9, "{ratio}");
    }
    // ... so they are never dearer than the shortest route; nor is the shortest route itself.
    assert_eq!(truth.dearer_than_shortest, Some(0.0));
    let shortest = rung(Rung::Shortest).routes.as_ref().unwrap();
    assert_eq!(shortest.dearer_than_shortest, Some(0.0));
    assert!(shortest.worst_ratio.unwrap() >= 1.0 - 1e-9);
    let map = rung(Rung::TrueMap).map.as_ref().unwrap();
    assert_eq!((map.accuracy, map.coverage), (1.0, 1.0));
    // Within the mapped area the true map is the optimum there too, and every rung's route
    // stays on that area (none fails for leaving it).
    let known = rung(Rung::TrueMap).routes_known.as_ref().unwrap();
    for ratio in &known.ratios {
        let ratio = ratio.unwrap();
        assert!((ratio - 1.0).abs() < 1e-9, "{ratio}");
    }
    for r in [Rung::Learned, Rung::TrueClipClasses, Rung::TrueMasks] {
        assert_eq!(rung(r).routes_known.as_ref().unwrap().failed, 0, "{r:?}");
    }
    // Every fusion variant's map of the same masks is scored beside the configured one; on
    // the true masks (confidence 1 everywhere) confidence fusion is majority fusion.
    for r in [Rung::Learned, Rung::TrueClipClasses, Rung::TrueMasks] {
        assert_eq!(rung(r).map_by_fusion.len(), MAP_VARIANTS.len(), "{r:?}");
    }
    let by_fusion = &rung(Rung::TrueMasks).map_by_fusion;
    assert_eq!(by_fusion[0], by_fusion[2]);
    assert_eq!(by_fusion[1], by_fusion[3]);

    // The true masks' map only suffers the SLAM noise of the poses: far better than masks
    // learned in one epoch, and it knows a sliver of the world.
    let masks = rung(Rung::TrueMasks).map.as_ref().unwrap();
    let learned = rung(Rung::Learned).map.as_ref().unwrap();
    assert!(masks.accuracy > 0.85, "{masks:?}");
    assert!(
        masks.accuracy > learned.accuracy,
        "{masks:?} vs {learned:?}"
    );
    assert!(masks.coverage > 0.0 && masks.coverage < 0.5, "{masks:?}");

    // True clip classes score perfectly as clusters; dense supervision is its own ceiling.
    let true_clips = rung(Rung::TrueClipClasses).clips.as_ref().unwrap();
    assert_eq!((true_clips.accuracy, true_clips.nmi), (1.0, 1.0));
    assert_eq!(rung(Rung::DenseSupervised).of_dense, Some(1.0));
    let learned_clips = rung(Rung::Learned).clips.as_ref().unwrap();
    assert!(learned_clips.accuracy > 0.0 && learned_clips.accuracy <= 1.0);
    assert_eq!(seed.cluster_names.len(), config.k);
    for r in [Rung::Learned, Rung::TrueClipClasses, Rung::DenseSupervised] {
        let seg = rung(r).segmentation.as_ref().unwrap();
        assert!(seg.pixels > 0, "{r:?}");
        assert!(rung(r).of_dense.is_some(), "{r:?}");
        // The same held-out world and path at dusk: as many frames, other light.
        let dusk = rung(r).dusk_segmentation.as_ref().unwrap();
        assert_eq!(dusk.pixels, seg.pixels, "{r:?}");
    }
    assert!(report
        .held_out_dusk
        .as_deref()
        .unwrap()
        .starts_with("dusk-s204"));

    let md = std::fs::read_to_string(&config.out).unwrap();
    for needle in [
        "Written by `test`",
        "## Summary",
        "## Against the targets of issue 11",
        "## Map accuracy by fusion",
        "| confidence, range 1.5 m |",
        "## Seed 201",
        Rung::Learned.label(),
        Rung::TrueMasks.label(),
        Rung::Shortest.label(),
        "| grass |",
        "| SE-R training |",
        "| held-out dusk mIoU, no adaptation (%) |",
        "(ceiling), dusk |",
    ] {
        assert!(md.contains(needle), "{needle:?} missing from\n{md}");
    }
}

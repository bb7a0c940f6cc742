//! Preprocessing against the simulator's ground truth (issue 4): BEV warping puts each
//! class where the dense mask says, and clip patches sit on ground of the clip's class.

use std::path::Path;

use terrasense::geometry::BevCell;
use terrasense::preprocess::{
    preprocess, Artifacts, FrameFile, PreprocessParams, RecordingInput, Silent,
};
use terrasense::recording::Manifest;
use terrasense::simulate::gt::{dense_mask, GroundTruth, CONTRACT_BEV, UNSEEN};
use terrasense::simulate::render::{fields_for, render_frame, RenderSetup, Shading};
use terrasense::simulate::{self, drive, world, Condition, SimParams};
use terrasense::vision::BevWarp;

/// Reads a simulated bundle folder as the preprocessing stage's input.
fn input_from_bundle(dir: &Path) -> RecordingInput {
    let manifest = Manifest::parse(&std::fs::read(dir.join("recording.json")).unwrap()).unwrap();
    let mut reader = csv::Reader::from_path(dir.join(&manifest.frames.index)).unwrap();
    let frames = reader
        .records()
        .enumerate()
        .map(|(index, row)| {
            let row = row.unwrap();
            FrameFile {
                index,
                timestamp: row[0].parse().unwrap(),
                path: dir.join(&row[1]),
            }
        })
        .collect();
    RecordingInput {
        bev: manifest.bev.unwrap(),
        audio_path: dir.join(&manifest.audio.file),
        poses_path: dir.join(&manifest.poses.file),
        manifest,
        frames,
    }
}

#[test]
fn bev_warping_matches_the_dense_masks() {
    let seed = 11;
    let world = world::generate(seed);
    let t0 = simulate::start_time(seed);
    let drive = drive::simulate_drive(&world, seed, t0, t0 + 120.0);
    let camera = simulate::example_manifest(t0).camera_model();
    let setup = RenderSetup::new(&camera);
    let fields = fields_for(&world);
    let warp = BevWarp::new(&CONTRACT_BEV, &camera);
    let lookup = CONTRACT_BEV.pixel_lookup(&camera);
    let (mut agree, mut seen) = (0usize, 0usize);
    for k in 0..8 {
        let state = drive.state_at(t0 + 15.0 * k as f64);
        let frame = render_frame(
            &world,
            &fields,
            &setup,
            &state,
            Condition::Day,
            Shading::FlatClass,
            0,
        );
        // Flat shading gives one exact color per class: learn them from the rendered pixels.
        let mut palette: Vec<([u8; 3], u8)> = Vec::new();
        for (u, v, px) in frame.enumerate_pixels() {
            if let Some((bx, by)) = setup.ground_of(u as usize, v as usize) {
                let (x, y) = state.base_to_world(bx, by);
                let class = world.class_at(x, y);
                if !palette.iter().any(|(c, _)| *c == px.0) {
                    palette.push((px.0, class));
                }
            }
        }
        let bev = warp.warp(&frame).unwrap();
        let mask = dense_mask(&world, &CONTRACT_BEV, &lookup, &state);
        for (index, &truth) in mask.iter().enumerate() {
            assert_eq!(
                truth == UNSEEN,
                !bev.visible[index],
                "visibility differs at cell {index}"
            );
            if truth == UNSEEN {
                continue;
            }
            let px = bev
                .rgb
                .get_pixel((index % 200) as u32, (index / 200) as u32)
                .0;
            let nearest = palette
                .iter()
                .min_by_key(|(c, _)| {
                    (0..3)
                        .map(|i| (c[i] as i32 - px[i] as i32).pow(2))
                        .sum::<i32>()
                })
                .unwrap();
            seen += 1;
            agree += (nearest.1 == truth) as usize;
        }
    }
    let agreement = agree as f64 / seen as f64;
    println!(
        "BEV warp vs dense masks: {agree} of {seen} visible cells agree ({:.3}%)",
        100.0 * agreement
    );
    assert!(agreement > 0.99, "agreement {agreement}");
}

#[test]
fn clip_patches_sit_on_ground_of_the_clip_class() {
    let dir = tempfile::tempdir().unwrap();
    let params = SimParams {
        seed: 5,
        minutes: 0.75,
        condition: Condition::Day,
        dense_gt: true,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    };
    let summary = simulate::simulate(&params, dir.path()).unwrap();
    let input = input_from_bundle(&summary.bundle_dir);
    let out = dir.path().join("artifacts");
    let manifest = preprocess(&input, &PreprocessParams::default(), &out, &Silent).unwrap();
    let artifacts = Artifacts::open(&out).unwrap();
    let gt = GroundTruth::load(&summary.gt_dir).unwrap();
    assert_eq!(manifest.clips, gt.clips.len());
    let grid = input.bev;
    let (mut pure, mut on_class) = (0usize, 0usize);
    for (clip, truth) in artifacts.clips.iter().zip(&gt.clips) {
        let Some(window) = clip.patch.filter(|_| truth.purity >= 1.0) else {
            continue;
        };
        let mask = gt.mask(window.frame).unwrap().unwrap();
        let centre = BevCell {
            row: window.row0 + window.side_cells / 2,
            col: window.col0 + window.side_cells / 2,
        };
        pure += 1;
        on_class += (mask[centre.row * grid.width() + centre.col] == truth.class) as usize;
    }
    let share = on_class as f64 / pure as f64;
    println!("patches centred on their clip's class: {on_class} of {pure} pure clips ({:.1}%); {} clips without patch", 100.0 * share, manifest.clips_without_patch);
    assert!(pure >= 40, "only {pure} pure clips with patches");
    assert!(share >= 0.98, "share {share}");
}

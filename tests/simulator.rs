//! The drive simulator against the public contract and its own ground truth: determinism,
//! bundle validity, the clip rule, dense masks through the contract's BEV formula, and the
//! geometry of rendered frames through the contract's pinhole model.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};
use terrasense::geometry::pose::Trajectory;
use terrasense::recording::clips::clip_spans;
use terrasense::recording::manifest::Manifest;
use terrasense::simulate::drive::PlanarState;
use terrasense::simulate::gt::{GroundTruth, UNSEEN};
use terrasense::simulate::render::{fields_for, render_frame, RenderSetup, Shading};
use terrasense::simulate::texture::flat_color;
use terrasense::simulate::{
    example_manifest, simulate, world, Condition, SimParams, SimSummary, TerrainClass,
};

fn params(seed: u64, minutes: f64, condition: Condition) -> SimParams {
    SimParams {
        seed,
        minutes,
        condition,
        dense_gt: true,
        snr_db: 15.0,
        campus: 0,
        terrains: 5,
    }
}

fn run(p: &SimParams) -> (tempfile::TempDir, SimSummary) {
    let dir = tempfile::tempdir().unwrap();
    let summary = simulate(p, dir.path()).unwrap();
    (dir, summary)
}

/// Every file under `root`, by relative path, with its bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(root).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_byte_identical_output_and_another_seed_does_not() {
    let p = params(7, 0.05, Condition::Dusk);
    let (a, _) = run(&p);
    let (b, _) = run(&p);
    let (ta, tb) = (tree(a.path()), tree(b.path()));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(v == &tb[k], "{} differs between runs", k.display());
    }
    assert!(ta.contains_key(Path::new("bundle.tar")));
    let (c, _) = run(&params(8, 0.05, Condition::Dusk));
    assert_ne!(
        ta[Path::new("bundle/audio.wav")],
        tree(c.path())[Path::new("bundle/audio.wav")]
    );
}

#[test]
fn another_campus_keeps_the_world_and_drive_but_changes_the_look_and_sound() {
    let home = params(7, 0.1, Condition::Day);
    let (a, _) = run(&home);
    let (b, _) = run(&SimParams { campus: 3, ..home });
    let (ta, tb) = (tree(a.path()), tree(b.path()));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    // The same world, path, poses and labels: only the terrain's look and sound differ.
    for same in [
        "bundle/poses.tum",
        "bundle/frames.csv",
        "gt/clips.csv",
        "gt/world.png",
    ] {
        assert!(ta[Path::new(same)] == tb[Path::new(same)], "{same} differs");
    }
    for differs in ["bundle/audio.wav", "bundle/frames/000005.jpg"] {
        assert!(
            ta[Path::new(differs)] != tb[Path::new(differs)],
            "{differs} is the same"
        );
    }
    let meta: serde_json::Value = serde_json::from_slice(&tb[Path::new("gt/meta.json")]).unwrap();
    assert_eq!(meta["campus"], 3);
}
#[test]
fn the_bundle_follows_the_contract() {
    let (dir, summary) = run(&params(3, 0.1, Condition::Day));
    let bundle = dir.path().join("bundle");
    let manifest = Manifest::parse(&std::fs::read(bundle.join("recording.json")).unwrap()).unwrap();
    // The contract's example calibration, exactly.
    let example = example_manifest(manifest.audio.start_time);
    assert_eq!(manifest.camera, example.camera);
    assert_eq!(
        manifest.camera.base_to_camera.rotation_xyzw,
        [-0.612372, 0.612372, -0.353553, 0.353553]
    );
    assert_eq!(manifest.bev.unwrap().width(), 200);
    assert!(manifest.audio.start_time > 1.7e9);

    let mut wav = hound::WavReader::open(bundle.join(&manifest.audio.file)).unwrap();
    let spec = wav.spec();
    assert_eq!(
        (spec.sample_rate, spec.bits_per_sample, spec.channels),
        (44_100, 16, 1)
    );
    let n_samples = wav.len() as usize;
    assert_eq!(n_samples, 264_600);
    let samples: Vec<i16> = wav.samples::<i16>().map(|s| s.unwrap()).collect();
    assert!(
        samples.iter().any(|&s| s.abs() > 10_000),
        "audio is near silent"
    );
    let audio_end = manifest.audio.start_time + n_samples as f64 / 44_100.0;

    let poses =
        Trajectory::parse_tum(&std::fs::read_to_string(bundle.join("poses.tum")).unwrap()).unwrap();
    assert!(poses.start_time() <= manifest.audio.start_time);
    assert!(poses.end_time() >= audio_end);
    let rate = (poses.poses().len() - 1) as f64 / (poses.end_time() - poses.start_time());
    assert!(rate >= 20.0, "{rate} Hz");

    let csv = std::fs::read_to_string(bundle.join("frames.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("timestamp,file"));
    let rows: Vec<(f64, String)> = lines
        .map(|l| {
            let (t, f) = l.split_once(',').unwrap();
            (t.parse().unwrap(), f.to_string())
        })
        .collect();
    assert_eq!(rows.len(), summary.frames);
    assert_eq!(rows.len(), 12);
    for (k, (t, file)) in rows.iter().enumerate() {
        assert_eq!(file, &format!("frames/{k:06}.jpg"));
        assert!(poses.covers(*t) && *t >= manifest.audio.start_time && *t <= audio_end);
        let img = image::open(bundle.join(file)).unwrap();
        assert_eq!((img.width(), img.height()), (640, 480));
    }
    // 2 Hz.
    assert!((rows[1].0 - rows[0].0 - 0.5).abs() < 1e-6);

    // The tar holds the bundle's files at its root, sorted, with fixed metadata.
    let mut archive =
        tar::Archive::new(std::fs::File::open(dir.path().join("bundle.tar")).unwrap());
    let mut names = Vec::new();
    for entry in archive.entries().unwrap() {
        let mut entry = entry.unwrap();
        let name = entry.path().unwrap().to_string_lossy().into_owned();
        assert_eq!(entry.header().mtime().unwrap(), 1_700_000_000);
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes).unwrap();
        assert_eq!(bytes, std::fs::read(bundle.join(&name)).unwrap(), "{name}");
        names.push(name);
    }
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    assert_eq!(names.len(), 4 + 12);
    assert!(names.contains(&"recording.json".to_string()));
}

/// The centre of a world raster cell, by the nav2 formula of the gt format.
fn world_class(gt: &GroundTruth, x: f64, y: f64) -> u8 {
    let w = &gt.world;
    let col = ((x - w.origin[0]) / w.resolution).floor() as usize;
    let row = w.height - 1 - ((y - w.origin[1]) / w.resolution).floor() as usize;
    w.cells[row * w.width + col]
}

fn true_poses(dir: &Path) -> Trajectory {
    Trajectory::parse_tum(&std::fs::read_to_string(dir.join("gt/poses_true.tum")).unwrap()).unwrap()
}

#[test]
fn clip_labels_follow_the_contract_clip_rule() {
    let (dir, summary) = run(&params(4, 0.1, Condition::Day));
    let gt = GroundTruth::load(&dir.path().join("gt")).unwrap();
    let manifest =
        Manifest::parse(&std::fs::read(dir.path().join("bundle/recording.json")).unwrap()).unwrap();
    let spans = clip_spans(
        manifest.audio.start_time,
        44_100,
        summary.audio_samples,
        0.5,
    );
    assert_eq!(gt.clips.len(), spans.len());
    assert_eq!(gt.clips.len(), 12);
    let truth = true_poses(dir.path());
    let [cx, cy] = manifest.robot.audio_contact_point();
    for (clip, span) in gt.clips.iter().zip(&spans) {
        assert_eq!(clip.clip_index, span.index);
        assert!(
            (clip.t_start - span.t_start).abs() < 1e-9 && (clip.t_end - span.t_end).abs() < 1e-9
        );
        assert!((0.0..=1.0).contains(&clip.purity));
        if clip.purity == 1.0 {
            // A pure clip's class is the ground under the contact point at its middle.
            let pose = truth.pose_at(span.t_mid()).unwrap();
            let p = pose * Point3::new(cx, cy, 0.0);
            assert_eq!(
                clip.class,
                world_class(&gt, p.x, p.y),
                "clip {}",
                clip.clip_index
            );
        }
    }
    assert_eq!(gt.meta.classes[3], "parking_lot");
    assert_eq!(gt.meta.clip_seconds, 0.5);
}

#[test]
fn dense_masks_agree_with_the_world_raster_through_the_bev_formula() {
    let (dir, summary) = run(&params(5, 0.05, Condition::Day));
    let gt = GroundTruth::load(&dir.path().join("gt")).unwrap();
    let manifest =
        Manifest::parse(&std::fs::read(dir.path().join("bundle/recording.json")).unwrap()).unwrap();
    let camera = manifest.camera_model();
    let bev = manifest.bev.unwrap();
    assert_eq!(gt.meta.bev, bev);
    let truth = true_poses(dir.path());
    let slam = Trajectory::parse_tum(
        &std::fs::read_to_string(dir.path().join("bundle/poses.tum")).unwrap(),
    )
    .unwrap();
    assert_eq!(gt.frames.len(), summary.frames);
    let (mut agree_slam, mut seen_total) = (0usize, 0usize);
    for frame in &gt.frames {
        let mask = gt.mask(frame.frame_index).unwrap().unwrap();
        let (w, h) = (200usize, 200usize);
        assert_eq!(mask.len(), w * h);
        let pose = truth.pose_at(frame.timestamp).unwrap();
        let noisy = slam.pose_at(frame.timestamp).unwrap();
        for i in (0..h).step_by(7) {
            for j in (0..w).step_by(7) {
                // The contract: x = x_max − (i + ½)·r, y = y_max − (j + ½)·r.
                let x = 5.0 - (i as f64 + 0.5) * 0.02;
                let y = 2.0 - (j as f64 + 0.5) * 0.02;
                let seen = camera
                    .project_base(&Point3::new(x, y, 0.0))
                    .is_some_and(|(u, v)| {
                        (-0.5..=639.5).contains(&u) && (-0.5..=479.5).contains(&v)
                    });
                let m = mask[i * w + j];
                if !seen {
                    assert_eq!(m, UNSEEN, "cell {i},{j}");
                    continue;
                }
                let p = pose * Point3::new(x, y, 0.0);
                assert_eq!(
                    m,
                    world_class(&gt, p.x, p.y),
                    "frame {} cell {i},{j}",
                    frame.frame_index
                );
                let q = noisy * Point3::new(x, y, 0.0);
                agree_slam += usize::from(m == world_class(&gt, q.x, q.y));
                seen_total += 1;
            }
        }
    }
    // The bundle's poses carry only centimetres of error: they mostly see the same classes.
    assert!(
        agree_slam as f64 > 0.9 * seen_total as f64,
        "{agree_slam}/{seen_total}"
    );
}

/// World points of known class, away from boundaries, project through the contract's pinhole
/// model onto pixels rendered in that class's flat debug color.
#[test]
fn a_world_point_of_known_class_projects_onto_a_pixel_of_that_class() {
    let world = world::generate(9);
    let manifest = example_manifest(1.7e9);
    let camera = manifest.camera_model();
    let setup = RenderSetup::new(&camera);
    let fields = fields_for(&world);
    // The contract's pinhole model and base_to_camera, written out here independently.
    let [qx, qy, qz, qw] = manifest.camera.base_to_camera.rotation_xyzw;
    let r = UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz));
    let t = Vector3::from(manifest.camera.base_to_camera.translation);
    let expected: Vec<[u8; 3]> = TerrainClass::ALL
        .iter()
        .map(|&c| flat_color(c).map(img_srgb))
        .collect();
    let (mut checked, mut classes) = (0, std::collections::BTreeSet::new());
    for n in 0..12 {
        let state = PlanarState {
            t: 0.0,
            x: -50.0 + 9.1 * n as f64,
            y: 40.0 - 7.3 * n as f64,
            yaw: 0.7 * n as f64,
            speed: 0.5,
            yaw_rate: 0.0,
        };
        let img = render_frame(
            &world,
            &fields,
            &setup,
            &state,
            Condition::Day,
            Shading::FlatClass,
            0,
        );
        for k in 0..400 {
            // World points on a grid ahead of the robot.
            let (bx, by) = (1.2 + (k / 20) as f64 * 0.3, -2.0 + (k % 20) as f64 * 0.2);
            let (s, c) = state.yaw.sin_cos();
            let (wx, wy) = (state.x + c * bx - s * by, state.y + s * bx + c * by);
            let class = world.class_at(wx, wy);
            // Skip points within 10 cm of another class.
            let uniform = (0..8).all(|a| {
                let ang = a as f64 * std::f64::consts::FRAC_PI_4;
                world.class_at(wx + 0.1 * ang.cos(), wy + 0.1 * ang.sin()) == class
            });
            if !uniform {
                continue;
            }
            // base_link → optical: p_cam = Rᵀ (p_base − t); u = fx·X/Z + cx, v = fy·Y/Z + cy.
            let p_cam = r.inverse() * (Vector3::new(bx, by, 0.0) - t);
            let (u, v) = (
                500.0 * p_cam.x / p_cam.z + 319.5,
                500.0 * p_cam.y / p_cam.z + 239.5,
            );
            if p_cam.z <= 0.0 || !(0.0..=639.0).contains(&u) || !(0.0..=479.0).contains(&v) {
                continue;
            }
            let px = img.get_pixel(u.round() as u32, v.round() as u32).0;
            let dist = |e: &[u8; 3]| {
                (0..3)
                    .map(|i| (px[i] as i32 - e[i] as i32).abs())
                    .sum::<i32>()
            };
            assert!(
                dist(&expected[class as usize]) <= 6,
                "world ({wx:.2},{wy:.2}) class {class} at ({u:.1},{v:.1}) shows {px:?}"
            );
            checked += 1;
            classes.insert(class);
        }
    }
    assert!(checked > 1000, "{checked} points checked");
    assert!(classes.len() >= 3, "{classes:?}");
}

/// The sRGB byte the renderer writes for a linear value (same transfer function).
fn img_srgb(l: f32) -> u8 {
    let l = l as f64;
    let s = if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0).round() as u8
}

#[test]
fn invalid_parameters_are_rejected_with_the_field() {
    let dir = tempfile::tempdir().unwrap();
    for (p, field) in [
        (params(1, 0.0, Condition::Day), "minutes"),
        (params(1, f64::NAN, Condition::Day), "minutes"),
        (
            SimParams {
                snr_db: f64::INFINITY,
                campus: 0,
                ..params(1, 0.1, Condition::Day)
            },
            "snr_db",
        ),
    ] {
        let e = simulate(&p, dir.path()).unwrap_err();
        assert!(e.to_string().contains(field), "{e}");
    }
}

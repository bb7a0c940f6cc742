//! ROS 2 bags through `POST /v1/recordings` (contract §2, "ROS 2 bags"): bags written by an
//! independent writer (Python `rosbags`, scripts/bag_from_bundle.py) from a simulated drive,
//! read into the same recording as the drive's bundle; every rejection a 422 that stores
//! nothing.

mod api_support;

use std::path::{Path, PathBuf};
use std::process::Command;

use api_support::{problem, TestServer};
use terrasense::geometry::pose::Trajectory;
use terrasense::recording::bag::{self, BagOptions};

/// A simulated one-minute drive and a folder for its bags.
struct Drive {
    dir: tempfile::TempDir,
    bundle: PathBuf,
    bundle_tar: PathBuf,
}

fn simulate_drive() -> Drive {
    let dir = tempfile::tempdir().unwrap();
    let params = terrasense::simulate::SimParams {
        seed: 3,
        minutes: 0.5,
        condition: terrasense::simulate::Condition::Day,
        dense_gt: false,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    };
    let summary = terrasense::simulate::simulate(&params, &dir.path().join("sim")).unwrap();
    Drive {
        bundle: dir.path().join("sim/bundle"),
        bundle_tar: summary.bundle_tar,
        dir,
    }
}

/// The venv's Python, which `make test` gives rosbags and Pillow.
fn python() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::var_os("VIRTUAL_ENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv"))
        .join("bin/python")
}

impl Drive {
    /// Writes a bag with the writer's options; returns its single .mcap and its folder.
    fn bag(&self, name: &str, args: &[&str]) -> (PathBuf, PathBuf) {
        let folder = self.dir.path().join(name);
        let mcap = self.dir.path().join(format!("{name}.mcap"));
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/bag_from_bundle.py");
        let output = Command::new(python())
            .arg(&script)
            .arg(&self.bundle)
            .arg("--out")
            .arg(&folder)
            .arg("--single-mcap")
            .arg(&mcap)
            .args(args)
            .output()
            .expect("running the venv's python (make setup installs it)");
        assert!(
            output.status.success(),
            "bag_from_bundle.py {args:?}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        (mcap, folder)
    }
}

impl Drive {
    /// The drive's bundle as a tar, its manifest's `bev` block removed.
    fn tar_without_bev(&self) -> Vec<u8> {
        let copy = self.dir.path().join("no-bev");
        let mut builder = tar::Builder::new(Vec::new());
        builder.append_dir_all("bundle", &self.bundle).unwrap();
        let mut manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(self.bundle.join("recording.json")).unwrap())
                .unwrap();
        manifest.as_object_mut().unwrap().remove("bev");
        std::fs::create_dir_all(&copy).unwrap();
        let bytes = builder.into_inner().unwrap();
        let mut archive = tar::Archive::new(bytes.as_slice());
        archive.unpack(&copy).unwrap();
        std::fs::write(
            copy.join("bundle/recording.json"),
            serde_json::to_vec_pretty(&manifest).unwrap(),
        )
        .unwrap();
        tar_folder(&copy.join("bundle"))
    }
}

async fn upload_mcap(server: &TestServer, mcap: &Path, query: &str) -> reqwest::Response {
    let client = reqwest::Client::new();
    client
        .post(server.url(&format!("/v1/recordings{query}")))
        .bearer_auth(&server.upload_token)
        .header("content-type", "application/x-mcap")
        .header(
            "content-disposition",
            "attachment; filename=\"obelix-07.mcap\"",
        )
        .body(std::fs::read(mcap).unwrap())
        .send()
        .await
        .unwrap()
}

fn tar_folder(folder: &Path) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    builder
        .append_dir_all(folder.file_name().unwrap(), folder)
        .unwrap();
    builder.into_inner().unwrap()
}

async fn created(response: reqwest::Response) -> serde_json::Value {
    let status = response.status().as_u16();
    let body: serde_json::Value = response.json().await.unwrap();
    assert_eq!(status, 201, "{body}");
    body
}

async fn bev_png(server: &TestServer, id: &str, frame: usize) -> image::RgbImage {
    let response = server
        .get(&format!("/v1/recordings/{id}/frames/{frame}/bev.png"))
        .await;
    assert_eq!(response.status().as_u16(), 200);
    image::load_from_memory(&response.bytes().await.unwrap())
        .unwrap()
        .into_rgb8()
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let total: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    total as f64 / a.as_raw().len() as f64
}

/// The poses of a bundle folder's TUM file at `times`.
fn poses_at(tum: &Path, times: &[f64]) -> Vec<terrasense::geometry::pose::Pose> {
    let trajectory = Trajectory::parse_tum(&std::fs::read_to_string(tum).unwrap()).unwrap();
    times
        .iter()
        .map(|&t| trajectory.pose_at(t).unwrap())
        .collect()
}

#[tokio::test]
async fn a_bag_and_its_bundle_give_the_same_recording() {
    let drive = simulate_drive();
    let server = TestServer::start().await;
    // A bag carries no BEV grid, so the service derives one; so does it for a bundle without
    // the optional `bev` block, which makes the two recordings comparable pixel by pixel.
    let from_bundle = created(
        server
            .upload(drive.tar_without_bev(), "application/x-tar")
            .await,
    )
    .await;
    let (mcap, _) = drive.bag("default", &["--compression", "zstd"]);
    let from_bag = created(upload_mcap(&server, &mcap, "").await).await;
    for key in ["frames", "clips", "skipped", "bev"] {
        assert_eq!(from_bag[key], from_bundle[key], "{key}: {from_bag}");
    }
    assert_eq!(from_bag["format"], "mcap");
    assert_eq!(from_bag["summary"]["bag"]["world_frame"], "map");
    assert_eq!(from_bag["robot_id"], "obelix-07");

    // Poses: the bag's map → odom → base_link chain against the bundle's TUM.
    let out = tempfile::tempdir().unwrap();
    let report = bag::convert(
        std::slice::from_ref(&mcap),
        "b",
        &BagOptions::default(),
        out.path(),
    )
    .unwrap();
    assert_eq!(report.world_frame, "map");
    let times: Vec<f64> = std::fs::read_to_string(drive.bundle.join("frames.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    let want = poses_at(&drive.bundle.join("poses.tum"), &times);
    let got = poses_at(&out.path().join("poses.tum"), &times);
    for (w, g) in want.iter().zip(&got) {
        let dp = (w.translation.vector - g.translation.vector).norm();
        let dr = w.rotation.angle_to(&g.rotation);
        assert!(dp < 1e-6 && dr < 1e-6, "pose off by {dp} m, {dr} rad");
    }

    // The same BEV images, also through every view that reads them.
    let (a, b) = (
        from_bundle["id"].as_str().unwrap(),
        from_bag["id"].as_str().unwrap(),
    );
    let frames = from_bag["frames"].as_u64().unwrap() as usize;
    for frame in [0, frames / 2, frames - 1] {
        let diff = mean_abs_diff(
            &bev_png(&server, a, frame).await,
            &bev_png(&server, b, frame).await,
        );
        assert!(diff <= 1.0, "frame {frame}: mean difference {diff} / 255");
    }

    // The same bag again is the 200 of a repeat upload.
    let again = upload_mcap(&server, &mcap, "").await;
    assert_eq!(again.status().as_u16(), 200);
}

#[tokio::test]
async fn every_image_audio_and_transform_variant_reads_into_the_same_counts() {
    let drive = simulate_drive();
    let server = TestServer::start().await;
    let bundle = created(
        server
            .upload(
                std::fs::read(&drive.bundle_tar).unwrap(),
                "application/x-tar",
            )
            .await,
    )
    .await;
    let variants: &[(&str, &[&str])] = &[
        ("png-lz4", &["--image", "png", "--compression", "lz4"]),
        (
            "rgb8-f32-stereo-plain",
            &[
                "--image",
                "rgb8",
                "--sample-format",
                "F32LE",
                "--channels",
                "2",
                "--audio-msg",
                "plain",
                "--compression",
                "zstd",
            ],
        ),
        (
            "odom-camera-chain",
            &[
                "--tf-chain",
                "odom-base",
                "--camera-chain",
                "--sample-format",
                "S24LE",
            ],
        ),
    ];
    for (name, args) in variants {
        let (mcap, folder) = drive.bag(name, args);
        let response = if *name == "png-lz4" {
            // A tar of the rosbag2 folder, metadata.yaml and all.
            server
                .upload(tar_folder(&folder), "application/x-tar")
                .await
        } else {
            upload_mcap(&server, &mcap, "").await
        };
        let recording = created(response).await;
        for key in ["frames", "clips"] {
            assert_eq!(recording[key], bundle[key], "{name} {key}: {recording}");
        }
        if *name == "png-lz4" {
            assert_eq!(recording["robot_id"], "png-lz4", "the folder's name");
        }
    }
}

#[tokio::test]
async fn bad_bags_are_422s_that_name_the_fault_and_store_nothing() {
    let drive = simulate_drive();
    let server = TestServer::start().await;
    let before = server.snapshot().await;
    let cases: &[(&str, &[&str], &str, &[&str])] = &[
        (
            "two-cameras",
            &["--two-image-topics"],
            "bag-topic-ambiguous",
            &[
                "/camera/image_raw/compressed",
                "/camera2/image_raw/compressed",
                "image_topic",
            ],
        ),
        ("no-audio", &["--no-audio"], "bag-topic-missing", &["audio"]),
        (
            "u8",
            &["--sample-format-string", "U8"],
            "bag-sample-format",
            &["\"U8\""],
        ),
        (
            "no-world",
            &["--no-world"],
            "bag-transforms",
            &["base_link", "odom"],
        ),
        (
            "no-camera-mount",
            &["--no-tf-static-camera"],
            "bag-transforms",
            &["camera_optical_frame", "imu_link"],
        ),
    ];
    for (name, args, slug, mentions) in cases {
        let (mcap, _) = drive.bag(name, args);
        let response = upload_mcap(&server, &mcap, "").await;
        assert_eq!(response.status().as_u16(), 422, "{name}");
        let doc = problem(response).await;
        assert!(
            doc["type"].as_str().unwrap().ends_with(slug),
            "{name}: {doc}"
        );
        let detail = doc["detail"].as_str().unwrap();
        for m in *mentions {
            assert!(detail.contains(m), "{name}: {detail:?} does not name {m}");
        }
    }

    // Damaged files: a bad magic, a cut in the middle of a chunk. (rosbags writes no CRCs;
    // a CRC mismatch is tested on a bag that has them, below.)
    let (mcap, _) = drive.bag("good", &["--compression", "zstd"]);
    let bytes = std::fs::read(&mcap).unwrap();
    let mut bad_magic = bytes.clone();
    bad_magic[1] = b'X';
    let cut = bytes[..bytes.len() / 2].to_vec();
    for (name, body) in [("bad magic", bad_magic), ("cut", cut)] {
        let path = drive.dir.path().join("damaged.mcap");
        std::fs::write(&path, body).unwrap();
        let response = upload_mcap(&server, &path, "").await;
        assert_eq!(response.status().as_u16(), 422, "{name}");
        let doc = problem(response).await;
        assert!(
            doc["detail"].as_str().unwrap().contains("obelix-07.mcap"),
            "{name}: the detail names the upload's file name: {doc}"
        );
        let kind = doc["type"].as_str().unwrap();
        assert!(
            kind.ends_with("bag-corrupt") || kind.ends_with("bag-message-undecodable"),
            "{name}: {doc}"
        );
    }
    assert_eq!(
        server.snapshot().await,
        before,
        "a rejected bag stored something"
    );

    // Naming the topic resolves the ambiguity.
    let (mcap, _) = drive.bag("two-cameras-chosen", &["--two-image-topics"]);
    created(upload_mcap(&server, &mcap, "?image_topic=/camera2/image_raw/compressed").await).await;
}

#[test]
fn a_message_that_does_not_decode_and_a_chunk_crc_mismatch_are_named() {
    use std::collections::BTreeMap;
    let dir = tempfile::tempdir().unwrap();
    use bag::msgs::{encode, Header, Time};
    let header = || Header {
        stamp: Time { sec: 1, nanosec: 0 },
        frame_id: "camera_optical_frame".into(),
    };
    let others: Vec<Vec<u8>> = vec![
        encode(&bag::msgs::CompressedImage {
            header: header(),
            format: "jpeg".into(),
            data: &[0xff, 0xd8, 0xff, 0xd9],
        })
        .unwrap(),
        encode(&bag::msgs::CameraInfo {
            header: header(),
            height: 4,
            width: 4,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [2.0, 0.0, 2.0, 0.0, 2.0, 2.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: Default::default(),
        })
        .unwrap(),
        encode(&bag::msgs::AudioDataStamped {
            header: header(),
            audio: bag::msgs::AudioData { data: &[0, 0] },
        })
        .unwrap(),
        encode(&bag::msgs::AudioInfo {
            channels: 1,
            sample_rate: 8000,
            sample_format: "S16LE".into(),
            bitrate: 0,
            coding_format: "wave".into(),
        })
        .unwrap(),
    ];
    let write = |name: &str, tf_bytes: &[u8]| {
        let path = dir.path().join(name);
        // Uncompressed chunks, so the test can find and damage the message's bytes.
        let mut writer = mcap::WriteOptions::new()
            .compression(None)
            .create(std::io::BufWriter::new(
                std::fs::File::create(&path).unwrap(),
            ))
            .unwrap();
        // /tf first, then one valid message on each topic the reader needs.
        let topics = [
            ("/tf", "tf2_msgs/msg/TFMessage"),
            (
                "/camera/image_raw/compressed",
                "sensor_msgs/msg/CompressedImage",
            ),
            ("/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
            (
                "/audio/audio_stamped",
                "audio_common_msgs/msg/AudioDataStamped",
            ),
            ("/audio/audio_info", "audio_common_msgs/msg/AudioInfo"),
        ];
        for (k, (topic, schema_name)) in topics.iter().enumerate() {
            let schema = writer.add_schema(schema_name, "ros2msg", b"").unwrap();
            let channel = writer
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .unwrap();
            writer
                .write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: channel,
                        sequence: 7 + k as u32,
                        log_time: 1 + k as u64,
                        publish_time: 1 + k as u64,
                    },
                    if k == 0 { tf_bytes } else { &others[k - 1] },
                )
                .unwrap();
        }
        writer.finish().unwrap();
        path
    };
    let garbage = write("garbage.mcap", &[0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f]);
    let err = bag::convert(&[garbage], "g", &BagOptions::default(), dir.path()).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, bag::BagError::Decode { .. }), "{text}");
    assert!(
        text.contains("/tf") && text.contains("tf2_msgs/msg/TFMessage"),
        "{text}"
    );

    // A valid message whose chunk is then damaged fails its CRC.
    let probe = bag::msgs::TfMessage {
        transforms: vec![bag::msgs::TransformStamped {
            header: bag::msgs::Header {
                stamp: bag::msgs::Time { sec: 1, nanosec: 0 },
                frame_id: "crc_probe_parent".into(),
            },
            child_frame_id: "crc_probe_child".into(),
            transform: bag::msgs::Transform {
                translation: bag::msgs::Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                },
                rotation: bag::msgs::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        }],
    };
    let path = write("crc.mcap", &bag::msgs::encode(&probe).unwrap());
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(16)
        .position(|w| w == b"crc_probe_parent")
        .expect("the message lies uncompressed in its chunk");
    bytes[at] = b'C';
    std::fs::write(&path, bytes).unwrap();
    let err = bag::convert(&[path], "c", &BagOptions::default(), dir.path()).unwrap_err();
    assert!(matches!(err, bag::BagError::Corrupt { .. }), "{err}");
    assert!(err.to_string().to_lowercase().contains("crc"), "{err}");
}

#[test]
fn a_simulated_drive_written_as_a_bag_reads_back_into_its_bundle() {
    let drive = simulate_drive();
    let mcap = drive.dir.path().join("sim.mcap");
    bag::export::write_bag(&drive.bundle, &mcap).unwrap();
    let out = tempfile::tempdir().unwrap();
    let report = bag::convert(&[mcap], "sim", &BagOptions::default(), out.path()).unwrap();
    let rows = std::fs::read_to_string(drive.bundle.join("frames.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(report.frames, rows);
    assert_eq!(report.image_topic, bag::export::IMAGE_TOPIC);
    let wav = |dir: &Path| {
        let reader = hound::WavReader::open(dir.join("audio.wav")).unwrap();
        (reader.spec(), reader.duration())
    };
    assert_eq!(wav(out.path()), wav(&drive.bundle));
    // The first frame's bytes are the bundle's, untouched.
    let first = |dir: &Path| {
        let index = std::fs::read_to_string(dir.join("frames.csv")).unwrap();
        let file = index
            .lines()
            .nth(1)
            .unwrap()
            .split(',')
            .nth(1)
            .unwrap()
            .to_string();
        std::fs::read(dir.join(file)).unwrap()
    };
    assert_eq!(first(out.path()), first(&drive.bundle));
}

#[tokio::test]
async fn simulate_writes_a_bag_rosbags_reads_and_import_bag_makes_its_bundle() {
    let dir = tempfile::tempdir().unwrap();
    let exe = env!("CARGO_BIN_EXE_terrasense");
    let sim = dir.path().join("sim");
    let status = Command::new(exe)
        .args([
            "simulate",
            "--seed",
            "5",
            "--minutes",
            "0.5",
            "--format",
            "mcap",
            "--out",
        ])
        .arg(&sim)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let mcap = sim.join("bundle.mcap");

    // An independent reader deserialises every message.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/check_bag.py");
    let read = Command::new(python())
        .arg(&script)
        .arg("--counts")
        .arg(&mcap)
        .output()
        .unwrap();
    assert!(
        read.status.success(),
        "{}",
        String::from_utf8_lossy(&read.stderr)
    );
    let counts: serde_json::Value = serde_json::from_slice(&read.stdout).unwrap();
    let rows = std::fs::read_to_string(sim.join("bundle/frames.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(counts[bag::export::IMAGE_TOPIC], rows, "{counts}");

    // import-bag gives a bundle tar the service takes, with the frames of the bag.
    let tar = dir.path().join("imported.tar");
    let import = Command::new(exe)
        .arg("import-bag")
        .arg(&mcap)
        .arg("--out")
        .arg(&tar)
        .output()
        .unwrap();
    assert!(
        import.status.success(),
        "{}",
        String::from_utf8_lossy(&import.stderr)
    );
    let server = TestServer::start().await;
    let recording = created(
        server
            .upload(std::fs::read(&tar).unwrap(), "application/x-tar")
            .await,
    )
    .await;
    let kept =
        recording["frames"].as_u64().unwrap() + recording["skipped"]["frames"].as_u64().unwrap();
    assert_eq!(kept as usize, rows);
    assert_eq!(recording["robot_id"], "bundle");
}

#[tokio::test]
async fn a_bag_with_more_frames_than_the_entry_cap_is_a_413_that_stores_nothing() {
    let drive = simulate_drive();
    let server = TestServer::start_with(|c| c.ingest.max_entries = 10).await;
    let before = server.snapshot().await;
    let (mcap, _) = drive.bag("many-frames", &[]);
    let response = upload_mcap(&server, &mcap, "").await;
    assert_eq!(response.status().as_u16(), 413);
    let doc = problem(response).await;
    assert!(
        doc["type"]
            .as_str()
            .unwrap()
            .ends_with("unpacked-too-large"),
        "{doc}"
    );
    assert!(
        doc["detail"]
            .as_str()
            .unwrap()
            .contains("more than 10 frames"),
        "{doc}"
    );
    assert_eq!(server.snapshot().await, before);
}

//! A simulated drive through the service like a robot's: the simulator's bundle passes the
//! upload validation with the counts its ground truth gives; the `preprocess` job stores its
//! artifacts and reuses them for the same parameters; the picture endpoints answer.

mod api_support;

use api_support::{post_job, problem, wait_for_job, TestServer};
use serde_json::{json, Value};
use terrasense::simulate::gt::GroundTruth;
use terrasense::simulate::{simulate, Condition, SimParams};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_drive_uploads_preprocesses_and_renders() {
    let sim_dir = tempfile::tempdir().unwrap();
    let params = SimParams {
        seed: 3,
        minutes: 0.25,
        condition: Condition::Day,
        dense_gt: false,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    };
    let summary = simulate(&params, sim_dir.path()).unwrap();
    let gt = GroundTruth::load(&summary.gt_dir).unwrap();
    let server = TestServer::start_with(|c| c.workers = 1).await;

    // The bundle passes the service's own validation; poses span the audio, so nothing is skipped.
    let response = server
        .upload(
            std::fs::read(&summary.bundle_tar).unwrap(),
            "application/x-tar",
        )
        .await;
    assert_eq!(response.status().as_u16(), 201);
    let recording: Value = response.json().await.unwrap();
    assert_eq!(recording["clips"], gt.clips.len());
    assert_eq!(recording["frames"], gt.frames.len());
    assert_eq!(recording["skipped"], json!({"clips": 0, "frames": 0}));
    assert_eq!(recording["bev"], serde_json::to_value(gt.meta.bev).unwrap());
    let id = recording["id"].as_str().unwrap().to_string();

    let job = post_job(
        &server,
        json!({"kind": "preprocess", "params": {"recording_id": id}}),
    )
    .await;
    let done = wait_for_job(&server, &job).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let first = &done["result"]["recordings"][0];
    assert_eq!(first["reused"], false);
    assert_eq!(first["summary"]["clips_kept"], gt.clips.len());
    assert_eq!(first["summary"]["frames_kept"], gt.frames.len());
    let artifact_dir = server.data_dir.path().join(first["path"].as_str().unwrap());
    assert!(
        artifact_dir.join("manifest.json").is_file()
            && artifact_dir.join("spectrograms.f32").is_file()
    );

    // Same parameters again: the stored artifacts are reused.
    let again = wait_for_job(
        &server,
        &post_job(
            &server,
            json!({"kind": "preprocess", "params": {"recording_id": id}}),
        )
        .await,
    )
    .await;
    assert_eq!(again["result"]["recordings"][0]["reused"], true);
    assert_eq!(again["result"]["recordings"][0]["path"], first["path"]);
    // Other parameters: a new artifact.
    let other = wait_for_job(
        &server,
        &post_job(
            &server,
            json!({"kind": "preprocess", "params": {"recording_id": id, "patch_side_m": 0.5}}),
        )
        .await,
    )
    .await;
    assert_eq!(other["result"]["recordings"][0]["reused"], false);
    // A bad parameter fails the job with the reason, and does not retry.
    let bad = wait_for_job(
        &server,
        &post_job(
            &server,
            json!({"kind": "preprocess", "params": {"recording_id": id, "patch_side_m": 50}}),
        )
        .await,
    )
    .await;
    assert_eq!(bad["status"], "failed");
    assert!(
        bad["error"].as_str().unwrap().contains("patch_side_m"),
        "{bad}"
    );

    // EfficientNet-Lite0 features of every clip's patch, from the stored preprocessing.
    let embed = wait_for_job(
        &server,
        &post_job(
            &server,
            json!({"kind": "embed_patches", "params": {"recording_id": id}}),
        )
        .await,
    )
    .await;
    assert_eq!(embed["status"], "succeeded", "{embed}");
    let features = &embed["result"]["recordings"][0];
    let with_patch = first["summary"]["clips_kept"].as_u64().unwrap()
        - first["summary"]["clips_without_patch"].as_u64().unwrap();
    assert_eq!(features["summary"]["patches"], with_patch);
    assert_eq!(
        features["summary"]["preprocess_path"], first["path"],
        "reuses the stored preprocessing"
    );
    let dir = server
        .data_dir
        .path()
        .join(features["path"].as_str().unwrap());
    let bytes = std::fs::read(dir.join("features.f32")).unwrap();
    assert_eq!(bytes.len() as u64, with_patch * 1280 * 4);
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert!(
        values
            .iter()
            .all(|v| v.is_finite() && (0.0..=6.0).contains(v)),
        "ReLU6 features"
    );
    let embed_again = wait_for_job(
        &server,
        &post_job(
            &server,
            json!({"kind": "embed_patches", "params": {"recording_id": id}}),
        )
        .await,
    )
    .await;
    assert_eq!(embed_again["result"]["recordings"][0]["reused"], true);

    // Pictures for people.
    for path in [
        format!("/v1/recordings/{id}/frames/3/bev.png"),
        format!("/v1/recordings/{id}/frames/3/bev.png?overlay=path"),
    ] {
        let response = server.get(&path).await;
        assert_eq!(response.status().as_u16(), 200);
        assert_eq!(response.headers()["content-type"], "image/png");
        let image = image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
        assert_eq!((image.width(), image.height()), (200, 200));
    }
    let response = server
        .get(&format!("/v1/recordings/{id}/clips/5/spectrogram.png"))
        .await;
    assert_eq!(response.status().as_u16(), 200);
    let image = image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!((image.width(), image.height()), (42, 513));

    let missing = server
        .get(&format!("/v1/recordings/{id}/frames/9999/bev.png"))
        .await;
    assert_eq!(missing.status().as_u16(), 404);
    assert_eq!(problem(missing).await["status"], 404);
    let bad_overlay = server
        .get(&format!("/v1/recordings/{id}/frames/0/bev.png?overlay=sky"))
        .await;
    assert_eq!(bad_overlay.status().as_u16(), 422);
    assert_eq!(problem(bad_overlay).await["field"], "overlay");
    let no_recording = server
        .get("/v1/recordings/nope/clips/0/spectrogram.png")
        .await;
    assert_eq!(no_recording.status().as_u16(), 404);
}

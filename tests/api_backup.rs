//! `terrasense backup` and `restore` (issue 16): a backup taken while the service runs holds
//! what was stored at its snapshot (recordings, datasets, tokens, stage artifacts) and
//! nothing after; a server on the restored directory serves the same answers; neither command
//! overwrites a folder that holds anything. `terrasense gc`: what a killed upload or job
//! leaves behind is collected once old, and nothing a row references.

mod api_support;

use api_support::{create_dataset, post_job, upload_simulated, wait_for_job, TestServer};
use serde_json::{json, Value};
use terrasense::simulate::{Condition, SimParams};
use terrasense::store::backup::{backup, restore};
use terrasense::store::gc::collect_garbage;
use terrasense::store::DataDir;

fn drive(seed: u64) -> SimParams {
    SimParams {
        seed,
        minutes: 0.2,
        condition: Condition::Day,
        dense_gt: false,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    }
}

async fn body(server: &TestServer, token: &str, path: &str) -> (u16, Vec<u8>) {
    let response = server
        .client
        .get(server.url(path))
        .bearer_auth(token)
        .send()
        .await
        .unwrap();
    let status = response.status().as_u16();
    (status, response.bytes().await.unwrap().to_vec())
}

fn json_of(bytes: &[u8]) -> Value {
    serde_json::from_slice(bytes).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_backup_of_a_running_service_restores_to_the_same_answers() {
    let mut live = TestServer::start_with(|c| c.workers = 1).await;
    let first = upload_simulated(&live, drive(3)).await;
    let dataset = create_dataset(&live, &[&first.recording_id], 3).await;
    let job = post_job(
        &live,
        json!({"kind": "preprocess", "params": {"recording_id": first.recording_id}}),
    )
    .await;
    let done = wait_for_job(&live, &job).await;
    assert_eq!(done["status"], "succeeded", "{done}");

    let backups = tempfile::tempdir().unwrap();
    let dest = backups.path().join("b1");
    let data = DataDir::new(live.data_dir.path());
    let manifest = backup(&data, &live.db, &dest).await.unwrap();
    assert!(manifest.blobs > 0, "{manifest:?}");
    assert_eq!(
        manifest.folders, 1,
        "the preprocess artifacts: {manifest:?}"
    );
    // Stored after the snapshot: not in the backup.
    let later = upload_simulated(&live, drive(4)).await;

    let paths = [
        format!("/v1/recordings/{}", first.recording_id),
        format!("/v1/datasets/{dataset}"),
        format!("/v1/recordings/{}/frames/0/bev.png", first.recording_id),
        format!(
            "/v1/recordings/{}/clips/0/spectrogram.png",
            first.recording_id
        ),
    ];
    let mut before = Vec::new();
    for path in &paths {
        before.push(body(&live, &live.read_token, path).await);
    }
    let read_token = live.read_token.clone();
    live.shutdown().await;

    let restored_dir = tempfile::tempdir().unwrap();
    let restored_data = DataDir::new(restored_dir.path());
    let restored_manifest = restore(&dest, &restored_data).await.unwrap();
    assert_eq!(restored_manifest, manifest);
    let restored = TestServer::start_in(restored_dir, |c| c.workers = 1).await;
    // The tokens came along: the live server's read token works here.
    for (path, want) in paths.iter().zip(&before) {
        let got = body(&restored, &read_token, path).await;
        assert_eq!(got.0, 200, "{path}");
        assert_eq!(&got, want, "{path}");
    }
    let (status, listed) = body(&restored, &read_token, "/v1/recordings").await;
    assert_eq!(status, 200);
    let ids: Vec<String> = json_of(&listed)["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        ids,
        std::slice::from_ref(&first.recording_id),
        "not {}",
        later.recording_id
    );
    let (status, _) = body(
        &restored,
        &read_token,
        &format!("/v1/recordings/{}", later.recording_id),
    )
    .await;
    assert_eq!(status, 404);

    // The stage artifacts came along: preprocessing on the restored directory reuses them.
    let job = post_job(
        &restored,
        json!({"kind": "preprocess", "params": {"recording_id": first.recording_id}}),
    )
    .await;
    let done = wait_for_job(&restored, &job).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["result"]["recordings"][0]["reused"], true, "{done}");

    // Neither command writes over a folder that holds anything.
    let err = backup(&DataDir::new(restored.data_dir.path()), &restored.db, &dest)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
    let err = restore(&dest, &DataDir::new(restored.data_dir.path()))
        .await
        .unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
}

/// Sets a file's or folder's modification time `hours` ago.
fn age(path: &std::path::Path, hours: u64) {
    let then = std::time::SystemTime::now() - std::time::Duration::from_secs(hours * 3600);
    std::fs::File::open(path)
        .unwrap()
        .set_modified(then)
        .unwrap();
}

fn write(path: &std::path::Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gc_removes_only_old_files_no_row_references() {
    let server = TestServer::start_with(|c| c.workers = 1).await;
    let drive = upload_simulated(&server, drive(5)).await;
    let job = post_job(
        &server,
        json!({"kind": "preprocess", "params": {"recording_id": drive.recording_id}}),
    )
    .await;
    assert_eq!(wait_for_job(&server, &job).await["status"], "succeeded");
    let root = server.data_dir.path();
    // What a killed upload or job leaves: a blob and a version folder without rows, and
    // unfinished writes of each kind; all two hours old. Plus one young orphan blob.
    let orphans = [
        "blobs/ab/cdef0123",
        "models/orphan-version/weights.safetensors",
        "models/.tmp-half-written/config.json",
        "maps/tmp/half-map/classes.png",
        "artifacts/tmp/job-preprocess-x/manifest.json",
        "artifacts/preprocess/gone-recording/key/manifest.json",
    ];
    for relative in orphans {
        let path = root.join(relative);
        write(&path, b"left behind");
        age(&path, 2);
    }
    for folder in [
        "models/orphan-version",
        "models/.tmp-half-written",
        "maps/tmp/half-map",
        "artifacts/tmp/job-preprocess-x",
        "artifacts/preprocess/gone-recording/key",
    ] {
        age(&root.join(folder), 2);
    }
    write(&root.join("blobs/ab/young"), b"an upload in flight");
    // Every file the rows reference, aged too: age alone never condemns.
    let mut referenced = Vec::new();
    for entry in walk(root) {
        let relative = entry.strip_prefix(root).unwrap().to_path_buf();
        let orphan = orphans.iter().any(|o| relative.starts_with(o))
            || relative.starts_with("blobs/ab/young")
            || relative.starts_with("blobs/tmp")
            || relative.ends_with("terrasense.db")
            || relative.to_string_lossy().contains("terrasense.db-");
        if !orphan {
            age(&entry, 2);
            referenced.push(relative);
        }
    }
    assert!(referenced.len() > 10, "{referenced:?}");

    let data = DataDir::new(root);
    let hour = std::time::Duration::from_secs(3600);
    let dry = collect_garbage(&data, &server.db, hour, true)
        .await
        .unwrap();
    assert_eq!((dry.blobs, dry.folders, dry.temp), (1, 2, 3), "{dry:?}");
    assert_eq!(dry.young, 1, "{dry:?}");
    assert!(
        orphans.iter().all(|o| root.join(o).exists()),
        "a dry run removes nothing"
    );

    let done = collect_garbage(&data, &server.db, hour, false)
        .await
        .unwrap();
    assert_eq!(done.removed, dry.removed);
    let mut removed: Vec<String> = done
        .removed
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    removed.sort();
    assert_eq!(
        removed,
        [
            "artifacts/preprocess/gone-recording/key",
            "artifacts/tmp/job-preprocess-x",
            "blobs/ab/cdef0123",
            "maps/tmp/half-map",
            "models/.tmp-half-written",
            "models/orphan-version",
        ]
    );
    assert!(root.join("blobs/ab/young").is_file(), "young files stay");
    for relative in &referenced {
        assert!(
            root.join(relative).exists(),
            "{} was referenced",
            relative.display()
        );
    }
    // The recording still serves, and its artifacts are still reused.
    let bev = format!("/v1/recordings/{}/frames/0/bev.png", drive.recording_id);
    assert_eq!(server.get(&bev).await.status().as_u16(), 200);
    let again = post_job(
        &server,
        json!({"kind": "preprocess", "params": {"recording_id": drive.recording_id}}),
    )
    .await;
    let again = wait_for_job(&server, &again).await;
    assert_eq!(again["result"]["recordings"][0]["reused"], true, "{again}");
}

/// Every file under `dir`.
fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}

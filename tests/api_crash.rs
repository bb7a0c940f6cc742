//! Issue 16: `kill -9` of `serve` while each job kind runs, then a restart. The killed attempt's
//! lease runs out with its process, the restarted service runs the job again and it succeeds;
//! the dead attempt's half-written folders are swept; every row the jobs stored has its files;
//! a pipeline killed mid-stage leaves no stage job of its dead attempt behind. And a disk that
//! fills during a job fails it with an error that says so, with nothing half-stored.

mod api_support;

use std::path::Path;
use std::time::{Duration, Instant};

use api_support::{
    create_dataset, files_under, post_job, upload_simulated, wait_for_job, ServeProcess, SmallDisk,
    TestServer,
};
use serde_json::{json, Value};
use terrasense::simulate::{Condition, SimParams};

/// Short, so that a restarted service takes the dead attempt's job over at once.
const LEASE_SECONDS: &str = "1";

/// Stage parameters that keep each job a few seconds long in a release build: long enough to
/// be killed while it runs, short enough for the suite.
fn embedding() -> Value {
    json!({"net": {"channels": [4, 8, 8], "embedding_dim": 8},
           "train": {"epochs": 40, "batch_size": 16, "seed": 1}})
}

fn segmentation_train() -> Value {
    json!({"epochs": 2, "batch_size": 4, "frozen_blocks": 12, "seed": 3,
           "self_training": {"epochs": 1}})
}

fn segmentation_net() -> Value {
    json!({"decoder_channels": 16, "skip_channels": 8})
}

struct Service {
    data: std::path::PathBuf,
    /// Admin starts jobs; read reads everything.
    admin: String,
    read: String,
    client: reqwest::Client,
    serve: Option<ServeProcess>,
}

impl Service {
    async fn start(&mut self) {
        let args = [
            "--workers",
            "1",
            "--device",
            "cpu",
            "--lease-seconds",
            LEASE_SECONDS,
        ];
        self.serve = Some(ServeProcess::start_with_args(&self.data, &args).await);
    }

    fn url(&self, path: &str) -> String {
        format!(
            "{}{path}",
            self.serve.as_ref().expect("serve is running").url
        )
    }

    async fn get(&self, path: &str) -> Value {
        let response = self
            .client
            .get(self.url(path))
            .bearer_auth(&self.read)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status().as_u16(), 200, "{path}");
        response.json().await.unwrap()
    }

    async fn post_job(&self, body: Value) -> String {
        let response = self
            .client
            .post(self.url("/v1/jobs"))
            .bearer_auth(&self.admin)
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = response.status().as_u16();
        let job: Value = response.json().await.unwrap();
        assert_eq!(status, 202, "{job}");
        job["id"].as_str().unwrap().to_string()
    }

    /// Polls the job until `done` holds for it; panics after `seconds`.
    async fn wait(&self, id: &str, seconds: u64, done: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + Duration::from_secs(seconds);
        loop {
            let job = self.get(&format!("/v1/jobs/{id}")).await;
            if done(&job) {
                return job;
            }
            assert!(Instant::now() < deadline, "job {id} waited too long: {job}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Starts the job, kills the service with SIGKILL once the job runs, restarts it and
    /// waits for the job to succeed on its second attempt; returns its result.
    async fn run_killed_once(&mut self, body: Value) -> Value {
        let id = self.kill_while_busy(body).await;
        self.succeeds_after_restart(&id).await
    }

    /// Starts the job and kills the service with SIGKILL as soon as the job is seen running.
    async fn kill_while_busy(&mut self, body: Value) -> String {
        let id = self.post_job(body).await;
        // Killed the moment it is seen running (polled every 10 ms): the shortest kind, a
        // release build's preprocessing on an idle machine, runs about 0.3 s.
        let seen = self
            .wait(&id, 300, |j| j["status"] == "running" || is_final(j))
            .await;
        assert_eq!(
            seen["status"], "running",
            "ended before it could be killed: {seen}"
        );
        self.serve.take().unwrap().kill_9();
        id
    }

    /// Restarts the service and waits for job `id` to succeed on its second attempt.
    async fn succeeds_after_restart(&mut self, id: &str) -> Value {
        self.start().await;
        let done = self.wait(id, 600, is_final).await;
        assert_eq!(done["status"], "succeeded", "{done}");
        assert_eq!(done["attempt"], 2, "ran again once: {done}");
        assert_only_live_temp_files(&self.data);
        done["result"].clone()
    }
}

fn is_final(job: &Value) -> bool {
    ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or(""))
}

/// The live process's lock is the only file under the temp folders; the version, map and
/// artifact folders hold no half-written leftovers of the dead attempt.
fn assert_only_live_temp_files(data: &Path) {
    let tmp = files_under(&data.join("blobs/tmp"));
    assert!(
        tmp.len() == 1 && tmp[0].ends_with(".lock"),
        "blobs/tmp after the restart: {tmp:?}"
    );
    for dir in ["maps/tmp", "artifacts/tmp"] {
        let left = files_under(&data.join(dir));
        assert!(left.is_empty(), "{dir}: {left:?}");
    }
    for dir in ["models", "clusterings"] {
        let Ok(entries) = std::fs::read_dir(data.join(dir)) else {
            continue;
        };
        for entry in entries {
            let name = entry.unwrap().file_name().to_string_lossy().into_owned();
            assert!(!name.starts_with(".tmp-"), "{dir}/{name}");
        }
    }
}

fn id_of(result: &Value, field: &str) -> String {
    result[field]
        .as_str()
        .unwrap_or_else(|| panic!("{field}: {result}"))
        .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_killed_during_each_job_kind_runs_it_again_to_success() {
    // An in-process server lays down tokens, a simulated drive and a dataset, then stops.
    let mut setup = TestServer::start().await;
    let drive = upload_simulated(&setup, day(0.5)).await;
    let dataset = create_dataset(&setup, &[&drive.recording_id], 3).await;
    setup.shutdown().await;
    let mut service = Service {
        data: setup.data_dir.path().to_path_buf(),
        admin: setup.admin_token.clone(),
        read: setup.read_token.clone(),
        client: reqwest::Client::new(),
        serve: None,
    };
    service.start().await;

    let on =
        |kind: &str, params: Value| json!({"kind": kind, "dataset_id": dataset, "params": params});
    service.run_killed_once(on("preprocess", json!({}))).await;
    service
        .run_killed_once(on("embed_patches", json!({})))
        .await;
    let trained = service
        .run_killed_once(on(
            "train_audio",
            json!({"embedding": embedding(), "triplets": {"seed": 2}}),
        ))
        .await;
    let audio = id_of(&trained, "audio_model_id");
    // Many restarts, so that clustering lasts long enough to be killed.
    let clustered = service
        .run_killed_once(on(
            "cluster",
            json!({"audio_model_id": audio, "kmeans": {"n_runs": 20000}}),
        ))
        .await;
    let clustering = id_of(&clustered, "clustering_id");
    let segmented = service
        .run_killed_once(on(
            "train_segmentation",
            json!({"clustering_id": clustering, "train": segmentation_train(), "net": segmentation_net()}),
        ))
        .await;
    let model = id_of(&segmented, "segmentation_model_id");
    let mapped = service
        .run_killed_once(on(
            "build_map",
            json!({"segmentation_model_id": model, "map": {"resolution_m": 0.02}}),
        ))
        .await;
    let map = id_of(&mapped, "map_id");
    let tuned = service
        .run_killed_once(on(
            "finetune",
            json!({"segmentation_model_id": model, "epochs": 2}),
        ))
        .await;
    let tuned = id_of(&tuned, "segmentation_model_id");

    // One row per job, each with its files: the dead attempts stored nothing.
    let audio_models = service.get("/v1/audio-models").await;
    assert_eq!(
        audio_models["items"].as_array().unwrap().len(),
        1,
        "{audio_models}"
    );
    let clusterings = service.get("/v1/clusterings").await;
    assert_eq!(
        clusterings["items"].as_array().unwrap().len(),
        1,
        "{clusterings}"
    );
    let models = service.get("/v1/segmentation-models").await;
    assert_eq!(models["items"].as_array().unwrap().len(), 2, "{models}");
    let maps = service.get("/v1/maps").await;
    assert_eq!(maps["items"].as_array().unwrap().len(), 1, "{maps}");
    service.get(&format!("/v1/maps/{map}")).await;
    for m in [&model, &tuned] {
        let mask = service
            .client
            .get(service.url(&format!(
                "/v1/segmentation-models/{m}/masks?recording_id={}&frame_index=0",
                drive.recording_id
            )))
            .bearer_auth(&service.read)
            .send()
            .await
            .unwrap();
        assert_eq!(mask.status().as_u16(), 200, "masks of {m}");
    }

    // A pipeline killed mid-stage: its re-run finishes every stage, and the stage job of the
    // dead attempt does not run on as an orphan.
    let pipeline = on(
        "pipeline",
        json!({"force": true, "embedding": embedding(), "triplets": {"seed": 2},
               "segmentation": {"train": segmentation_train(), "net": segmentation_net()},
               "map": {"resolution_m": 0.1}}),
    );
    let id = service.post_job(pipeline).await;
    // Killed once a stage job of it runs.
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let children = service.get(&format!("/v1/jobs?parent_id={id}")).await;
        let jobs = children["jobs"].as_array().unwrap();
        if jobs.iter().any(|j| j["status"] == "running") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no stage of the pipeline ran: {children}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    service.serve.take().unwrap().kill_9();
    // The dead attempt's stage jobs, read from the database while no service runs.
    let dead_children = unfinished_children(&service.data, &id).await;
    assert!(
        !dead_children.is_empty(),
        "the pipeline was killed between stages"
    );
    let result = service.succeeds_after_restart(&id).await;
    id_of(&result, "map_id");
    for child in dead_children {
        let job = service.get(&format!("/v1/jobs/{child}")).await;
        assert_eq!(job["status"], "cancelled", "{job}");
    }
    let jobs = service.get("/v1/jobs?limit=100").await;
    let unfinished: Vec<&Value> = jobs["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|j| !is_final(j))
        .collect();
    assert!(unfinished.is_empty(), "{unfinished:?}");
}

/// Ids of the child jobs of `parent` that are neither finished nor cancelled.
async fn unfinished_children(data: &Path, parent: &str) -> Vec<String> {
    let db = data.join("terrasense.db");
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .unwrap();
    let ids: Vec<(String,)> = sqlx::query_as(
        "SELECT id FROM jobs WHERE parent_id = ? AND status IN ('queued', 'running')",
    )
    .bind(parent)
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    ids.into_iter().map(|(id,)| id).collect()
}

/// Issue 16: a disk that fills during a job fails the job, naming the cause, stores nothing of
/// it (no artifact folder, no temp file), and the service goes on serving reads; once space is
/// free the same job succeeds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_during_a_job_fails_it_clearly_and_stores_nothing() {
    let Some((disk, data_dir)) = SmallDisk::mount_or_skip(96) else {
        return;
    };
    let server = TestServer::start_in(data_dir, |c| c.workers = 1).await;
    let drive = upload_simulated(&server, day(0.5)).await;
    let filler = server.data_dir.path().join("filler");
    // Room for the queue's own row updates, not for the preprocessed frames.
    disk.fill(&filler, 256 << 10);
    let before = server.snapshot().await;
    let preprocess = json!({"kind": "preprocess", "max_attempts": 1,
                            "params": {"recording_id": drive.recording_id}});
    let job = post_job(&server, preprocess.clone()).await;
    let failed = wait_for_job(&server, &job).await;
    assert_eq!(failed["status"], "failed", "{failed}");
    let error = failed["error"].as_str().unwrap_or_default();
    assert!(error.contains("No space left on device"), "{failed}");
    assert_eq!(
        server.snapshot().await,
        before,
        "nothing of the job is kept"
    );
    let artifacts = files_under(&server.data_dir.path().join("artifacts"));
    assert!(artifacts.is_empty(), "{artifacts:?}");
    let recording = server
        .get(&format!("/v1/recordings/{}", drive.recording_id))
        .await;
    assert_eq!(recording.status().as_u16(), 200);

    std::fs::remove_file(&filler).unwrap();
    let job = post_job(&server, preprocess).await;
    let done = wait_for_job(&server, &job).await;
    assert_eq!(done["status"], "succeeded", "{done}");
}

fn day(minutes: f64) -> SimParams {
    SimParams {
        seed: 5,
        minutes,
        condition: Condition::Day,
        dense_gt: false,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    }
}

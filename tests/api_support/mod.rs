//! Shared fixtures of the API tests: a real server on an ephemeral port over a real SQLite
//! file in a temp dir, tokens of each scope, a tiny synthetic recording bundle (64×48 camera,
//! 3 s of 8 kHz audio, 6 frames, a straight trajectory) and archive writers.
//!
//! With `TERRASENSE_TEST_BACKEND=postgres` every server keeps its metadata in a throwaway
//! PostgreSQL cluster of its own instead (`pg_support`); `make test` runs the core API suites
//! so as well as on SQLite.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::io::{Cursor, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use terrasense::service::{BoundService, ServeConfig};
use terrasense::store::tokens::{create_token, Scope};
use terrasense::store::DatabaseUrl;

#[path = "../pg_support/mod.rs"]
mod pg_support;

/// The metadata backend the servers of this run use (`TERRASENSE_TEST_BACKEND`).
pub fn on_postgres() -> bool {
    match std::env::var("TERRASENSE_TEST_BACKEND").as_deref() {
        Ok("postgres") => true,
        Ok("sqlite") | Err(_) => false,
        Ok(other) => panic!("TERRASENSE_TEST_BACKEND={other:?}: expected sqlite or postgres"),
    }
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub data_dir: tempfile::TempDir,
    pub client: reqwest::Client,
    pub upload_token: String,
    pub read_token: String,
    pub admin_token: String,
    /// The server's own database handle, for tests that break it on purpose.
    pub db: terrasense::store::db::Db,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
    /// Last: the server outlives the service's connections.
    _cluster: Option<pg_support::PgCluster>,
}

impl TestServer {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    pub async fn start_with(configure: impl FnOnce(&mut ServeConfig)) -> Self {
        Self::start_in(tempfile::tempdir().unwrap(), configure).await
    }

    /// A server on an existing data directory (a restored backup, say).
    pub async fn start_in(
        data_dir: tempfile::TempDir,
        configure: impl FnOnce(&mut ServeConfig),
    ) -> Self {
        let mut config = ServeConfig::new(data_dir.path(), "127.0.0.1:0".parse().unwrap());
        config.workers = 0;
        let cluster = on_postgres().then(pg_support::PgCluster::start);
        if let Some(cluster) = &cluster {
            config.database = Some(DatabaseUrl::parse(&cluster.url()).unwrap());
        }
        configure(&mut config);
        let service = BoundService::bind(config).await.unwrap();
        let addr = service.local_addr().unwrap();
        let db = service.state().db.clone();
        let token = |scope| {
            let db = db.clone();
            async move { create_token(&db, &[scope]).await.unwrap().secret }
        };
        let upload_token = token(Scope::Upload).await;
        let read_token = token(Scope::Read).await;
        let admin_token = token(Scope::Admin).await;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            service
                .run(async {
                    let _ = rx.await;
                })
                .await
                .unwrap();
        });
        Self {
            addr,
            data_dir,
            client: reqwest::Client::new(),
            upload_token,
            read_token,
            admin_token,
            db,
            shutdown: Some(tx),
            task: Some(task),
            _cluster: cluster,
        }
    }

    /// Starts the graceful shutdown and waits for the server to stop.
    pub async fn shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.unwrap();
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    pub async fn upload(&self, archive: Vec<u8>, content_type: &str) -> reqwest::Response {
        self.client
            .post(self.url("/v1/recordings"))
            .bearer_auth(&self.upload_token)
            .header("content-type", content_type)
            .body(archive)
            .send()
            .await
            .unwrap()
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.client
            .get(self.url(path))
            .bearer_auth(&self.read_token)
            .send()
            .await
            .unwrap()
    }

    /// A second handle on the server's store (data directory and database), as a separate
    /// worker process would open it.
    pub async fn open_store(
        &self,
    ) -> (
        terrasense::store::DataDir,
        terrasense::store::Db,
        terrasense::store::BlobStore,
    ) {
        let data_dir = terrasense::store::DataDir::new(self.data_dir.path());
        let database = self
            ._cluster
            .as_ref()
            .map(|c| DatabaseUrl::parse(&c.url()).unwrap());
        let (db, blobs) = data_dir.open_with(database.as_ref()).await.unwrap();
        (data_dir, db, blobs)
    }

    pub fn blobs_dir(&self) -> PathBuf {
        self.data_dir.path().join("blobs")
    }

    /// Rows, blob files and temp files: what a rejected upload must leave unchanged.
    pub async fn snapshot(&self) -> Snapshot {
        let pool = &self.db.reader;
        let mut rows = BTreeMap::new();
        for table in [
            "recordings",
            "recording_files",
            "datasets",
            "dataset_recordings",
        ] {
            let sql = format!("SELECT COUNT(*) FROM {table}");
            let (n,): (i64,) = sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .fetch_one(pool)
                .await
                .unwrap();
            rows.insert(table.to_string(), n);
        }
        let mut blobs = Vec::new();
        let mut tmp = Vec::new();
        walk(&self.blobs_dir(), &self.blobs_dir(), &mut blobs, &mut tmp);
        blobs.sort();
        tmp.sort();
        Snapshot { rows, blobs, tmp }
    }
}

/// Blob files, and what lies in the temp tree: the files and folders in the processes' own
/// temp folders (`tmp/<owner>/...`) and anything else under `tmp/` but the owners' folders and
/// lock files themselves.
fn walk(root: &Path, dir: &Path, blobs: &mut Vec<String>, tmp: &mut Vec<String>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        let rel = path.strip_prefix(root).unwrap().display().to_string();
        if rel == "tmp" {
            for owner in std::fs::read_dir(&path).unwrap().flatten() {
                let owner_path = owner.path();
                let name = owner.file_name().to_string_lossy().into_owned();
                let is_lock = name.ends_with(".lock");
                let locked_dir = owner_path.is_dir() && path.join(format!("{name}.lock")).exists();
                if locked_dir {
                    for inner in std::fs::read_dir(&owner_path).unwrap().flatten() {
                        tmp.push(
                            inner
                                .path()
                                .strip_prefix(root)
                                .unwrap()
                                .display()
                                .to_string(),
                        );
                    }
                } else if !is_lock {
                    tmp.push(format!("tmp/{name}"));
                }
            }
        } else if path.is_dir() {
            walk(root, &path, blobs, tmp);
        } else {
            blobs.push(rel);
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Snapshot {
    pub rows: BTreeMap<String, i64>,
    pub blobs: Vec<String>,
    pub tmp: Vec<String>,
}

/// Reads a problem document and checks its media type and required members.
pub async fn problem(response: reqwest::Response) -> serde_json::Value {
    let status = response.status().as_u16();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    assert_eq!(content_type, "application/problem+json", "status {status}");
    let body: serde_json::Value = response.json().await.unwrap();
    assert_eq!(body["status"], status, "{body}");
    for member in ["type", "title", "detail"] {
        assert!(
            body[member].as_str().is_some_and(|s| !s.is_empty()),
            "problem lacks {member}: {body}"
        );
    }
    body
}

/// A problem document of `status` whose `detail` names `named`.
pub async fn refused_naming(
    response: reqwest::Response,
    status: u16,
    named: &str,
) -> serde_json::Value {
    assert_eq!(response.status().as_u16(), status);
    let body = problem(response).await;
    assert!(body["detail"].as_str().unwrap().contains(named), "{body}");
    body
}

pub const CAMERA_W: u32 = 64;
pub const CAMERA_H: u32 = 48;
pub const AUDIO_START: f64 = 100.0;
pub const SAMPLE_RATE: u32 = 8000;

/// A bundle as a map of path → bytes, valid unless a test changes it.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub files: BTreeMap<String, Vec<u8>>,
}

pub fn manifest() -> serde_json::Value {
    serde_json::json!({
        "format": "terrasense-recording/1",
        "robot_id": "test-robot",
        "name": "tiny synthetic drive",
        "audio": { "file": "audio.wav", "start_time": AUDIO_START },
        "frames": { "index": "frames.csv" },
        "poses": { "file": "poses.tum" },
        "camera": {
            "width": CAMERA_W, "height": CAMERA_H,
            "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5,
            "base_to_camera": { "translation": [0.3, 0.0, 0.8],
                                "rotation_xyzw": [-0.612372, 0.612372, -0.353553, 0.353553] }
        },
        "bev": { "x_min_m": 1.0, "x_max_m": 3.0, "y_min_m": -1.0, "y_max_m": 1.0, "resolution_m": 0.05 }
    })
}

pub fn wav(bits: u16, seconds: f64) -> Vec<u8> {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: SAMPLE_RATE,
        bits_per_sample: bits,
        sample_format: hound::SampleFormat::Int,
    };
    let mut cursor = Cursor::new(Vec::new());
    {
        let mut writer = hound::WavWriter::new(&mut cursor, spec).unwrap();
        let n = (seconds * SAMPLE_RATE as f64) as usize;
        for i in 0..n {
            let s = ((i as f64 * 0.07).sin() * 100.0) as i32;
            if bits == 8 {
                writer.write_sample(s as i8).unwrap();
            } else {
                writer.write_sample(s).unwrap();
            }
        }
        writer.finalize().unwrap();
    }
    cursor.into_inner()
}

pub fn png(width: u32, height: u32, seed: u8) -> Vec<u8> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x as u8).wrapping_mul(3),
            (y as u8).wrapping_add(seed),
            seed,
        ])
    });
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

pub fn jpeg(width: u32, height: u32, seed: u8) -> Vec<u8> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x as u8).wrapping_mul(3), (y as u8).wrapping_add(seed), 128])
    });
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// Poses every 0.1 s from 100.0 to 102.2 s, driving forward at 0.5 m/s.
pub fn poses() -> String {
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for k in 0..=22 {
        let t = AUDIO_START + k as f64 * 0.1;
        text.push_str(&format!("{t:.3} {:.3} 0 0 0 0 0 1\n", k as f64 * 0.05));
    }
    text
}

pub const FRAME_COUNT: usize = 6;

impl Bundle {
    /// 3 s of audio (6 clips of 0.5 s), 6 frames at 100.25 + 0.5·k s, poses over
    /// [100.0, 102.2] s: 4 clips and 4 frames kept, 2 and 2 skipped.
    pub fn valid() -> Self {
        let mut files = BTreeMap::new();
        files.insert(
            "recording.json".to_string(),
            serde_json::to_vec_pretty(&manifest()).unwrap(),
        );
        files.insert("audio.wav".to_string(), wav(16, 3.0));
        let mut csv = String::from("timestamp,file\n");
        for k in 0..FRAME_COUNT {
            let name = format!("frames/{k:06}.png");
            csv.push_str(&format!(
                "{:.3},{name}\n",
                AUDIO_START + 0.25 + 0.5 * k as f64
            ));
            files.insert(name, png(CAMERA_W, CAMERA_H, k as u8));
        }
        files.insert("frames.csv".to_string(), csv.into_bytes());
        files.insert("poses.tum".to_string(), poses().into_bytes());
        Self { files }
    }

    pub fn with_manifest(mut self, edit: impl FnOnce(&mut serde_json::Value)) -> Self {
        let mut m: serde_json::Value =
            serde_json::from_slice(&self.files["recording.json"]).unwrap();
        edit(&mut m);
        self.files.insert(
            "recording.json".into(),
            serde_json::to_vec_pretty(&m).unwrap(),
        );
        self
    }

    pub fn with_file(mut self, path: &str, bytes: impl Into<Vec<u8>>) -> Self {
        self.files.insert(path.to_string(), bytes.into());
        self
    }

    pub fn without(mut self, path: &str) -> Self {
        self.files.remove(path);
        self
    }

    /// Entries as (path, bytes), optionally under one top-level folder.
    fn entries(&self, folder: Option<&str>) -> Vec<(String, &[u8])> {
        self.files
            .iter()
            .map(|(p, b)| {
                let path = match folder {
                    Some(f) => format!("{f}/{p}"),
                    None => p.clone(),
                };
                (path, b.as_slice())
            })
            .collect()
    }

    pub fn tar(&self) -> Vec<u8> {
        tar_of(&self.entries(None))
    }

    pub fn tar_in_folder(&self, folder: &str) -> Vec<u8> {
        tar_of(&self.entries(Some(folder)))
    }

    pub fn tar_gz(&self) -> Vec<u8> {
        gzip(&self.tar())
    }

    pub fn zip(&self) -> Vec<u8> {
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for (path, bytes) in self.entries(None) {
            zip.start_file(path, options).unwrap();
            zip.write_all(bytes).unwrap();
        }
        zip.finish().unwrap().into_inner()
    }
}

pub fn tar_of(entries: &[(String, &[u8])]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (path, bytes) in entries {
        let mut header = tar::Header::new_ustar();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        builder.append_data(&mut header, path, *bytes).unwrap();
    }
    builder.into_inner().unwrap()
}

/// A tar entry written with a raw name, bypassing the tar crate's path checks (which refuse
/// `..` and absolute names, exactly what a hostile client would send).
pub fn raw_tar_entry(
    builder: &mut tar::Builder<Vec<u8>>,
    name: &str,
    kind: tar::EntryType,
    link: Option<&str>,
    bytes: &[u8],
) {
    let mut header = tar::Header::new_ustar();
    {
        let raw = header.as_old_mut();
        raw.name = [0; 100];
        raw.name[..name.len()].copy_from_slice(name.as_bytes());
        if let Some(link) = link {
            raw.linkname = [0; 100];
            raw.linkname[..link.len()].copy_from_slice(link.as_bytes());
        }
    }
    header.set_size(bytes.len() as u64);
    header.set_mode(0o644);
    header.set_entry_type(kind);
    header.set_cksum();
    builder.append(&header, bytes).unwrap();
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    encoder.write_all(bytes).unwrap();
    encoder.finish().unwrap()
}

/// Polls a job until it ends (at most five minutes: the machine may be busy) and returns its final view.
pub async fn wait_for_job(server: &TestServer, id: &str) -> serde_json::Value {
    wait_for_job_within(server, id, 300).await
}

/// Polls a job until it ends, at most `seconds`.
pub async fn wait_for_job_within(server: &TestServer, id: &str, seconds: u64) -> serde_json::Value {
    let mut job = serde_json::Value::Null;
    for _ in 0..seconds * 10 {
        job = server
            .get(&format!("/v1/jobs/{id}"))
            .await
            .json()
            .await
            .unwrap();
        if ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or("")) {
            return job;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    panic!("job {id} did not finish: {job}");
}

/// Stage parameters small enough for a debug build on two cores (self-training from the map,
/// the default, named so that the assertion on it cannot drift).
pub fn tiny_pipeline(epochs: usize) -> serde_json::Value {
    serde_json::json!({
        "embedding": {
            "net": {"channels": [4, 8, 8], "embedding_dim": 8},
            "train": {"epochs": epochs, "batch_size": 16, "seed": 1}
        },
        "triplets": {"seed": 2},
        "segmentation": {
            "train": {"epochs": 1, "batch_size": 4, "frozen_blocks": 12, "seed": 3,
                      "self_training": {"epochs": 1, "labels": "map"}},
            "net": {"decoder_channels": 16, "skip_channels": 8}
        },
        "map": {"resolution_m": 0.1}
    })
}

/// Enqueues a job as admin; asserts the 202 and returns its id.
pub async fn post_job(server: &TestServer, body: serde_json::Value) -> String {
    let response = server
        .client
        .post(server.url("/v1/jobs"))
        .bearer_auth(&server.admin_token)
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = response.status().as_u16();
    let body: serde_json::Value = response.json().await.unwrap();
    assert_eq!(status, 202, "{body}");
    body["id"].as_str().unwrap().to_string()
}

/// A simulated drive uploaded as a robot would: its folder, ground truth and recording id.
pub struct SimulatedUpload {
    /// Holds the simulator's files for the test's lifetime.
    pub dir: tempfile::TempDir,
    pub summary: terrasense::simulate::SimSummary,
    pub gt: terrasense::simulate::gt::GroundTruth,
    pub recording_id: String,
}

/// Simulates a drive and uploads its bundle; asserts the 201.
pub async fn upload_simulated(
    server: &TestServer,
    params: terrasense::simulate::SimParams,
) -> SimulatedUpload {
    let dir = tempfile::tempdir().unwrap();
    let summary = terrasense::simulate::simulate(&params, dir.path()).unwrap();
    let gt = terrasense::simulate::gt::GroundTruth::load(&summary.gt_dir).unwrap();
    let response = server
        .upload(
            std::fs::read(&summary.bundle_tar).unwrap(),
            "application/x-tar",
        )
        .await;
    assert_eq!(response.status().as_u16(), 201);
    let recording: serde_json::Value = response.json().await.unwrap();
    SimulatedUpload {
        dir,
        summary,
        gt,
        recording_id: recording["id"].as_str().unwrap().to_string(),
    }
}

/// POSTs JSON as admin.
pub async fn post_admin(
    server: &TestServer,
    path: &str,
    body: serde_json::Value,
) -> reqwest::Response {
    server
        .client
        .post(server.url(path))
        .bearer_auth(&server.admin_token)
        .json(&body)
        .send()
        .await
        .unwrap()
}

/// Creates a dataset of `recording_ids` with K classes; returns its id.
pub async fn create_dataset(server: &TestServer, recording_ids: &[&str], k: usize) -> String {
    let response = post_admin(
        server,
        "/v1/datasets",
        serde_json::json!({"name": "test", "recording_ids": recording_ids, "num_classes": k}),
    )
    .await;
    assert_eq!(response.status().as_u16(), 201);
    let body: serde_json::Value = response.json().await.unwrap();
    body["id"].as_str().unwrap().to_string()
}

/// `terrasense serve` as a child process on `data` at a free port.
pub struct ServeProcess {
    child: std::process::Child,
    pub url: String,
}

impl ServeProcess {
    pub async fn start(data: &std::path::Path) -> Self {
        Self::start_with_args(data, &["--workers", "0"]).await
    }

    /// `serve` with `args` after the bind address and data directory.
    pub async fn start_with_args(data: &std::path::Path, args: &[&str]) -> Self {
        // A port the OS just handed out; the child binds it a moment later.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_terrasense"))
            .args(["serve", "--bind", &format!("127.0.0.1:{port}")])
            .arg("--data-dir")
            .arg(data)
            .args(args)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Owned before the wait, so that a server that never comes up is still killed.
        let server = Self {
            child,
            url: format!("http://127.0.0.1:{port}"),
        };
        let client = reqwest::Client::new();
        for _ in 0..200 {
            if let Ok(r) = client.get(format!("{}/healthz", server.url)).send().await {
                if r.status().is_success() {
                    return server;
                }
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        panic!("serve did not come up on {}", server.url);
    }

    /// SIGKILL: no shutdown, no cleanup.
    pub fn kill_9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Files under `dir`, relative to it.
pub fn files_under(dir: &std::path::Path) -> Vec<String> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for entry in entries {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(
                files_under(&path)
                    .into_iter()
                    .map(|f| format!("{}/{f}", path.file_name().unwrap().to_string_lossy())),
            );
        } else {
            out.push(path.file_name().unwrap().to_string_lossy().into_owned());
        }
    }
    out
}

/// A tmpfs of `megabytes` mounted on a fresh folder, unmounted (and the folder removed) on
/// drop, after the server that owns the folder is gone.
pub struct SmallDisk {
    path: std::path::PathBuf,
}

impl SmallDisk {
    /// The disk and its folder for a server; `Err` where this process may not mount (not
    /// root, no CAP_SYS_ADMIN), with the reason.
    pub fn mount(megabytes: u32) -> Result<(Self, tempfile::TempDir), String> {
        let dir = tempfile::tempdir().unwrap();
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={megabytes}m"), "tmpfs"])
            .arg(dir.path())
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        let path = dir.path().to_path_buf();
        Ok((Self { path }, dir))
    }

    /// [`Self::mount`], or `None` after saying why where this process may not mount and
    /// `TERRASENSE_REQUIRE_MOUNT` is unset (`make test` runs as root, as CI does).
    pub fn mount_or_skip(megabytes: u32) -> Option<(Self, tempfile::TempDir)> {
        match Self::mount(megabytes) {
            Ok(mounted) => Some(mounted),
            Err(why) if std::env::var_os("TERRASENSE_REQUIRE_MOUNT").is_none() => {
                eprintln!(
                    "SKIPPED: cannot mount a small tmpfs here ({why}); \
                     set TERRASENSE_REQUIRE_MOUNT to fail instead"
                );
                None
            }
            Err(why) => panic!("cannot mount a small tmpfs: {why}"),
        }
    }

    /// Fills the disk with a file at `path` until at most `leave_bytes` stay free.
    pub fn fill(&self, path: &Path, leave_bytes: u64) {
        use std::io::Write as _;
        let mut file = std::fs::File::create(path).unwrap();
        let chunk = vec![0u8; 64 << 10];
        while file.write_all(&chunk).is_ok() {}
        let _ = file.flush();
        let len = file.metadata().unwrap().len();
        file.set_len(len.saturating_sub(leave_bytes)).unwrap();
        file.sync_all().unwrap();
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg(&self.path)
            .status();
        let _ = std::fs::remove_dir(&self.path);
    }
}

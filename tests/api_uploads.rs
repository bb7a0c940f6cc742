//! Issue 14: resumable uploads (`/v1/uploads`, tus 1.0.0 core, creation, termination and
//! checksum). A body cut mid-PATCH keeps what arrived and resumes from `HEAD`'s offset into
//! the very recording one plain `POST` gives; a wrong checksum is a 460 and keeps nothing; a
//! stale offset is a 409; a `kill -9` of `serve` between PATCHes loses nothing; idle uploads
//! are swept; and `terrasense upload` resumes by itself across dropped links.

mod api_support;

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use api_support::{refused_naming, Bundle, ServeProcess, TestServer};
use base64::Engine;
use rand::{Rng, SeedableRng};
use serde_json::Value;
use sha2::{Digest, Sha256};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TAR: &str = "application/x-tar";

fn b64(text: &str) -> String {
    base64::engine::general_purpose::STANDARD.encode(text)
}

/// The tus calls of one client against a base URL with an optional token.
struct Tus<'a> {
    client: &'a reqwest::Client,
    base: String,
    token: Option<&'a str>,
}

impl<'a> Tus<'a> {
    fn of(server: &'a TestServer) -> Self {
        Self {
            client: &server.client,
            base: server.url(""),
            token: Some(&server.upload_token),
        }
    }

    fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = self
            .client
            .request(method, format!("{}{path}", self.base))
            .header("tus-resumable", "1.0.0");
        match self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// Creates an upload of `length` bytes; returns its path.
    async fn create(&self, length: usize, content_type: &str) -> String {
        let response = self
            .request(reqwest::Method::POST, "/v1/uploads")
            .header("upload-length", length)
            .header(
                "upload-metadata",
                format!(
                    "content_type {},filename {}",
                    b64(content_type),
                    b64("drive.tar")
                ),
            )
            .send()
            .await
            .unwrap();
        assert_eq!(response.status().as_u16(), 201);
        assert_eq!(response.headers()["tus-resumable"], "1.0.0");
        response.headers()["location"].to_str().unwrap().to_string()
    }

    async fn offset(&self, path: &str) -> Option<u64> {
        let r = self
            .request(reqwest::Method::HEAD, path)
            .send()
            .await
            .unwrap();
        match r.status().as_u16() {
            200 => Some(
                r.headers()["upload-offset"]
                    .to_str()
                    .unwrap()
                    .parse()
                    .unwrap(),
            ),
            404 => None,
            other => panic!("HEAD {path}: {other}"),
        }
    }

    async fn patch(
        &self,
        path: &str,
        offset: usize,
        bytes: &[u8],
        checksum: Option<&[u8]>,
    ) -> reqwest::Response {
        let mut r = self
            .request(reqwest::Method::PATCH, path)
            .header("content-type", "application/offset+octet-stream")
            .header("upload-offset", offset);
        if let Some(of) = checksum {
            let digest = base64::engine::general_purpose::STANDARD.encode(Sha256::digest(of));
            r = r.header("upload-checksum", format!("sha256 {digest}"));
        }
        r.body(bytes.to_vec()).send().await.unwrap()
    }

    async fn status(&self, path: &str) -> Value {
        let r = self
            .request(reqwest::Method::GET, path)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "GET {path}");
        r.json().await.unwrap()
    }
}

/// A PATCH whose connection closes after `sent` of its `body`'s bytes: the head announces
/// the whole body, then the socket is shut, as a dropped link would.
async fn cut_patch(
    addr: SocketAddr,
    path: &str,
    token: &str,
    offset: usize,
    body: &[u8],
    sent: usize,
) {
    let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "PATCH {path} HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {token}\r\n\
         tus-resumable: 1.0.0\r\ncontent-type: application/offset+octet-stream\r\n\
         upload-offset: {offset}\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    socket.write_all(head.as_bytes()).await.unwrap();
    socket.write_all(&body[..sent]).await.unwrap();
    socket.flush().await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    drop(socket);
}

/// Waits until `HEAD` shows `expected` (the cut PATCH's task records it after the close).
async fn wait_for_offset(tus: &Tus<'_>, path: &str, expected: u64) {
    for _ in 0..200 {
        if tus.offset(path).await == Some(expected) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!(
        "{path} never reached offset {expected}: {:?}",
        tus.offset(path).await
    );
}

/// The body file of an upload path `/v1/uploads/<id>`.
fn body_file(data: &Path, path: &str) -> std::path::PathBuf {
    data.join("blobs/uploads")
        .join(path.rsplit('/').next().unwrap())
}

#[tokio::test]
async fn an_upload_cut_three_times_and_resumed_is_the_recording_a_plain_post_gives() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(14);
    let mut offset = 0usize;
    for _ in 0..3 {
        let sent = rng.random_range(1..(body.len() - offset) / 2);
        cut_patch(
            server.addr,
            &path,
            &server.upload_token,
            offset,
            &body[offset..],
            sent,
        )
        .await;
        offset += sent;
        wait_for_offset(&tus, &path, offset as u64).await;
        assert_eq!(tus.status(&path).await["status"], "receiving");
    }
    let r = tus
        .patch(&path, offset, &body[offset..], Some(&body[offset..]))
        .await;
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(
        r.headers()["upload-offset"],
        body.len().to_string().as_str()
    );
    assert_eq!(r.headers()["tus-resumable"], "1.0.0");
    let outcome = tus.status(&path).await;
    assert_eq!(outcome["status"], "stored", "{outcome}");
    let recording = &outcome["recording"];
    assert_eq!(recording["sha256"], hex::encode(Sha256::digest(&body)));
    // The same bytes posted plainly are that recording: the resumed body was byte-identical.
    let plain = server.upload(body.clone(), TAR).await;
    assert_eq!(plain.status().as_u16(), 200);
    let plain: Value = plain.json().await.unwrap();
    assert_eq!(&plain, recording);
    // The body is gone from the upload space once ingested.
    assert!(!body_file(server.data_dir.path(), &path).exists());
    // A retried last PATCH (its answer lost) is answered, not refused.
    let again = tus.patch(&path, body.len(), &[], None).await;
    assert_eq!(again.status().as_u16(), 204);
}

#[tokio::test]
async fn a_wrong_checksum_is_a_460_and_keeps_nothing() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    let r = tus
        .patch(&path, 0, &body[..1000], Some(b"something else"))
        .await;
    assert_eq!(r.status().as_u16(), 460);
    assert_eq!(r.headers()["tus-resumable"], "1.0.0");
    let problem: Value = r.json().await.unwrap();
    assert!(problem["type"]
        .as_str()
        .unwrap()
        .ends_with("checksum-mismatch"));
    assert_eq!(tus.offset(&path).await, Some(0));
    assert_eq!(
        std::fs::metadata(body_file(server.data_dir.path(), &path))
            .unwrap()
            .len(),
        0
    );
    let r = tus
        .patch(&path, 0, &body[..1000], Some(&body[..1000]))
        .await;
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(tus.offset(&path).await, Some(1000));
    // A digest of another algorithm is refused before any byte is read.
    let md5 = tus
        .request(reqwest::Method::PATCH, &path)
        .header("content-type", "application/offset+octet-stream")
        .header("upload-offset", 1000)
        .header("upload-checksum", "md5 kAFQmDzST7DWlj99KOF/cg==")
        .body(body[1000..2000].to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(md5.status().as_u16(), 400);
    assert_eq!(tus.offset(&path).await, Some(1000));
}

#[tokio::test]
async fn protocol_errors_have_their_tus_statuses() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    // A stale offset.
    let r = tus.patch(&path, 10, &body[10..20], None).await;
    assert_eq!(r.status().as_u16(), 409);
    // More than the upload's length.
    let mut long = body.clone();
    long.push(0);
    assert_eq!(
        tus.patch(&path, 0, &long, None).await.status().as_u16(),
        413
    );
    assert_eq!(tus.offset(&path).await, Some(0));
    // Another media type.
    let r = tus
        .request(reqwest::Method::PATCH, &path)
        .header("content-type", "application/octet-stream")
        .header("upload-offset", 0)
        .body(body[..10].to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 415);
    // No protocol version.
    let r = server
        .client
        .head(server.url(&path))
        .bearer_auth(&server.upload_token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 412);
    // A content type POST /v1/recordings does not take, a bad query, no token.
    let create = |meta: String| {
        tus.request(reqwest::Method::POST, "/v1/uploads")
            .header("upload-length", 10)
            .header("upload-metadata", meta)
            .send()
    };
    assert_eq!(
        create(format!("content_type {}", b64("text/plain")))
            .await
            .unwrap()
            .status()
            .as_u16(),
        415
    );
    let bad_query = format!(
        "content_type {},query {}",
        b64("application/x-mcap"),
        b64("footprint_radius_m=wide")
    );
    assert_eq!(create(bad_query).await.unwrap().status().as_u16(), 400);
    // A target dataset that does not exist, refused before any byte is sent.
    let unknown = format!(
        "content_type {},query {}",
        b64(TAR),
        b64("dataset_id=no-such-dataset")
    );
    refused_naming(create(unknown).await.unwrap(), 422, "no-such-dataset").await;
    let anonymous = server
        .client
        .post(server.url("/v1/uploads"))
        .header("tus-resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(anonymous.status().as_u16(), 401);
    // Discovery.
    let r = server
        .client
        .request(reqwest::Method::OPTIONS, server.url("/v1/uploads"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(r.headers()["tus-version"], "1.0.0");
    assert_eq!(
        r.headers()["tus-extension"],
        "creation,termination,checksum"
    );
    assert_eq!(r.headers()["tus-checksum-algorithm"], "sha256");
    // Termination.
    let r = tus
        .request(reqwest::Method::DELETE, &path)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert_eq!(tus.offset(&path).await, None);
    assert!(!body_file(server.data_dir.path(), &path).exists());
}

#[tokio::test]
async fn a_body_the_ingest_refuses_is_a_rejected_upload_with_its_problem() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let before = server.snapshot().await;
    let body = Bundle::valid().without("recording.json").tar();
    let path = tus.create(body.len(), TAR).await;
    assert_eq!(
        tus.patch(&path, 0, &body, None).await.status().as_u16(),
        204
    );
    let outcome = tus.status(&path).await;
    assert_eq!(outcome["status"], "rejected");
    assert_eq!(outcome["problem"]["status"], 422);
    assert!(
        outcome["problem"]["detail"]
            .as_str()
            .unwrap()
            .contains("recording.json"),
        "{outcome}"
    );
    // Nothing stored, nothing left behind: not the body, not its temp link.
    assert_eq!(server.snapshot().await, before);
}

#[tokio::test]
async fn idle_uploads_are_swept_with_their_bodies() {
    let server = TestServer::start_with(|c| c.ingest.upload_expiry = Duration::from_secs(1)).await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    assert_eq!(
        tus.patch(&path, 0, &body[..100], None)
            .await
            .status()
            .as_u16(),
        204
    );
    let file = body_file(server.data_dir.path(), &path);
    assert!(file.is_file());
    tokio::time::sleep(Duration::from_millis(2500)).await;
    assert_eq!(tus.offset(&path).await, None);
    assert!(!file.exists());
}

#[tokio::test]
async fn a_kill_9_of_serve_between_two_patches_loses_nothing() {
    let data = tempfile::tempdir().unwrap();
    let args = ["--workers", "0", "--auth", "off"];
    let client = reqwest::Client::new();
    let body = Bundle::valid().tar();
    let half = body.len() / 2;
    let serve = ServeProcess::start_with_args(data.path(), &args).await;
    let tus = Tus {
        client: &client,
        base: serve.url.clone(),
        token: None,
    };
    let path = tus.create(body.len(), TAR).await;
    assert_eq!(
        tus.patch(&path, 0, &body[..half], None)
            .await
            .status()
            .as_u16(),
        204
    );
    serve.kill_9();
    let serve = ServeProcess::start_with_args(data.path(), &args).await;
    let tus = Tus {
        client: &client,
        base: serve.url.clone(),
        token: None,
    };
    assert_eq!(tus.offset(&path).await, Some(half as u64));
    assert_eq!(
        tus.patch(&path, half, &body[half..], None)
            .await
            .status()
            .as_u16(),
        204
    );
    let outcome = tus.status(&path).await;
    assert_eq!(outcome["status"], "stored", "{outcome}");
    let id = outcome["recording"]["id"].as_str().unwrap();
    let r = client
        .get(format!("{}/v1/recordings/{id}", serve.url))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let stored: Value = r.json().await.unwrap();
    assert_eq!(stored["sha256"], hex::encode(Sha256::digest(&body)));
}

/// A TCP proxy to `target` that drops both sides of the connection the first time the bytes
/// sent through it pass each of `cuts`: a robot's link failing mid-upload.
async fn flaky_link(target: String, cuts: Vec<u64>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let target = target.trim_start_matches("http://").to_string();
    let sent = std::sync::Arc::new(std::sync::Mutex::new((0u64, cuts)));
    tokio::spawn(async move {
        while let Ok((mut inbound, _)) = listener.accept().await {
            let (target, sent) = (target.clone(), sent.clone());
            tokio::spawn(async move {
                let Ok(mut outbound) = tokio::net::TcpStream::connect(&target).await else {
                    return;
                };
                let (mut ri, mut wi) = inbound.split();
                let (mut ro, mut wo) = outbound.split();
                let upstream = async {
                    let mut buf = vec![0u8; 4096];
                    loop {
                        let n = ri.read(&mut buf).await.unwrap_or(0);
                        if n == 0 {
                            return;
                        }
                        let cut = {
                            let mut s = sent.lock().unwrap();
                            s.0 += n as u64;
                            let passed = s.1.first().is_some_and(|&c| s.0 >= c);
                            if passed {
                                s.1.remove(0);
                            }
                            passed
                        };
                        if cut || wo.write_all(&buf[..n]).await.is_err() {
                            return;
                        }
                    }
                };
                let downstream = tokio::io::copy(&mut ro, &mut wi);
                tokio::select! {
                    () = upstream => {}
                    _ = downstream => {}
                }
            });
        }
    });
    url
}

#[tokio::test]
async fn terrasense_upload_resumes_by_itself_over_a_link_that_drops_twice() {
    let data = tempfile::tempdir().unwrap();
    let serve =
        ServeProcess::start_with_args(data.path(), &["--workers", "0", "--auth", "off"]).await;
    let body = Bundle::valid().tar();
    let n = body.len() as u64;
    let link = flaky_link(serve.url.clone(), vec![n / 3, 2 * n / 3]).await;
    let work = tempfile::tempdir().unwrap();
    let file = work.path().join("drive.tar");
    std::fs::write(&file, &body).unwrap();
    let state = work.path().join("state.url");
    let output = tokio::process::Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .arg("upload")
        .arg(&file)
        .args(["--url", &link, "--chunk-bytes", "4096"])
        .arg("--state-file")
        .arg(&state)
        .output()
        .await
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(
        stderr.contains("resuming"),
        "the link never dropped: {stderr}"
    );
    assert!(stderr.contains("100 %"), "{stderr}");
    let id = String::from_utf8(output.stdout).unwrap().trim().to_string();
    let client = reqwest::Client::new();
    let r = client
        .get(format!("{}/v1/recordings/{id}", serve.url))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200, "{id}");
    let stored: Value = r.json().await.unwrap();
    assert_eq!(stored["sha256"], hex::encode(Sha256::digest(&body)));
    // Done: the state file is forgotten, so the next file starts afresh.
    assert!(!state.exists());
}

#[tokio::test]
async fn an_upload_whose_partial_body_is_gone_is_a_404_not_a_body_of_zeros() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    assert_eq!(
        tus.patch(&path, 0, &body[..500], None)
            .await
            .status()
            .as_u16(),
        204
    );
    // As after a restore from a backup, which keeps no partial bodies.
    std::fs::remove_file(body_file(server.data_dir.path(), &path)).unwrap();
    let r = tus.patch(&path, 500, &body[500..1000], None).await;
    assert_eq!(r.status().as_u16(), 404);
    assert_eq!(tus.offset(&path).await, None);
}

#[tokio::test]
async fn a_chunked_last_patch_cut_after_its_last_byte_still_ingests() {
    let server = TestServer::start().await;
    let tus = Tus::of(&server);
    let body = Bundle::valid().tar();
    let path = tus.create(body.len(), TAR).await;
    // One chunk holding every byte, then the connection closes before the final 0-chunk.
    let mut socket = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    let head = format!(
        "PATCH {path} HTTP/1.1\r\nhost: {}\r\nauthorization: Bearer {}\r\n\
         tus-resumable: 1.0.0\r\ncontent-type: application/offset+octet-stream\r\n\
         upload-offset: 0\r\ntransfer-encoding: chunked\r\n\r\n{:x}\r\n",
        server.addr,
        server.upload_token,
        body.len()
    );
    socket.write_all(head.as_bytes()).await.unwrap();
    socket.write_all(&body).await.unwrap();
    socket.write_all(b"\r\n").await.unwrap();
    socket.flush().await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    drop(socket);
    for _ in 0..200 {
        if tus.status(&path).await["status"] == "stored" {
            return;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("never stored: {}", tus.status(&path).await);
}

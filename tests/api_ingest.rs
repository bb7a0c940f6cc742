//! Recording ingestion against a real server: the round trip, the repeated upload, and one
//! test per bad input, each checking the problem document and that rows, blobs and temp
//! files are unchanged.

mod api_support;

use api_support::*;
use serde_json::Value;

const TAR: &str = "application/x-tar";
const GZIP: &str = "application/gzip";
const ZIP: &str = "application/zip";

/// Where a problem must point; `None` means the member must be absent.
struct Expect {
    status: u16,
    slug: &'static str,
    file: Option<&'static str>,
    line: Option<u64>,
    field: Option<&'static str>,
    detail_contains: &'static str,
}

async fn assert_rejected(
    server: &TestServer,
    archive: Vec<u8>,
    content_type: &str,
    expect: Expect,
) -> Value {
    let before = server.snapshot().await;
    let response = server.upload(archive, content_type).await;
    assert_eq!(response.status().as_u16(), expect.status);
    let body = problem(response).await;
    assert_eq!(
        body["type"],
        format!("urn:terrasense:problem:{}", expect.slug),
        "{body}"
    );
    assert_eq!(body["file"].as_str(), expect.file, "{body}");
    assert_eq!(body["line"].as_u64(), expect.line, "{body}");
    assert_eq!(body["field"].as_str(), expect.field, "{body}");
    let detail = body["detail"].as_str().unwrap();
    assert!(
        detail.contains(expect.detail_contains),
        "detail {detail:?} lacks {:?}",
        expect.detail_contains
    );
    assert!(body["instance"].as_str().is_some(), "{body}");
    assert_eq!(
        server.snapshot().await,
        before,
        "a rejected upload left something behind"
    );
    body
}

#[tokio::test]
async fn upload_round_trip_and_repeated_upload() {
    let server = TestServer::start().await;
    let bundle = Bundle::valid();
    let archive = bundle.tar_gz();
    let response = server.upload(archive.clone(), GZIP).await;
    assert_eq!(response.status().as_u16(), 201);
    let created: Value = response.json().await.unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(created["clips"], 4);
    assert_eq!(created["frames"], 4);
    assert_eq!(
        created["skipped"],
        serde_json::json!({"clips": 2, "frames": 2})
    );
    assert_eq!(created["bev"], manifest()["bev"]);
    assert_eq!(created["bev_source"], "manifest");
    assert_eq!(created["robot_id"], "test-robot");
    assert_eq!(created["summary"]["audio"]["sample_rate_hz"], SAMPLE_RATE);

    let fetched: Value = server
        .get(&format!("/v1/recordings/{id}"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(fetched, created);

    // Every bundle file and the archive are blobs; nothing stays in tmp.
    let snapshot = server.snapshot().await;
    assert_eq!(snapshot.rows["recordings"], 1);
    assert_eq!(snapshot.rows["recording_files"], bundle.files.len() as i64);
    assert_eq!(snapshot.blobs.len(), bundle.files.len() + 1);
    assert!(snapshot.tmp.is_empty(), "{:?}", snapshot.tmp);

    // Fleets retry: the same archive is the same recording.
    let again = server.upload(archive, GZIP).await;
    assert_eq!(again.status().as_u16(), 200);
    let again: Value = again.json().await.unwrap();
    assert_eq!(again["id"], id);
    assert_eq!(server.snapshot().await, snapshot);

    // The same bundle as a tar in a top-level folder and as a zip: new archives, shared blobs.
    let folder = server.upload(bundle.tar_in_folder("drive-01"), TAR).await;
    assert_eq!(folder.status().as_u16(), 201);
    let zipped = server.upload(bundle.zip(), ZIP).await;
    assert_eq!(zipped.status().as_u16(), 201);
    let snapshot = server.snapshot().await;
    assert_eq!(snapshot.blobs.len(), bundle.files.len() + 3);
    assert!(snapshot.tmp.is_empty());

    let list: Value = server
        .get("/v1/recordings?limit=2")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(list["items"].as_array().unwrap().len(), 2);
    assert_eq!(list["items"][0]["id"], id);
    let next = list["next"].as_str().unwrap();
    let rest: Value = server
        .get(&format!("/v1/recordings?limit=2&cursor={next}"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(rest["items"].as_array().unwrap().len(), 1);
    assert!(rest["next"].is_null());
}

/// What the dashboard's recording page reads: every frame's time, a frame as uploaded, and a
/// clip's sound as a WAV of the same samples.
#[tokio::test]
async fn frames_and_clip_sounds_are_served_as_uploaded() {
    let server = TestServer::start().await;
    let bundle = Bundle::valid();
    let response = server.upload(bundle.tar(), "application/x-tar").await;
    assert_eq!(response.status().as_u16(), 201);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    let frames: Value = server
        .get(&format!("/v1/recordings/{id}/frames"))
        .await
        .json()
        .await
        .unwrap();
    let items = frames["items"].as_array().unwrap();
    assert_eq!(items.len(), FRAME_COUNT, "{frames}");
    assert_eq!(items[2]["index"], 2);
    assert!((items[2]["timestamp"].as_f64().unwrap() - (AUDIO_START + 1.25)).abs() < 1e-9);

    let image = server
        .get(&format!("/v1/recordings/{id}/frames/2/image"))
        .await;
    assert_eq!(image.status().as_u16(), 200);
    assert_eq!(image.headers()["content-type"], "image/png");
    assert_eq!(
        image.bytes().await.unwrap().as_ref(),
        bundle.files["frames/000002.png"].as_slice()
    );

    let wav = server
        .get(&format!("/v1/recordings/{id}/clips/1/audio.wav"))
        .await;
    assert_eq!(wav.status().as_u16(), 200);
    assert_eq!(wav.headers()["content-type"], "audio/wav");
    let clip =
        terrasense::audio::decode_wav(std::io::Cursor::new(wav.bytes().await.unwrap())).unwrap();
    let whole =
        terrasense::audio::decode_wav(std::io::Cursor::new(bundle.files["audio.wav"].clone()))
            .unwrap();
    let half_second = SAMPLE_RATE as usize / 2;
    assert_eq!(
        (clip.sample_rate, clip.samples.len()),
        (SAMPLE_RATE, half_second)
    );
    for (got, want) in clip.samples.iter().zip(&whole.samples[half_second..]) {
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    // poses.tum: 23 poses, x = 0.05·k, y = 0.
    let path: Value = server
        .get(&format!("/v1/recordings/{id}/trajectory"))
        .await
        .json()
        .await
        .unwrap();
    let points = path["items"].as_array().unwrap();
    assert_eq!(points.len(), 23, "{path}");
    assert!((points[22]["x"].as_f64().unwrap() - 1.1).abs() < 1e-9);
    assert_eq!(points[22]["y"], 0.0);

    for path in [
        format!("/v1/recordings/{id}/frames/99/image"),
        format!("/v1/recordings/{id}/clips/99/audio.wav"),
        "/v1/recordings/nope/frames".to_string(),
    ] {
        let response = server.get(&path).await;
        assert_eq!(response.status().as_u16(), 404, "{path}");
        problem(response).await;
    }
    let bad = server
        .get(&format!(
            "/v1/recordings/{id}/clips/0/audio.wav?clip_seconds=99"
        ))
        .await;
    assert_eq!(bad.status().as_u16(), 422);
}

#[tokio::test]
async fn a_bundle_without_bev_gets_a_derived_grid() {
    let server = TestServer::start().await;
    let bundle = Bundle::valid().with_manifest(|m| {
        m.as_object_mut().unwrap().remove("bev");
    });
    let response = server.upload(bundle.tar(), TAR).await;
    assert_eq!(response.status().as_u16(), 201);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["bev_source"], "derived");
    let res = body["bev"]["resolution_m"].as_f64().unwrap();
    assert!(res > 0.0 && body["bev"]["x_max_m"].as_f64() > body["bev"]["x_min_m"].as_f64());
}

#[tokio::test]
async fn a_truncated_archive_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().tar_gz();
    let truncated = archive[..archive.len() / 2].to_vec();
    assert_rejected(
        &server,
        truncated,
        GZIP,
        Expect {
            status: 400,
            slug: "archive-unreadable",
            file: None,
            line: None,
            field: None,
            detail_contains: "truncated or corrupt",
        },
    )
    .await;
}

async fn hostile_tar(name: &str, kind: tar::EntryType, link: Option<&str>) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (path, bytes) in &Bundle::valid().files {
        raw_tar_entry(&mut builder, path, tar::EntryType::Regular, None, bytes);
    }
    raw_tar_entry(&mut builder, name, kind, link, b"owned");
    builder.into_inner().unwrap()
}

#[tokio::test]
async fn a_parent_dir_entry_is_rejected() {
    let server = TestServer::start().await;
    let archive = hostile_tar("frames/../../evil.sh", tar::EntryType::Regular, None).await;
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 400,
            slug: "unsafe-archive-entry",
            file: Some("frames/../../evil.sh"),
            line: None,
            field: None,
            detail_contains: "`..`",
        },
    )
    .await;
    assert!(!server.data_dir.path().join("evil.sh").exists());
}

#[tokio::test]
async fn an_absolute_path_entry_is_rejected() {
    let server = TestServer::start().await;
    let archive = hostile_tar("/tmp/terrasense-evil", tar::EntryType::Regular, None).await;
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 400,
            slug: "unsafe-archive-entry",
            file: Some("/tmp/terrasense-evil"),
            line: None,
            field: None,
            detail_contains: "absolute",
        },
    )
    .await;
}

#[tokio::test]
async fn a_symlink_entry_is_rejected() {
    let server = TestServer::start().await;
    let archive = hostile_tar(
        "frames/link.png",
        tar::EntryType::Symlink,
        Some("/etc/passwd"),
    )
    .await;
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 400,
            slug: "unsafe-archive-entry",
            file: Some("frames/link.png"),
            line: None,
            field: None,
            detail_contains: "symbolic link",
        },
    )
    .await;
    let archive = hostile_tar(
        "frames/hard.png",
        tar::EntryType::Link,
        Some("recording.json"),
    )
    .await;
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 400,
            slug: "unsafe-archive-entry",
            file: Some("frames/hard.png"),
            line: None,
            field: None,
            detail_contains: "hard link",
        },
    )
    .await;
}

#[tokio::test]
async fn a_body_over_the_limit_is_413() {
    let server = TestServer::start_with(|c| c.ingest.max_upload_bytes = 64 * 1024).await;
    // The bundle padded past the limit, sent with a Content-Length ...
    let big = Bundle::valid()
        .with_file("padding.bin", vec![7u8; 200 * 1024])
        .tar();
    assert_rejected(
        &server,
        big.clone(),
        TAR,
        Expect {
            status: 413,
            slug: "payload-too-large",
            file: None,
            line: None,
            field: None,
            detail_contains: "",
        },
    )
    .await;
    // ... and streamed without one, so the limit trips while reading.
    let before = server.snapshot().await;
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        big.chunks(16 * 1024).map(|c| Ok(c.to_vec())).collect();
    let response = server
        .client
        .post(server.url("/v1/recordings"))
        .bearer_auth(&server.upload_token)
        .header("content-type", TAR)
        .body(reqwest::Body::wrap_stream(futures::stream::iter(chunks)))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 413);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:payload-too-large");
    assert_eq!(server.snapshot().await, before);
}

#[tokio::test]
async fn a_missing_manifest_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().without("recording.json").tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "missing-file",
            file: Some("recording.json"),
            line: None,
            field: None,
            detail_contains: "recording.json is missing",
        },
    )
    .await;
}

#[tokio::test]
async fn a_wrong_format_string_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid()
        .with_manifest(|m| m["format"] = "terrasense-recording/2".into())
        .tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-manifest",
            file: Some("recording.json"),
            line: None,
            field: Some("format"),
            detail_contains: "terrasense-recording/1",
        },
    )
    .await;
}

#[tokio::test]
async fn non_wav_audio_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid()
        .with_file("audio.wav", b"ID3\x03\x00 an mp3, not a wav".to_vec())
        .tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-audio",
            file: Some("audio.wav"),
            line: None,
            field: None,
            detail_contains: "not a RIFF WAV",
        },
    )
    .await;
}

#[tokio::test]
async fn an_8_bit_wav_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().with_file("audio.wav", wav(8, 3.0)).tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-audio",
            file: Some("audio.wav"),
            line: None,
            field: None,
            detail_contains: "8-bit integer PCM is not supported",
        },
    )
    .await;
}

#[tokio::test]
async fn an_image_of_the_wrong_size_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid()
        .with_file("frames/000002.png", png(CAMERA_W / 2, CAMERA_H, 2))
        .tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-image",
            file: Some("frames/000002.png"),
            line: None,
            field: None,
            detail_contains: "is 32x48 pixels; the camera is 64x48",
        },
    )
    .await;
}

#[tokio::test]
async fn a_corrupt_jpeg_is_rejected() {
    let server = TestServer::start().await;
    let mut corrupt = jpeg(CAMERA_W, CAMERA_H, 1);
    // Keep the SOI marker (so it is recognised as JPEG) and wreck everything after it.
    for (i, byte) in corrupt.iter_mut().enumerate().skip(3) {
        *byte = (i * 37 % 251) as u8;
    }
    let mut bundle = Bundle::valid().with_file("frames/000003.jpg", corrupt);
    let csv = String::from_utf8(bundle.files["frames.csv"].clone())
        .unwrap()
        .replace("frames/000003.png", "frames/000003.jpg");
    bundle = bundle.with_file("frames.csv", csv);
    let archive = bundle.tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-image",
            file: Some("frames/000003.jpg"),
            line: None,
            field: None,
            detail_contains: "cannot be decoded",
        },
    )
    .await;
}

/// A bundle whose frame `file` (replacing `frames/000003.png`) is `bytes`.
fn bundle_with_frame(file: &str, bytes: Vec<u8>) -> Vec<u8> {
    let bundle = Bundle::valid().with_file(file, bytes);
    let csv = String::from_utf8(bundle.files["frames.csv"].clone())
        .unwrap()
        .replace("frames/000003.png", file);
    bundle.with_file("frames.csv", csv).tar()
}

#[tokio::test]
async fn frames_cut_short_are_rejected() {
    let server = TestServer::start().await;
    // The JPEG decoder reads a file cut in the middle of its scan without an error (the
    // missing rows come out grey): the end-of-image check refuses it. The PNG decoder itself
    // fails on a file cut after its image data, before the IEND chunk.
    let jpeg = jpeg(CAMERA_W, CAMERA_H, 1);
    let scan = jpeg.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let png = png(CAMERA_W, CAMERA_H, 3);
    let cases = [
        (
            "frames/000003.jpg",
            jpeg.clone(),
            scan + (jpeg.len() - scan) / 2,
            "is cut short",
        ),
        (
            "frames/000003.png",
            png.clone(),
            png.len() - 12,
            "cannot be decoded",
        ),
    ];
    for (file, mut bytes, cut, why) in cases {
        bytes.truncate(cut);
        assert_rejected(
            &server,
            bundle_with_frame(file, bytes),
            TAR,
            Expect {
                status: 422,
                slug: "invalid-image",
                file: Some(file),
                line: None,
                field: None,
                detail_contains: why,
            },
        )
        .await;
    }
}

#[tokio::test]
async fn unsorted_poses_are_rejected() {
    let server = TestServer::start().await;
    let poses =
        "100.0 0 0 0 0 0 0 1\n100.5 0 0 0 0 0 0 1\n100.2 0 0 0 0 0 0 1\n101.0 0 0 0 0 0 0 1\n";
    let archive = Bundle::valid().with_file("poses.tum", poses).tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "invalid-poses",
            file: Some("poses.tum"),
            line: Some(3),
            field: Some("timestamp"),
            detail_contains: "does not increase",
        },
    )
    .await;
}

#[tokio::test]
async fn a_frames_row_naming_a_missing_file_is_rejected() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().without("frames/000001.png").tar();
    assert_rejected(
        &server,
        archive,
        TAR,
        Expect {
            status: 422,
            slug: "missing-file",
            file: Some("frames.csv"),
            line: Some(3),
            field: Some("file"),
            detail_contains: "frames/000001.png is missing",
        },
    )
    .await;
}

#[tokio::test]
async fn a_zip_bomb_is_stopped_at_the_unpacked_cap() {
    let server = TestServer::start_with(|c| c.ingest.max_unpacked_bytes = 4 << 20).await;
    // 32 MiB of zeros deflate to about 32 KiB.
    let bomb = Bundle::valid()
        .with_file("frames/zeros.bin", vec![0u8; 32 << 20])
        .zip();
    assert!(bomb.len() < 200 * 1024, "the bomb is {} bytes", bomb.len());
    assert_rejected(
        &server,
        bomb,
        ZIP,
        Expect {
            status: 413,
            slug: "unpacked-too-large",
            file: Some("frames/zeros.bin"),
            line: None,
            field: None,
            detail_contains: "unpacks to more than 4194304 bytes",
        },
    )
    .await;
}

#[tokio::test]
async fn media_types_are_checked_against_the_body() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().tar_gz();
    assert_rejected(
        &server,
        archive.clone(),
        ZIP,
        Expect {
            status: 415,
            slug: "unsupported-media-type",
            file: None,
            line: None,
            field: None,
            detail_contains: "Content-Type says application/zip but the body is a tar.gz archive",
        },
    )
    .await;
    assert_rejected(
        &server,
        archive,
        "application/octet-stream",
        Expect {
            status: 415,
            slug: "unsupported-media-type",
            file: None,
            line: None,
            field: None,
            detail_contains: "is not accepted",
        },
    )
    .await;
}

#[tokio::test]
async fn a_gzip_bomb_is_stopped_at_the_unpacked_cap() {
    let server = TestServer::start_with(|c| c.ingest.max_unpacked_bytes = 4 << 20).await;
    let bomb = Bundle::valid()
        .with_file("frames/zeros.bin", vec![0u8; 32 << 20])
        .tar_gz();
    assert!(bomb.len() < 1 << 20, "the bomb is {} bytes", bomb.len());
    assert_rejected(
        &server,
        bomb,
        GZIP,
        Expect {
            status: 413,
            slug: "unpacked-too-large",
            file: Some("frames/zeros.bin"),
            line: None,
            field: None,
            detail_contains: "unpacks to more than",
        },
    )
    .await;
}

#[tokio::test]
async fn a_long_name_bomb_is_refused_at_its_header() {
    let server = TestServer::start().await;
    // A GNU long-name entry claiming 3 GiB, followed by 64 MiB of real zeros (the `tar` crate
    // would read them all into one buffer), then a valid bundle: a 64 kB tar.gz.
    let mut header = tar::Header::new_gnu();
    header.set_path("././@LongLink").unwrap();
    header.set_entry_type(tar::EntryType::GNULongName);
    header.set_size(3 << 30);
    header.set_cksum();
    let mut stream = header.as_bytes().to_vec();
    stream.extend(vec![0u8; 64 << 20]);
    stream.extend(Bundle::valid().tar());
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &stream).unwrap();
    let bomb = gz.finish().unwrap();
    assert!(bomb.len() < 1 << 20, "the bomb is {} bytes", bomb.len());
    assert_rejected(
        &server,
        bomb,
        GZIP,
        Expect {
            status: 413,
            slug: "unpacked-too-large",
            file: None,
            line: None,
            field: None,
            detail_contains: "a GNU long name entry claims 3221225472 bytes",
        },
    )
    .await;
}

#[tokio::test]
async fn concurrent_uploads_of_one_archive_store_one_recording() {
    let server = TestServer::start().await;
    let archive = Bundle::valid().tar();
    let (a, b) = tokio::join!(
        server.upload(archive.clone(), TAR),
        server.upload(archive.clone(), TAR)
    );
    let mut statuses = [a.status().as_u16(), b.status().as_u16()];
    statuses.sort();
    assert_eq!(statuses, [200, 201]);
    let a: Value = a.json().await.unwrap();
    let b: Value = b.json().await.unwrap();
    assert_eq!(a["id"], b["id"]);
    let snapshot = server.snapshot().await;
    assert_eq!(snapshot.rows["recordings"], 1);
    assert_eq!(snapshot.blobs.len(), Bundle::valid().files.len() + 1);
    assert!(snapshot.tmp.is_empty());
}

/// Starts uploading `archive` in two halves: the second goes only once `release` completes.
/// The receiver fires when the first half has been sent.
fn upload_in_halves(
    server: &TestServer,
    archive: Vec<u8>,
    release: impl std::future::Future<Output = ()> + Send + 'static,
) -> (
    tokio::task::JoinHandle<reqwest::Result<reqwest::Response>>,
    tokio::sync::oneshot::Receiver<()>,
) {
    upload_in_halves_to(
        &server.client,
        server.url("/v1/recordings"),
        &server.upload_token,
        archive,
        release,
    )
}

/// [`upload_in_halves`] to any server's upload URL.
fn upload_in_halves_to(
    client: &reqwest::Client,
    url: String,
    token: &str,
    archive: Vec<u8>,
    release: impl std::future::Future<Output = ()> + Send + 'static,
) -> (
    tokio::task::JoinHandle<reqwest::Result<reqwest::Response>>,
    tokio::sync::oneshot::Receiver<()>,
) {
    let (sent_half_tx, sent_half_rx) = tokio::sync::oneshot::channel::<()>();
    let half = archive.len() / 2;
    let first = archive[..half].to_vec();
    let second = archive[half..].to_vec();
    let release: std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>> =
        Box::pin(release);
    let body = futures::stream::unfold(
        (0, Some(sent_half_tx), Some(release)),
        move |(step, tx, release)| {
            let (first, second) = (first.clone(), second.clone());
            async move {
                match step {
                    0 => Some((Ok::<_, std::io::Error>(first), (1, tx, release))),
                    1 => {
                        if let Some(tx) = tx {
                            let _ = tx.send(());
                        }
                        if let Some(release) = release {
                            release.await;
                        }
                        Some((Ok(second), (2, None, None)))
                    }
                    _ => None,
                }
            }
        },
    );
    let request = client
        .post(url)
        .bearer_auth(token)
        .header("content-type", TAR)
        .body(reqwest::Body::wrap_stream(body))
        .send();
    (tokio::spawn(request), sent_half_rx)
}

#[tokio::test]
async fn an_upload_in_flight_finishes_during_graceful_shutdown() {
    let mut server = TestServer::start().await;
    // The body's second half comes only after the shutdown has begun.
    let (upload, sent_half) = upload_in_halves(
        &server,
        Bundle::valid().tar(),
        tokio::time::sleep(std::time::Duration::from_millis(300)),
    );
    sent_half.await.unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    server.shutdown().await;
    let response = upload.await.unwrap().unwrap();
    assert_eq!(response.status().as_u16(), 201);
}

/// A worker started on the same data directory while an upload streams and unpacks (it opens
/// the store, which sweeps temp files) leaves the upload's files alone: the upload succeeds.
#[tokio::test]
async fn an_upload_in_flight_survives_a_worker_starting() {
    let server = TestServer::start().await;
    let (worker_up_tx, worker_up_rx) = tokio::sync::oneshot::channel::<()>();
    let (upload, sent_half) = upload_in_halves(&server, Bundle::valid().tar(), async {
        let _ = worker_up_rx.await;
    });
    sent_half.await.unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    let in_flight = server.snapshot().await.tmp;
    assert!(
        !in_flight.is_empty(),
        "the upload's temp file should be on disk"
    );
    // What `terrasense worker --data-dir` does first, in another process.
    let (_data_dir, _db, _blobs) = server.open_store().await;
    for file in &in_flight {
        assert!(
            server.blobs_dir().join(file).exists(),
            "{file} was swept by the starting worker"
        );
    }
    worker_up_tx.send(()).unwrap();
    let response = upload.await.unwrap().unwrap();
    assert_eq!(response.status().as_u16(), 201);
}

#[tokio::test]
async fn a_stalled_upload_times_out_with_408() {
    let server = TestServer::start_with(|c| {
        c.ingest.upload_body_timeout = std::time::Duration::from_millis(200)
    })
    .await;
    let before = server.snapshot().await;
    let archive = Bundle::valid().tar();
    let first = archive[..archive.len() / 2].to_vec();
    let body = futures::stream::unfold(0, move |step| {
        let first = first.clone();
        async move {
            match step {
                0 => Some((Ok::<_, std::io::Error>(first), 1)),
                1 => {
                    tokio::time::sleep(std::time::Duration::from_secs(2)).await;
                    None
                }
                _ => None,
            }
        }
    });
    let response = server
        .client
        .post(server.url("/v1/recordings"))
        .bearer_auth(&server.upload_token)
        .header("content-type", TAR)
        .body(reqwest::Body::wrap_stream(body))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 408);
    assert_eq!(
        problem(response).await["type"],
        "urn:terrasense:problem:timeout"
    );
    assert_eq!(server.snapshot().await, before);
}

/// Issue 16: a disk that fills during an upload gives a 507 problem, stores nothing of it,
/// and the service goes on serving reads and, once space is free, uploads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_during_an_upload_is_a_507_and_stores_nothing() {
    let Some((_disk, data_dir)) = SmallDisk::mount_or_skip(12) else {
        return;
    };
    let small_sim = tempfile::tempdir().unwrap();
    let small = terrasense::simulate::simulate(&sim_params(2, 0.1), small_sim.path()).unwrap();
    let big_sim = tempfile::tempdir().unwrap();
    let big = terrasense::simulate::simulate(&sim_params(3, 1.5), big_sim.path()).unwrap();
    let big_bytes = std::fs::read(&big.bundle_tar).unwrap();
    assert!(
        big_bytes.len() > 12 << 20,
        "{} bytes fit the disk",
        big_bytes.len()
    );

    let mut server = TestServer::start_in(data_dir, |_| {}).await;
    let before = server.snapshot().await;
    let response = server.upload(big_bytes, TAR).await;
    assert_eq!(response.status().as_u16(), 507);
    let problem: Value = response.json().await.unwrap();
    assert_eq!(
        problem["type"], "urn:terrasense:problem:storage-full",
        "{problem}"
    );
    assert_eq!(
        server.snapshot().await,
        before,
        "nothing of the upload is kept"
    );
    assert_eq!(server.get("/v1/recordings").await.status().as_u16(), 200);
    // The failed upload's space is free again: a small drive goes in.
    let response = server
        .upload(std::fs::read(&small.bundle_tar).unwrap(), TAR)
        .await;
    assert_eq!(
        response.status().as_u16(),
        201,
        "{}",
        response.text().await.unwrap()
    );
    server.shutdown().await;
}

fn sim_params(seed: u64, minutes: f64) -> terrasense::simulate::SimParams {
    terrasense::simulate::SimParams {
        seed,
        minutes,
        condition: terrasense::simulate::Condition::Day,
        dense_gt: false,
        snr_db: 20.0,
        campus: 0,
        terrains: 5,
    }
}

/// Issue 16: `kill -9` of `serve` in the middle of an upload, then a restart: no row of the
/// upload, its temp file swept, and the same upload goes in whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_killed_mid_upload_restarts_clean() {
    let data = tempfile::tempdir().unwrap();
    let token = std::process::Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .args(["token", "create", "--scope", "upload,read", "--data-dir"])
        .arg(data.path())
        .output()
        .unwrap();
    assert!(token.status.success());
    let token = String::from_utf8(token.stdout).unwrap().trim().to_string();
    let archive = Bundle::valid().tar();
    let client = reqwest::Client::new();

    let first = ServeProcess::start(data.path()).await;
    let (upload, sent_half) = upload_in_halves_to(
        &client,
        format!("{}/v1/recordings", first.url),
        &token,
        archive.clone(),
        std::future::pending(),
    );
    sent_half.await.unwrap();
    // Until the server has written the half to its temp file.
    let tmp = data.path().join("blobs/tmp");
    for _ in 0..100 {
        if files_under(&tmp).iter().any(|f| !f.ends_with(".lock")) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let left = files_under(&tmp);
    assert!(
        left.iter().any(|f| !f.ends_with(".lock")),
        "no temp file to leave: {left:?}"
    );
    first.kill_9();
    assert!(upload.await.unwrap().is_err(), "the killed server answered");

    let second = ServeProcess::start(data.path()).await;
    let listed: Value = client
        .get(format!("{}/v1/recordings", second.url))
        .bearer_auth(&token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed["items"], serde_json::json!([]), "{listed}");
    // Only the new process's own (empty) temp folder and lock remain.
    let after = files_under(&tmp);
    assert!(
        after.iter().all(|f| f.ends_with(".lock")) && after.len() == 1,
        "before the kill {left:?}, after the restart {after:?}"
    );
    let response = client
        .post(format!("{}/v1/recordings", second.url))
        .bearer_auth(&token)
        .header("content-type", TAR)
        .body(archive)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 201);
}

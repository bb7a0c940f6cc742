//! The dashboard in a real browser (issue 13): a live server with auth on, a simulated drive and
//! a dataset of it, and headless Chromium (Debian's `chromium`, driven by Python's Playwright
//! from the project's venv) that signs in, reads the fleet, uploads a bundle, starts a tiny
//! pipeline from the jobs page and watches its progress move, and plans a route on its map by
//! two clicks whose cost matches `POST /v1/routes`, plays clips on the recording and clustering
//! pages, and shows an upload-only token its 403 in words; no page may log a console error
//! (tests/browser/dashboard.py).
//!
//! `make setup` installs both (scripts/setup-venv.sh). Screenshots of every page go to
//! `target/dashboard-screenshots/`, or to `TERRASENSE_SCREENSHOTS` (`make screenshots` refreshes
//! docs/img/).

mod api_support;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use api_support::{create_dataset, problem, tiny_pipeline, upload_simulated, Bundle, TestServer};
use terrasense::simulate::{Condition, SimParams};
use terrasense::store::tokens::{create_token, Scope};

const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");

/// What drives the browser, from the environment or the project's defaults.
struct Browser {
    python: PathBuf,
    chromium: PathBuf,
}

impl Browser {
    /// Both must exist: `make setup` installs them, and a missing one fails with how to get it.
    fn find() -> Self {
        let from_env = |name: &str, default: PathBuf| {
            std::env::var_os(name).map(PathBuf::from).unwrap_or(default)
        };
        let browser = Self {
            python: from_env(
                "TERRASENSE_BROWSER_PYTHON",
                Path::new(MANIFEST_DIR).join(".venv/bin/python"),
            ),
            chromium: from_env("TERRASENSE_CHROMIUM", PathBuf::from("/usr/bin/chromium")),
        };
        assert!(
            browser.chromium.exists(),
            "no Chromium at {}: run `make setup` (it installs Debian's chromium) or set TERRASENSE_CHROMIUM",
            browser.chromium.display()
        );
        assert!(
            browser.python.exists(),
            "no Python at {}: run `make setup` (the venv has Playwright) or set TERRASENSE_BROWSER_PYTHON",
            browser.python.display()
        );
        browser
    }
}

fn screenshots_dir() -> PathBuf {
    std::env::var_os("TERRASENSE_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(MANIFEST_DIR).join("target/dashboard-screenshots"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_works_in_a_real_browser() {
    let browser = Browser::find();
    let started = Instant::now();
    let server = TestServer::start_with(|c| c.workers = 1).await;
    let drive = upload_simulated(
        &server,
        SimParams {
            seed: 5,
            minutes: 0.2,
            condition: Condition::Day,
            dense_gt: false,
            snr_db: 20.0,
            campus: 0,
            terrains: 5,
        },
    )
    .await;
    let dataset_id = create_dataset(&server, &[&drive.recording_id], 3).await;
    let token = create_token(&server.db, &Scope::ALL).await.unwrap().secret;
    // A second recording for the page to upload.
    let upload = drive.dir.path().join("tiny-bundle.tar");
    std::fs::write(&upload, Bundle::valid().tar()).unwrap();

    let mut child = tokio::process::Command::new(&browser.python)
        .arg(Path::new(MANIFEST_DIR).join("tests/browser/dashboard.py"))
        .arg("--url")
        .arg(server.url(""))
        .args(["--token", &token])
        .args(["--recording", &drive.recording_id])
        .args(["--dataset", &dataset_id])
        .args(["--params", &browser_pipeline().to_string()])
        .arg("--upload")
        .arg(&upload)
        .arg("--chromium")
        .arg(&browser.chromium)
        .arg("--screenshots")
        .arg(screenshots_dir())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let status = tokio::time::timeout(Duration::from_secs(600), child.wait())
        .await
        .expect("the browser checks did not finish within 10 minutes")
        .unwrap();
    assert!(status.success(), "the browser checks failed: {status}");
    check_scatter_routes(&server, &drive.recording_id).await;
    eprintln!(
        "dashboard browser test: {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

/// The routes behind the scatter, the galleries and the class shares, once the pipeline ran:
/// a point's `patch` flag is what the patch route answers, the recording's class shares count
/// its assignments, and bad input gets problem documents.
/// Patches of this side, not preprocessing's default 1 m: the clustering page must show the
/// patches the audio model learnt from.
const PATCH_SIDE_M: f64 = 0.8;

/// The tiny pipeline the page starts, with its own patch side.
fn browser_pipeline() -> serde_json::Value {
    let mut params = tiny_pipeline(2);
    params["preprocess"] = serde_json::json!({ "patch_side_m": PATCH_SIDE_M });
    params
}

/// Width and height of a PNG (its IHDR).
fn png_size(bytes: &[u8]) -> (u32, u32) {
    let be = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    (be(16), be(20))
}

async fn check_scatter_routes(server: &TestServer, recording_id: &str) {
    let json = |r: reqwest::Response| async move {
        assert_eq!(r.status().as_u16(), 200);
        r.json::<serde_json::Value>().await.unwrap()
    };
    let clusterings = json(server.get("/v1/clusterings").await).await;
    // The newest (oldest first): the one the drive's class shares come from.
    let items = clusterings["items"].as_array().unwrap();
    let clustering = items[items.len() - 1]["id"].as_str().unwrap().to_string();
    let points = json(
        server
            .get(&format!("/v1/clusterings/{clustering}/points"))
            .await,
    )
    .await;
    let items = points["items"].as_array().unwrap();
    assert_eq!(points["total"].as_u64(), Some(items.len() as u64));
    assert_eq!(
        points["patch_side_m"].as_f64(),
        Some(PATCH_SIDE_M),
        "{points}"
    );
    let mut sides = std::collections::BTreeSet::new();
    for point in items.iter().filter(|p| p["recording_id"] == recording_id) {
        let path = format!(
            "/v1/recordings/{recording_id}/clips/{}/patch.png?clip_seconds={}&patch_side_m={}",
            point["clip_index"], points["clip_seconds"], points["patch_side_m"]
        );
        let response = server.get(&path).await;
        if point["patch"] == true {
            assert_eq!(response.status().as_u16(), 200, "{path}");
            let bytes = response.bytes().await.unwrap();
            assert!(bytes.starts_with(b"\x89PNG"), "{path}");
            sides.insert(png_size(&bytes));
        } else {
            assert_eq!(problem(response).await["status"], 422, "{path}");
        }
    }
    // One patch size, and a smaller side cuts a smaller patch: the side asked for is the one
    // cut (a smaller square inside a visible one is visible).
    let [(width, height)] = sides.into_iter().collect::<Vec<_>>()[..] else {
        panic!("no patch, or patches of several sizes");
    };
    assert_eq!(width, height);
    let with_patch = items
        .iter()
        .find(|p| p["recording_id"] == recording_id && p["patch"] == true)
        .unwrap();
    let half_side = server
        .get(&format!(
            "/v1/recordings/{recording_id}/clips/{}/patch.png?clip_seconds={}&patch_side_m={}",
            with_patch["clip_index"],
            points["clip_seconds"],
            PATCH_SIDE_M / 2.0
        ))
        .await;
    assert_eq!(half_side.status().as_u16(), 200);
    let half_width = png_size(&half_side.bytes().await.unwrap()).0;
    assert!(
        half_width.abs_diff(width / 2) <= 1,
        "{width} px at {PATCH_SIDE_M} m, {half_width} px at half of it"
    );
    let thinned = json(
        server
            .get(&format!("/v1/clusterings/{clustering}/points?limit=3"))
            .await,
    )
    .await;
    // Every `step`-th clip, from the first.
    let step = items.len().div_ceil(3);
    let thinned = thinned["items"].as_array().unwrap();
    assert_eq!(thinned.len(), items.len().div_ceil(step));
    assert!(thinned
        .iter()
        .zip(items.iter().step_by(step))
        .all(|(a, b)| a == b));

    let recording = json(server.get(&format!("/v1/recordings/{recording_id}")).await).await;
    let shares = &recording["class_shares"];
    assert_eq!(shares["clustering_id"], clustering.as_str(), "{recording}");
    let assigned = items
        .iter()
        .filter(|p| p["recording_id"] == recording_id)
        .count();
    assert_eq!(shares["clips"].as_u64(), Some(assigned as u64), "{shares}");

    for (path, status) in [
        (format!("/v1/clusterings/{clustering}/points?limit=0"), 400),
        (
            format!("/v1/clusterings/{clustering}/points?limit=20001"),
            400,
        ),
        (format!("/v1/clusterings/{clustering}/points?page=2"), 400),
        ("/v1/clusterings/nope/points".to_string(), 404),
        (
            format!("/v1/recordings/{recording_id}/clips/100000/patch.png"),
            404,
        ),
        (
            format!("/v1/recordings/{recording_id}/clips/0/patch.png?clip_seconds=60"),
            422,
        ),
        ("/v1/recordings/nope/clips/0/patch.png".to_string(), 404),
        (
            format!("/v1/recordings/{recording_id}/clips/0/patch.png?patch_side_m=9"),
            422,
        ),
    ] {
        let body = problem(server.get(&path).await).await;
        assert_eq!(body["status"], status, "{path}: {body}");
    }
}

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

use api_support::{create_dataset, tiny_pipeline, upload_simulated, Bundle, TestServer};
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
        .args(["--params", &tiny_pipeline(2).to_string()])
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
    eprintln!(
        "dashboard browser test: {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

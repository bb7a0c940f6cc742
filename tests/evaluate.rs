//! `terrasense evaluate` from files: a hand-made ground-truth folder and hand-made service
//! outputs whose scores are worked out below, run through the CLI binary and its JSON.

use std::path::Path;
use std::process::Command;

use serde_json::{json, Value};

const CLASSES: [&str; 5] = ["asphalt", "grass", "cobblestone", "parking_lot", "gravel"];

fn write_png(path: &Path, width: u32, height: u32, pixels: Vec<u8>) {
    image::GrayImage::from_raw(width, height, pixels)
        .unwrap()
        .save(path)
        .unwrap();
}

/// A 4 x 2 world of 1 m cells (row 0 at the top): [[1, 1, 1, 1], [0, 0, 2, 0]]; 6 clips of
/// classes 0, 0, 1, 2, 2, 4 (clip 5 has purity 0.6); 2 frames with 3 x 2 dense masks.
fn write_gt(dir: &Path) {
    std::fs::create_dir_all(dir.join("masks")).unwrap();
    let meta = json!({
        "format": "terrasense-gt/1", "seed": 1, "minutes": 1.0, "condition": "day",
        "snr_db": 20.0, "classes": CLASSES, "clip_seconds": 0.5,
        "bev": {"x_min_m": 1.0, "x_max_m": 1.04, "y_min_m": -0.03, "y_max_m": 0.03,
                "resolution_m": 0.02},
        "dense_gt": true
    });
    std::fs::write(dir.join("meta.json"), meta.to_string()).unwrap();
    let world = json!({"resolution": 1.0, "origin": [0.0, 0.0], "width": 4, "height": 2});
    std::fs::write(dir.join("world.json"), world.to_string()).unwrap();
    write_png(&dir.join("world.png"), 4, 2, vec![1, 1, 1, 1, 0, 0, 2, 0]);
    let mut clips = String::from("clip_index,t_start,t_end,class,purity\n");
    for (k, (class, purity)) in [(0, 1.0), (0, 1.0), (1, 0.95), (2, 1.0), (2, 0.9), (4, 0.6)]
        .iter()
        .enumerate()
    {
        let t = 100.0 + 0.5 * k as f64;
        clips.push_str(&format!("{k},{t},{},{class},{purity}\n", t + 0.5));
    }
    std::fs::write(dir.join("clips.csv"), clips).unwrap();
    std::fs::write(
        dir.join("frames.csv"),
        "frame_index,timestamp,mask\n0,100.2,masks/000000.png\n1,100.7,masks/000001.png\n",
    )
    .unwrap();
    // Truth masks (3 wide, 2 high); 255 = unseen.
    write_png(
        &dir.join("masks/000000.png"),
        3,
        2,
        vec![0, 0, 1, 1, 1, 255],
    );
    write_png(&dir.join("masks/000001.png"), 3, 2, vec![2, 2, 2, 0, 0, 0]);
}

fn evaluate(args: &[&str], out: &Path) -> Value {
    let output = Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .arg("evaluate")
        .args(args)
        .arg("--json")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("clip accuracy"), "table: {stdout}");
    serde_json::from_slice(&std::fs::read(out).unwrap()).unwrap()
}

fn close(v: &Value, expected: f64) {
    let got = v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    assert!((got - expected).abs() < 1e-9, "{got} != {expected}");
}

/// Clusters are the classes permuted: class c ↦ cluster (c + 2) mod 5.
fn permuted(class: usize) -> usize {
    (class + 2) % 5
}

fn write_assignments(path: &Path, clusters: &[usize]) {
    let rows: Vec<Value> = clusters
        .iter()
        .enumerate()
        .map(|(k, c)| {
            json!({"recording_id": "rec-1", "clip_index": k, "t_start": 100.0 + 0.5 * k as f64,
                   "t_end": 100.5 + 0.5 * k as f64, "cluster": c})
        })
        .collect();
    std::fs::write(path, Value::Array(rows).to_string()).unwrap();
}

#[test]
fn a_permuted_perfect_clustering_scores_one() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    write_gt(&gt);
    let assignments = tmp.path().join("assignments.json");
    let clusters: Vec<usize> = [0, 0, 1, 2, 2, 4].iter().map(|c| permuted(*c)).collect();
    write_assignments(&assignments, &clusters);
    let report = evaluate(
        &[
            "--gt",
            gt.to_str().unwrap(),
            "--assignments",
            assignments.to_str().unwrap(),
        ],
        &tmp.path().join("out.json"),
    );
    let clips = &report["clips"];
    close(&clips["all"]["accuracy"], 1.0);
    close(&clips["all"]["nmi"], 1.0);
    close(&clips["pure"]["accuracy"], 1.0);
    assert_eq!(clips["all"]["clips"], 6);
    // Clip 5 (purity 0.6) is left out of the pure subset.
    assert_eq!(clips["pure"]["clips"], 5);
    assert_eq!(clips["recording_id"], "rec-1");
    // Cluster 2 stands for class 0 (asphalt), cluster 1 for class 4 (gravel).
    assert_eq!(clips["all"]["matching"]["cluster_to_class"][2], 0);
    assert_eq!(clips["all"]["matching"]["cluster_to_class"][1], 4);
}

#[test]
fn masks_map_and_route_give_the_hand_worked_scores() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    write_gt(&gt);
    // One clip wrong: clip 1 (class 0) put in class 1's cluster. Matching is still the
    // permutation (asphalt keeps 1 of 2, the others all theirs): accuracy 5/6.
    let assignments = tmp.path().join("assignments.json");
    let mut clusters: Vec<usize> = [0, 0, 1, 2, 2, 4].iter().map(|c| permuted(*c)).collect();
    clusters[1] = permuted(1);
    write_assignments(&assignments, &clusters);

    // Predicted masks in cluster indices; mapped back to classes they read
    // frame 0: [0, 1, 1, 1, 1, 255]  against truth [0, 0, 1, 1, 1, 255]
    // frame 1: [2, 2, 0, 0, 0, 255]  against truth [2, 2, 2, 0, 0, 0]
    // Pixel 5 is ignored in both; 10 scored, 8 correct (f0 p1 and f1 p2 wrong).
    // Class 0: TP 3 (f0 p0, f1 p3, f1 p4), FP 1 (f1 p2), FN 1 (f0 p1) → IoU 3/5.
    // Class 1: TP 3, FP 1 (f0 p1), FN 0 → 3/4. Class 2: TP 2, FP 0, FN 1 (f1 p2) → 2/3.
    // Classes 3 and 4 appear in neither: no IoU, left out of the mean.
    let masks = tmp.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    let to_clusters = |classes: &[u8]| -> Vec<u8> {
        classes
            .iter()
            .map(|c| {
                if *c == 255 {
                    255
                } else {
                    permuted(*c as usize) as u8
                }
            })
            .collect()
    };
    write_png(
        &masks.join("000000.png"),
        3,
        2,
        to_clusters(&[0, 1, 1, 1, 1, 255]),
    );
    write_png(
        &masks.join("000001.png"),
        3,
        2,
        to_clusters(&[2, 2, 0, 0, 0, 255]),
    );

    // Weak labels: frame 0 labels pixels 0 and 1 as class 0 (truth 0, 0) → 2 of 2;
    // frame 1 labels pixel 2 as class 0 (truth 2) → recall 2/3.
    let weak = tmp.path().join("weak");
    std::fs::create_dir_all(&weak).unwrap();
    write_png(
        &weak.join("000000.png"),
        3,
        2,
        to_clusters(&[0, 0, 255, 255, 255, 255]),
    );
    write_png(
        &weak.join("000001.png"),
        3,
        2,
        to_clusters(&[255, 255, 0, 255, 255, 255]),
    );

    // A map at the world's resolution, shifted by one column to the right (origin x = 1):
    // it covers world columns 1..3 plus one cell off the world. Mapped to classes:
    // [[1, 1, 1, 1], [0, 2, 2, 255]]; map column 3 lies off the world, map cell (1,3) is unknown.
    // Compared: world cells (0,1),(0,2),(0,3),(1,1),(1,2),(1,3) = 6; wrong: map cell (1,2) on
    // world cell (1,3), predicted 2, true 0 → accuracy 5/6; coverage 6 of 8 known cells = 0.75.
    let map_json = tmp.path().join("map.json");
    std::fs::write(
        &map_json,
        json!({"resolution": 1.0, "origin": [1.0, 0.0], "width": 4, "height": 2,
               "num_classes": 5})
        .to_string(),
    )
    .unwrap();
    let map_png = tmp.path().join("classes.png");
    write_png(&map_png, 4, 2, to_clusters(&[1, 1, 1, 1, 0, 2, 2, 255]));

    // Costs: grass 4, cobblestone impassable, asphalt 1 (left out). A route straight along
    // the grass row from cell (0,0) to (0,3): 3 moves at 4 = 12. The optimum (checked by brute
    // force): down (1+4)/2 = 2.5, along the asphalt 1, diagonally over the cobblestone into
    // grass √2·2.5, along the grass 4: 7.5 + 2.5√2 ≈ 11.036.
    let route = tmp.path().join("route.json");
    std::fs::write(
        &route,
        json!({"path": [[0.5, 1.5], [1.5, 1.5], [2.5, 1.5], [3.5, 1.5]], "length_m": 3.0,
               "cost": 12.0})
        .to_string(),
    )
    .unwrap();
    let route_costs = r#"{"grass": 4, "cobblestone": null}"#;

    let report = evaluate(
        &[
            "--gt",
            gt.to_str().unwrap(),
            "--assignments",
            assignments.to_str().unwrap(),
            "--masks-dir",
            masks.to_str().unwrap(),
            "--weak-labels-dir",
            weak.to_str().unwrap(),
            "--map-json",
            map_json.to_str().unwrap(),
            "--map-png",
            map_png.to_str().unwrap(),
            "--route-json",
            route.to_str().unwrap(),
            "--route-costs",
            route_costs,
        ],
        &tmp.path().join("out.json"),
    );
    close(&report["clips"]["all"]["accuracy"], 5.0 / 6.0);
    let m = &report["masks"];
    assert_eq!(m["masks"], 2);
    assert_eq!(m["pixels"], 10);
    close(&m["pixel_accuracy"], 0.8);
    close(&m["per_class_iou"][0], 3.0 / 5.0);
    close(&m["per_class_iou"][1], 3.0 / 4.0);
    close(&m["per_class_iou"][2], 2.0 / 3.0);
    assert!(m["per_class_iou"][3].is_null());
    close(&m["miou"], (3.0 / 5.0 + 3.0 / 4.0 + 2.0 / 3.0) / 3.0);
    close(&report["weak_labels"]["recall"], 2.0 / 3.0);
    close(&report["map"]["accuracy"], 5.0 / 6.0);
    close(&report["map"]["coverage"], 0.75);
    close(&report["route"]["route_cost"], 12.0);
    let optimal = 7.5 + 2.5 * std::f64::consts::SQRT_2;
    close(&report["route"]["optimal_cost"], optimal);
    close(&report["route"]["ratio"], 12.0 / optimal);
}

#[test]
fn a_detour_route_has_a_ratio_above_one() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    write_gt(&gt);
    // From cell (1,0) to (1,1) on asphalt, via the grass row (grass costs 4, by index):
    // (1,0)→(0,0) 1·(1+4)/2 = 2.5, (0,0)→(0,1) 4, (0,1)→(1,1) 2.5: 9. Optimum: 1·1 = 1.
    let route = tmp.path().join("route.json");
    std::fs::write(
        &route,
        json!({"path": [[0.5, 0.5], [0.5, 1.5], [1.5, 1.5], [1.5, 0.5]]}).to_string(),
    )
    .unwrap();
    let out = tmp.path().join("out.json");
    let output = Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .args(["evaluate", "--gt", gt.to_str().unwrap(), "--route-json"])
        .arg(&route)
        .args(["--route-costs", r#"{"1": 4.0}"#, "--json"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    close(&report["route"]["route_cost"], 9.0);
    close(&report["route"]["optimal_cost"], 1.0);
    close(&report["route"]["ratio"], 9.0);
    assert!(report.get("clips").is_none());
}

#[test]
fn masks_without_a_matching_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    write_gt(&gt);
    let output = Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .args(["evaluate", "--gt", gt.to_str().unwrap(), "--masks-dir"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("clip matching"));
}

/// A stand-in for the service: the contract's read endpoints over the files of a test, behind
/// a bearer token, on a free local port.
fn serve_contract_endpoints(dir: std::path::PathBuf, token: &'static str) -> String {
    use axum::extract::{Path as UrlPath, Query, State};
    use axum::http::{header, HeaderMap, StatusCode};
    use axum::response::{IntoResponse, Response};
    use axum::routing::get;

    type Shared = std::sync::Arc<std::path::PathBuf>;
    fn authorised(headers: &HeaderMap, token: &str) -> bool {
        headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            == Some(&format!("Bearer {token}"))
    }
    fn file(path: std::path::PathBuf, mime: &'static str) -> Response {
        match std::fs::read(path) {
            Ok(bytes) => ([(header::CONTENT_TYPE, mime)], bytes).into_response(),
            Err(_) => StatusCode::NOT_FOUND.into_response(),
        }
    }
    let app = axum::Router::new()
        .route(
            "/v1/clusterings/{id}/assignments",
            get(move |State(d): State<Shared>, UrlPath(id): UrlPath<String>, h: HeaderMap| async move {
                if !authorised(&h, token) {
                    return StatusCode::UNAUTHORIZED.into_response();
                }
                file(d.join(format!("{id}.json")), "application/json")
            }),
        )
        .route(
            "/v1/segmentation-models/{id}/masks",
            get(
                move |State(d): State<Shared>,
                      UrlPath(id): UrlPath<String>,
                      Query(q): Query<std::collections::HashMap<String, String>>,
                      h: HeaderMap| async move {
                    if !authorised(&h, token) || q.get("recording_id").map(String::as_str) != Some("rec-1") {
                        return StatusCode::UNAUTHORIZED.into_response();
                    }
                    let frame: usize = q["frame_index"].parse().unwrap();
                    file(d.join(&id).join(format!("{frame:06}.png")), "image/png")
                },
            ),
        )
        .route(
            "/v1/maps/{id}",
            get(move |State(d): State<Shared>, UrlPath(id): UrlPath<String>, h: HeaderMap| async move {
                if !authorised(&h, token) {
                    return StatusCode::UNAUTHORIZED.into_response();
                }
                file(d.join(format!("{id}.json")), "application/json")
            }),
        )
        .route(
            "/v1/maps/{id}/classes.png",
            get(move |State(d): State<Shared>, UrlPath(id): UrlPath<String>, h: HeaderMap| async move {
                if !authorised(&h, token) {
                    return StatusCode::UNAUTHORIZED.into_response();
                }
                file(d.join(format!("{id}.png")), "image/png")
            }),
        )
        .with_state(std::sync::Arc::new(dir));
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap();
    listener.set_nonblocking(true).unwrap();
    std::thread::spawn(move || {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            axum::serve(listener, app).await.unwrap();
        });
    });
    format!("http://{address}")
}

#[test]
fn results_fetched_from_a_service_score_like_files() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt");
    write_gt(&gt);
    let served = tmp.path().join("served");
    std::fs::create_dir_all(served.join("seg-1")).unwrap();
    let clusters: Vec<usize> = [0, 0, 1, 2, 2, 4].iter().map(|c| permuted(*c)).collect();
    write_assignments(&served.join("clu-1.json"), &clusters);
    // Perfect masks for both frames (unseen where the truth is unseen).
    let to_clusters = |classes: &[u8]| -> Vec<u8> {
        classes
            .iter()
            .map(|c| {
                if *c == 255 {
                    255
                } else {
                    permuted(*c as usize) as u8
                }
            })
            .collect()
    };
    write_png(
        &served.join("seg-1/000000.png"),
        3,
        2,
        to_clusters(&[0, 0, 1, 1, 1, 255]),
    );
    write_png(
        &served.join("seg-1/000001.png"),
        3,
        2,
        to_clusters(&[2, 2, 2, 0, 0, 0]),
    );
    // The world itself as the map: accuracy 1, coverage 1.
    std::fs::write(
        served.join("map-1.json"),
        json!({"resolution": 1.0, "origin": [0.0, 0.0], "width": 4, "height": 2,
               "num_classes": 5})
        .to_string(),
    )
    .unwrap();
    write_png(
        &served.join("map-1.png"),
        4,
        2,
        to_clusters(&[1, 1, 1, 1, 0, 0, 2, 0]),
    );
    let url = serve_contract_endpoints(served, "secret");

    let common = [
        "--gt",
        gt.to_str().unwrap(),
        "--url",
        &url,
        "--clustering-id",
        "clu-1",
        "--segmentation-model-id",
        "seg-1",
        "--map-id",
        "map-1",
    ];
    let report = evaluate(
        &[&common[..], &["--token", "secret"]].concat(),
        &tmp.path().join("out.json"),
    );
    close(&report["clips"]["all"]["accuracy"], 1.0);
    assert_eq!(report["masks"]["masks"], 2);
    assert_eq!(report["masks"]["missing_masks"], 0);
    close(&report["masks"]["miou"], 1.0);
    close(&report["map"]["accuracy"], 1.0);
    close(&report["map"]["coverage"], 1.0);

    // A wrong token is an error that names the status, not a silent empty report.
    let output = Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .arg("evaluate")
        .args(common)
        .args(["--token", "wrong"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("401"));
}

/// The simulator's own ground truth, read back through `evaluate`: its clips as a permuted
/// clustering, its dense masks and its world raster as permuted predictions. A short drive
/// hears only some classes; the matching pairs the other clusters and classes arbitrarily
/// (nothing tells them apart), so only the classes heard are sure to score perfectly.
#[test]
fn a_simulated_ground_truth_scores_itself_perfectly() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = tmp.path().join("sim");
    let status = Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .args([
            "simulate",
            "--seed",
            "4",
            "--minutes",
            "0.1",
            "--dense-gt",
            "--out",
        ])
        .arg(&sim)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let gt = sim.join("gt");
    let lut = |v: u8| {
        if v == 255 {
            255
        } else {
            permuted(v as usize) as u8
        }
    };

    let mut clips = csv::Reader::from_path(gt.join("clips.csv")).unwrap();
    let classes: Vec<usize> = clips
        .records()
        .map(|r| r.unwrap()[3].parse::<usize>().unwrap())
        .collect();
    assert!(!classes.is_empty());
    let heard: std::collections::BTreeSet<usize> = classes.iter().copied().collect();
    let clusters: Vec<usize> = classes.iter().map(|c| permuted(*c)).collect();
    let assignments = tmp.path().join("assignments.json");
    write_assignments(&assignments, &clusters);

    let masks = tmp.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    let mut frames = csv::Reader::from_path(gt.join("frames.csv")).unwrap();
    for row in frames.records() {
        let row = row.unwrap();
        let truth = image::open(gt.join(&row[2])).unwrap().into_luma8();
        let (w, h) = truth.dimensions();
        let predicted: Vec<u8> = truth.into_raw().into_iter().map(lut).collect();
        let index: usize = row[0].parse().unwrap();
        write_png(&masks.join(format!("{index:06}.png")), w, h, predicted);
    }
    let world = image::open(gt.join("world.png")).unwrap().into_luma8();
    let (w, h) = world.dimensions();
    let heard_cells = world
        .pixels()
        .filter(|p| heard.contains(&(p.0[0] as usize)))
        .count();
    let heard_share = heard_cells as f64 / (w as f64 * h as f64);
    let map_png = tmp.path().join("classes.png");
    write_png(
        &map_png,
        w,
        h,
        world.into_raw().into_iter().map(lut).collect(),
    );
    let mut map_json: Value =
        serde_json::from_slice(&std::fs::read(gt.join("world.json")).unwrap()).unwrap();
    map_json["num_classes"] = json!(5);
    let map_json_path = tmp.path().join("map.json");
    std::fs::write(&map_json_path, map_json.to_string()).unwrap();

    let report = evaluate(
        &[
            "--gt",
            gt.to_str().unwrap(),
            "--assignments",
            assignments.to_str().unwrap(),
            "--masks-dir",
            masks.to_str().unwrap(),
            "--map-json",
            map_json_path.to_str().unwrap(),
            "--map-png",
            map_png.to_str().unwrap(),
        ],
        &tmp.path().join("out.json"),
    );
    close(&report["clips"]["all"]["accuracy"], 1.0);
    close(&report["clips"]["all"]["nmi"], 1.0);
    assert_eq!(report["clips"]["missing_clips"], 0);
    assert_eq!(report["masks"]["missing_masks"], 0);
    assert!(report["masks"]["pixels"].as_u64().unwrap() > 0);
    for class in &heard {
        let iou = &report["masks"]["per_class_iou"][*class];
        assert!(
            iou.is_null() || iou.as_f64() == Some(1.0),
            "class {class}: {iou}"
        );
    }
    let map_accuracy = report["map"]["accuracy"].as_f64().unwrap();
    assert!(
        map_accuracy >= heard_share - 1e-12,
        "{map_accuracy} < {heard_share}"
    );
    close(&report["map"]["coverage"], 1.0);
}

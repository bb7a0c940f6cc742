//! Costs from sound (issue 17): `"costs": "auto"` in `POST /v1/routes` prices each cluster by
//! the acoustic roughness its clustering measured, so a route crosses the acoustically smoother
//! cluster; the answer says which costs it used; a map whose clustering measured no roughness
//! (one made before) is a 422 `no-roughness`, and its clustering reports `roughness: null`.

mod api_support;

use api_support::{problem, TestServer};
use serde_json::{json, Value};
use terrasense::mapping::{CellEvidence, FusedMap, MapParams, VoteStats};
use terrasense::planning::{ClassGrid, GridGeoref};
use terrasense::store::maps::{save_map, MapLineage, MapRow};
use terrasense::store::models::{
    insert_clustering, insert_model, ClusterRoughness, ModelKind, NewClustering, NewModel,
};

const W: usize = 20;
const H: usize = 10;
const RES: f64 = 0.5;
const ORIGIN: [f64; 2] = [-2.0, 1.0];
/// Row 4, column 2 (class 0), left of the wall.
const START: [f64; 2] = [-0.75, 3.75];
/// Row 5, column 17 (class 0), right of the wall: crossing at row 4 or at row 5 is the same
/// length, so only the wall's costs choose.
const GOAL: [f64; 2] = [6.75, 3.25];
/// The wall's column and the centres (y) of its rows 4 (class 1) and 5 (class 2).
const WALL_X: f64 = -2.0 + 10.5 * RES;
const ROW_4_Y: f64 = 3.75;
const ROW_5_Y: f64 = 3.25;

/// Class 0 everywhere but column 10: class 1 in rows 0–4, class 2 in rows 5–9.
fn grid() -> ClassGrid {
    let mut cells = vec![0u8; W * H];
    for row in 0..H {
        cells[row * W + 10] = if row < 5 { 1 } else { 2 };
    }
    let georef = GridGeoref {
        resolution: RES,
        origin: ORIGIN,
        width: W,
        height: H,
    };
    ClassGrid::new(georef, cells).unwrap()
}

/// A clustering `id` of three clusters (with `roughness`, or none as before it was measured),
/// the segmentation model `model_id` it labelled, and a map of that model.
async fn map_of_clustering(
    server: &TestServer,
    id: &str,
    model_id: &str,
    roughness: Option<Vec<ClusterRoughness>>,
) -> MapRow {
    insert_clustering(
        &server.db,
        &NewClustering {
            id: id.into(),
            dataset_id: None,
            audio_model_id: None,
            job_id: None,
            num_classes: 3,
            path: format!("clusterings/{id}"),
            metrics_json: "{}".into(),
            assignments: Vec::new(),
            roughness,
        },
    )
    .await
    .unwrap();
    insert_model(
        &server.db,
        &NewModel {
            id: model_id.into(),
            kind: ModelKind::Segmentation,
            dataset_id: None,
            job_id: None,
            parent_id: None,
            clustering_id: Some(id.into()),
            path: format!("models/{model_id}"),
            config_json: "{}".into(),
            metrics_json: "{}".into(),
        },
    )
    .await
    .unwrap();
    let map = FusedMap {
        evidence: CellEvidence::certain(&grid()),
        grid: grid(),
        num_classes: 3,
        params: MapParams::default(),
        stats: VoteStats::default(),
    };
    let lineage = MapLineage {
        dataset_id: None,
        segmentation_model_id: Some(model_id.into()),
        job_id: None,
        metrics: json!({}),
    };
    let (data_dir, db, blobs) = server.open_store().await;
    save_map(&data_dir, &db, &blobs.tmp_dir(), &map, lineage)
        .await
        .unwrap()
}

fn measured(roughness_db: [f64; 3]) -> Vec<ClusterRoughness> {
    roughness_db
        .iter()
        .map(|&r| ClusterRoughness {
            roughness_db: Some(r),
            clips: 5,
        })
        .collect()
}

async fn route(server: &TestServer, map: &MapRow, costs: Value) -> reqwest::Response {
    server
        .client
        .post(server.url("/v1/routes"))
        .bearer_auth(&server.read_token)
        .json(&json!({"map_id": map.id, "start": START, "goal": GOAL, "costs": costs}))
        .send()
        .await
        .unwrap()
}

/// The y of the path's point in the wall's column.
fn wall_crossing_y(answer: &Value) -> f64 {
    let path = answer["path"].as_array().unwrap();
    let crossing = path
        .iter()
        .find(|p| (p[0].as_f64().unwrap() - WALL_X).abs() < 1e-9)
        .unwrap_or_else(|| panic!("no point in the wall's column: {answer}"));
    crossing[1].as_f64().unwrap()
}

#[tokio::test]
async fn auto_costs_cross_the_acoustically_smoother_cluster() {
    let server = TestServer::start().await;
    // Cluster 2 is 10 dB smoother than cluster 1: auto costs 1, 3 and 2.
    let map = map_of_clustering(&server, "c-1", "m-1", Some(measured([-40.0, -20.0, -30.0]))).await;

    let auto = route(&server, &map, json!("auto")).await;
    assert_eq!(auto.status(), 200);
    let auto: Value = auto.json().await.unwrap();
    assert_eq!(
        auto["costs_used"],
        json!({"0": 1.0, "1": 3.0, "2": 2.0, "unknown": 10.0})
    );
    assert_eq!(wall_crossing_y(&auto), ROW_5_Y, "{auto}");

    // Named costs the other way round cross class 1, and the object form answers as before,
    // with the contract's defaults in `costs_used`.
    let named = route(&server, &map, json!({"1": 2.0, "2": 3.0})).await;
    assert_eq!(named.status(), 200);
    let named: Value = named.json().await.unwrap();
    assert_eq!(
        named["costs_used"],
        json!({"0": 1.0, "1": 2.0, "2": 3.0, "unknown": 10.0})
    );
    assert_eq!(wall_crossing_y(&named), ROW_4_Y, "{named}");

    let clustering: Value = server
        .get("/v1/clusterings/c-1")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(
        clustering["roughness"],
        json!([
            {"roughness_db": -40.0, "clips": 5},
            {"roughness_db": -20.0, "clips": 5},
            {"roughness_db": -30.0, "clips": 5}
        ])
    );
}

#[tokio::test]
async fn auto_costs_on_a_clustering_without_roughness_are_a_422() {
    let server = TestServer::start().await;
    let map = map_of_clustering(&server, "c-old", "m-old", None).await;
    let refused = route(&server, &map, json!("auto")).await;
    assert_eq!(refused.status(), 422);
    let body = problem(refused).await;
    assert!(
        body["type"].as_str().unwrap().ends_with("no-roughness"),
        "{body}"
    );
    assert_eq!(body["field"], "costs");
    let clustering: Value = server
        .get("/v1/clusterings/c-old")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(clustering["roughness"], Value::Null, "{clustering}");
    // The object form still plans on it.
    assert_eq!(route(&server, &map, json!({"1": 2.0})).await.status(), 200);
    // Any other word is not a cost table.
    let bad = route(&server, &map, json!("automatic")).await;
    assert!(bad.status().is_client_error(), "{}", bad.status());
}

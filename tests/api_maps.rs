//! The map and route endpoints over a hand-made map stored through `store::maps::save_map`:
//! metadata and rasters read back, routes are optimal and respect impassable classes, the
//! contract's 422s and 404s, GeoJSON and PNG answers, concurrent route requests (queued for a
//! planning slot) and the per-token rate limit (429 with Retry-After).

mod api_support;

use api_support::{problem, TestServer};
use serde_json::{json, Value};
use terrasense::mapping::{CellEvidence, FusedMap, MapParams, VoteStats};
use terrasense::planning::{
    path_cost, plan_route, Algorithm, ClassGrid, CostTable, GridGeoref, UNKNOWN_CLASS,
};
use terrasense::store::maps::{save_map, MapLineage, MapRow};

const W: usize = 20;
const H: usize = 10;
const RES: f64 = 0.5;
const ORIGIN: [f64; 2] = [-2.0, 1.0];
/// Start in the left half, goal in the right half, both on class 0.
const START: [f64; 2] = [-1.1, 4.4];
const GOAL: [f64; 2] = [7.6, 4.6];

/// Class 0 everywhere; a wall of class 1 down column 10 but for its bottom cell, which is
/// class 2; three unknown cells in the top-left corner.
fn grid() -> ClassGrid {
    let mut cells = vec![0u8; W * H];
    for row in 0..H {
        cells[row * W + 10] = if row == H - 1 { 2 } else { 1 };
    }
    cells[0] = UNKNOWN_CLASS;
    cells[1] = UNKNOWN_CLASS;
    cells[W] = UNKNOWN_CLASS;
    let georef = GridGeoref {
        resolution: RES,
        origin: ORIGIN,
        width: W,
        height: H,
    };
    ClassGrid::new(georef, cells).unwrap()
}

async fn server_with_map() -> (TestServer, MapRow) {
    server_with_map_and(|_| {}).await
}

async fn server_with_map_and(
    configure: impl FnOnce(&mut terrasense::service::ServeConfig),
) -> (TestServer, MapRow) {
    let server = TestServer::start_with(configure).await;
    let lineage = MapLineage {
        dataset_id: None,
        segmentation_model_id: Some("model-1".into()),
        job_id: Some("job-1".into()),
        metrics: json!({"accuracy": 0.93}),
    };
    let row = store(
        &server,
        given_map(grid(), CellEvidence::certain(&grid())),
        lineage,
    )
    .await;
    (server, row)
}

fn given_map(grid: ClassGrid, evidence: CellEvidence) -> FusedMap {
    FusedMap {
        evidence,
        grid,
        num_classes: 3,
        params: MapParams::default(),
        stats: VoteStats::default(),
    }
}

/// Stores `map` as the `build_map` job would, through a second handle on the server's
/// database, as a separate worker process would have.
async fn store(server: &TestServer, map: FusedMap, lineage: MapLineage) -> MapRow {
    let (data_dir, db, blobs) = server.open_store().await;
    save_map(&data_dir, &db, &blobs.tmp_dir(), &map, lineage)
        .await
        .unwrap()
}

async fn route(server: &TestServer, body: Value) -> reqwest::Response {
    route_with(server, "", None, body).await
}

async fn route_with(
    server: &TestServer,
    query: &str,
    accept: Option<&str>,
    body: Value,
) -> reqwest::Response {
    let mut request = server
        .client
        .post(server.url(&format!("/v1/routes{query}")))
        .bearer_auth(&server.read_token)
        .json(&body);
    if let Some(accept) = accept {
        request = request.header("accept", accept);
    }
    request.send().await.unwrap()
}

fn walled_costs(map_id: &str) -> Value {
    json!({"map_id": map_id, "start": START, "goal": GOAL, "costs": {"1": null, "unknown": 10.0}})
}

#[tokio::test]
async fn map_metadata_and_rasters_read_back() {
    let (server, row) = server_with_map().await;
    let response = server.get(&format!("/v1/maps/{}", row.id)).await;
    assert_eq!(response.status(), 200);
    let map: Value = response.json().await.unwrap();
    assert_eq!(map["resolution"], RES);
    assert_eq!(map["origin"], json!(ORIGIN));
    assert_eq!(
        (map["width"].clone(), map["height"].clone()),
        (json!(W), json!(H))
    );
    assert_eq!(map["num_classes"], 3);
    assert_eq!(map["job_id"], "job-1");
    assert_eq!(map["metrics"]["accuracy"], 0.93);

    let response = server
        .get(&format!("/v1/maps/{}/classes.png", row.id))
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "image/png");
    let bytes = response.bytes().await.unwrap();
    let image = image::load_from_memory(&bytes).unwrap();
    assert!(matches!(image, image::DynamicImage::ImageLuma8(_)));
    assert_eq!(image.into_luma8().into_raw(), grid().cells());

    let response = server.get(&format!("/v1/maps/{}/color.png", row.id)).await;
    assert_eq!(response.status(), 200);
    let image = image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!((image.width(), image.height()), (W as u32, H as u32));

    let list: Value = server.get("/v1/maps").await.json().await.unwrap();
    assert_eq!(list["items"][0]["id"], json!(row.id));
}

#[tokio::test]
async fn the_route_around_an_impassable_class_is_optimal() {
    let (server, row) = server_with_map().await;
    let response = route(&server, walled_costs(&row.id)).await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    let path: Vec<[f64; 2]> = serde_json::from_value(body["path"].clone()).unwrap();
    let grid = grid();
    let costs = CostTable::from_keys([("1", None)], 3, &[]).unwrap();
    let best = plan_route(&grid, &costs, START, GOAL, Algorithm::Dijkstra).unwrap();
    let cost = body["cost"].as_f64().unwrap();
    assert!(
        (cost - best.cost).abs() <= 1e-9 * best.cost,
        "{cost} vs {}",
        best.cost
    );
    // The answer's cost is its path's cost by the contract's rule, and it never enters class 1.
    assert!((path_cost(&grid, &costs, &path).unwrap() - cost).abs() < 1e-9);
    assert!(path.iter().all(|p| grid.class_at(p[0], p[1]) != Some(1)));
    // It squeezes through the class-2 gap at the bottom of the wall.
    assert!(path.iter().any(|p| grid.class_at(p[0], p[1]) == Some(2)));
    // From the centre of the start's cell to the centre of the goal's.
    let g = grid.georef();
    assert_eq!(
        path[0],
        g.cell_centre(g.cell_at(START[0], START[1]).unwrap())
    );
    assert_eq!(
        path[path.len() - 1],
        g.cell_centre(g.cell_at(GOAL[0], GOAL[1]).unwrap())
    );
    let length: f64 = path
        .windows(2)
        .map(|w| (w[0][0] - w[1][0]).hypot(w[0][1] - w[1][1]))
        .sum();
    assert!((body["length_m"].as_f64().unwrap() - length).abs() < 1e-9);

    // Through the wall when it is merely expensive: a straight line is cheaper than the detour.
    let body: Value = route(
        &server,
        json!({"map_id": row.id, "start": START, "goal": GOAL, "costs": {"1": 2.0}}),
    )
    .await
    .json()
    .await
    .unwrap();
    assert!(body["cost"].as_f64().unwrap() < cost);
}

#[tokio::test]
async fn no_path_an_end_off_the_map_and_bad_keys_are_422() {
    let (server, row) = server_with_map().await;
    let closed =
        json!({"map_id": row.id, "start": START, "goal": GOAL, "costs": {"1": null, "2": null}});
    let response = route(&server, closed).await;
    assert_eq!(response.status(), 422);
    assert_eq!(
        problem(response).await["type"],
        "urn:terrasense:problem:no-path"
    );

    let off = json!({"map_id": row.id, "start": START, "goal": [100.0, 4.6]});
    let response = route(&server, off).await;
    assert_eq!(response.status(), 422);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:off-map");
    assert_eq!(body["field"], "goal");

    for key in ["3", "gravel", "01", ""] {
        let bad = json!({"map_id": row.id, "start": START, "goal": GOAL, "costs": {key: 1.0}});
        let response = route(&server, bad).await;
        assert_eq!(response.status(), 422, "key {key:?}");
        let body = problem(response).await;
        assert_eq!(body["type"], "urn:terrasense:problem:invalid-cost");
        assert_eq!(body["field"], format!("costs.{key}"));
    }
    let negative = json!({"map_id": row.id, "start": START, "goal": GOAL, "costs": {"0": -1.0}});
    assert_eq!(route(&server, negative).await.status(), 422);
    let missing_goal = json!({"map_id": row.id, "start": START});
    assert_eq!(route(&server, missing_goal).await.status(), 422);
}

#[tokio::test]
async fn unknown_maps_are_404() {
    let (server, _) = server_with_map().await;
    for path in [
        "/v1/maps/nope",
        "/v1/maps/nope/classes.png",
        "/v1/maps/nope/nav2.pgm",
    ] {
        let response = server.get(path).await;
        assert_eq!(response.status(), 404, "{path}");
        problem(response).await;
    }
    let response = route(
        &server,
        json!({"map_id": "nope", "start": START, "goal": GOAL}),
    )
    .await;
    assert_eq!(response.status(), 404);
    problem(response).await;
}

#[tokio::test]
async fn geojson_and_png_answers() {
    let (server, row) = server_with_map().await;
    let response = route_with(
        &server,
        "",
        Some("application/geo+json"),
        walled_costs(&row.id),
    )
    .await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/geo+json");
    let feature: Value = response.json().await.unwrap();
    assert_eq!(feature["type"], "Feature");
    assert_eq!(feature["geometry"]["type"], "LineString");
    assert_eq!(feature["properties"]["map_id"], json!(row.id));
    let plain: Value = route(&server, walled_costs(&row.id))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(feature["geometry"]["coordinates"], plain["path"]);
    assert_eq!(feature["properties"]["cost"], plain["cost"]);
    assert_eq!(feature["properties"]["length_m"], plain["length_m"]);

    let response = route_with(&server, "?render=png", None, walled_costs(&row.id)).await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "image/png");
    let image = image::load_from_memory(&response.bytes().await.unwrap())
        .unwrap()
        .into_rgb8();
    assert_eq!(image.dimensions(), (W as u32, H as u32));
    // The route's color is on the picture.
    assert!(image.pixels().any(|p| p.0 == [255, 0, 255]));
    let response = route_with(&server, "?render=svg", None, walled_costs(&row.id)).await;
    assert_eq!(response.status(), 422);
}

#[tokio::test]
async fn nav2_pair_describes_the_cost_raster() {
    let (server, row) = server_with_map().await;
    let response = server
        .get(&format!("/v1/maps/{}/nav2.yaml?image=site.pgm", row.id))
        .await;
    assert_eq!(response.status(), 200);
    let yaml = response.text().await.unwrap();
    assert!(yaml.contains("image: site.pgm\n"), "{yaml}");
    assert!(yaml.contains("origin: [-2.0, 1.0, 0.0]\n"), "{yaml}");
    assert!(yaml.contains("resolution: 0.5\n"), "{yaml}");

    let response = server
        .get(&format!("/v1/maps/{}/nav2.pgm?costs=1:null,2:4", row.id))
        .await;
    assert_eq!(response.status(), 200);
    let pgm = response.bytes().await.unwrap();
    let header = b"P5\n# terrasense cost map, mode scale\n20 10\n255\n";
    assert_eq!(&pgm[..header.len()], header);
    let greys = &pgm[header.len()..];
    assert_eq!(greys.len(), W * H);
    assert_eq!(greys[0], 205); // unknown
    assert_eq!(greys[W + 1], 254); // class 0, the cheapest
    assert_eq!(greys[10], 0); // class 1, impassable
    assert_eq!(greys[(H - 1) * W + 10], 90); // class 2, the costliest passable

    let response = server
        .get(&format!("/v1/maps/{}/nav2.pgm?costs=5:1", row.id))
        .await;
    assert_eq!(response.status(), 422);
    assert_eq!(problem(response).await["field"], "costs.5");
}

#[tokio::test]
async fn two_route_requests_at_once_both_succeed() {
    // One planning slot: the second request waits for it instead of failing.
    let (server, row) = server_with_map_and(|c| c.compute.planning_concurrency = 1).await;
    let (a, b) = tokio::join!(
        route(&server, walled_costs(&row.id)),
        route_with(&server, "?render=png", None, walled_costs(&row.id))
    );
    assert_eq!(a.status(), 200);
    assert_eq!(b.status(), 200);
    let unauthenticated = server
        .client
        .post(server.url("/v1/routes"))
        .json(&walled_costs(&row.id))
        .send()
        .await
        .unwrap();
    assert_eq!(unauthenticated.status(), 401);
}

#[tokio::test]
async fn a_token_past_its_budget_gets_429_with_retry_after() {
    let (server, row) = server_with_map_and(|c| {
        c.compute.token_requests_per_second = 0.05;
        c.compute.token_burst = 2;
    })
    .await;
    for _ in 0..2 {
        assert_eq!(route(&server, walled_costs(&row.id)).await.status(), 200);
    }
    let refused = route(&server, walled_costs(&row.id)).await;
    assert_eq!(refused.status(), 429);
    let retry_after: u64 = refused.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=20).contains(&retry_after), "Retry-After {retry_after}");
    assert_eq!(
        refused.headers()["content-type"],
        "application/problem+json"
    );
    let body = problem(refused).await;
    assert_eq!(body["type"], "urn:terrasense:problem:rate-limited");
    assert_eq!(body["status"], 429);
    // The budget is the token's and covers only the routes that compute: reads still pass.
    let read = server
        .client
        .get(server.url(&format!("/v1/maps/{}", row.id)))
        .bearer_auth(&server.read_token)
        .send()
        .await
        .unwrap();
    assert_eq!(read.status(), 200);
    let other_token = server
        .client
        .post(server.url("/v1/routes"))
        .bearer_auth(&server.admin_token)
        .json(&walled_costs(&row.id))
        .send()
        .await
        .unwrap();
    // The admin token has no read scope: past the rate limit (its own bucket), auth refuses it.
    assert_eq!(other_token.status(), 403);
}

/// Route latency over HTTP on a 2000 × 2000 map (a 100 m square at 0.05 m) of three classes in
/// 1 m blocks, corner to corner: the first request decodes the PNG, later ones hit the cache.
/// `cargo test --test api_maps route_latency -- --ignored --nocapture`.
#[tokio::test]
#[ignore]
async fn route_latency_on_a_large_map() {
    use rand::{Rng, SeedableRng};
    let server = TestServer::start().await;
    let n = 2000;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut blocks: Vec<u8> = (0..100 * 100)
        .map(|_| match rng.random_range(0..10) {
            0 => 2,
            1..=3 => 1,
            _ => 0,
        })
        .collect();
    // The start's block (bottom left) and the goal's (top right) passable whatever the draw.
    blocks[99 * 100] = 0;
    blocks[99] = 0;
    let cells: Vec<u8> = (0..n * n)
        .map(|i| blocks[(i / n / 20) * 100 + (i % n) / 20])
        .collect();
    let georef = GridGeoref {
        resolution: 0.05,
        origin: [0.0, 0.0],
        width: n,
        height: n,
    };
    let grid = ClassGrid::new(georef, cells).unwrap();
    let row = store(
        &server,
        given_map(grid.clone(), CellEvidence::certain(&grid)),
        MapLineage::default(),
    )
    .await;
    let body = json!({"map_id": row.id, "start": [0.5, 0.5], "goal": [99.5, 99.5],
        "costs": {"0": 1.0, "1": 5.0, "2": null}});
    for attempt in 0..4 {
        let started = std::time::Instant::now();
        let response = route(&server, body.clone()).await;
        let status = response.status();
        let answer: Value = response.json().await.unwrap();
        println!(
            "request {attempt}: {status} in {:.3} s, cost {}, {} points",
            started.elapsed().as_secs_f64(),
            answer["cost"],
            answer["path"].as_array().map_or(0, Vec::len)
        );
    }
}

/// Issue 16: a map above `--max-route-cells` is refused before it is loaded, with a 422
/// naming the map's size, the limit and what to do; one at the limit is planned.
#[tokio::test]
async fn routes_on_a_map_above_the_cell_limit_are_a_422() {
    let (server, row) = server_with_map_and(|c| c.compute.max_route_cells = W * H - 1).await;
    let response = route(&server, walled_costs(&row.id)).await;
    assert_eq!(response.status(), 422);
    let problem = problem(response).await;
    assert_eq!(
        problem["type"], "urn:terrasense:problem:map-too-large",
        "{problem}"
    );
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains(&format!("{}", W * H)) && detail.contains("--max-route-cells"),
        "{detail}"
    );
    let (server, row) = server_with_map_and(|c| c.compute.max_route_cells = W * H).await;
    assert_eq!(route(&server, walled_costs(&row.id)).await.status(), 200);
}

/// The test map with the class-2 gap in the wall (its only passage) made doubtful.
async fn server_with_doubtful_gap() -> (TestServer, MapRow) {
    let server = TestServer::start().await;
    let grid = grid();
    let mut evidence = CellEvidence::certain(&grid);
    evidence.confidence[(H - 1) * W + 10] = 0.3;
    evidence.observations[(H - 1) * W + 10] = 70_000;
    let row = store(&server, given_map(grid, evidence), MapLineage::default()).await;
    (server, row)
}

async fn layer(server: &TestServer, row: &MapRow, name: &str) -> image::DynamicImage {
    let response = server.get(&format!("/v1/maps/{}/{name}", row.id)).await;
    assert_eq!(response.status(), 200, "{name}");
    image::load_from_memory(&response.bytes().await.unwrap()).unwrap()
}

#[tokio::test]
async fn the_evidence_layers_read_back_and_doubtful_cells_plan_as_unknown() {
    let (server, row) = server_with_doubtful_gap().await;
    let confidence = layer(&server, &row, "confidence.png").await.into_luma8();
    let gap = (10, (H - 1) as u32);
    assert_eq!(confidence.get_pixel(gap.0, gap.1)[0], 77); // round(0.3 · 255)
    assert_eq!(confidence.get_pixel(5, 5)[0], 255);
    assert_eq!(confidence.get_pixel(0, 0)[0], 0); // unknown
    let observations = layer(&server, &row, "observations.png").await.into_luma16();
    assert_eq!(observations.get_pixel(gap.0, gap.1)[0], u16::MAX); // saturated
    assert_eq!(observations.get_pixel(5, 5)[0], 1);

    // Unknown ground impassable: through the gap without a threshold, no way with one.
    let body = |min: Option<f64>| {
        let mut b = json!({"map_id": row.id, "start": START, "goal": GOAL,
                           "costs": {"1": null, "unknown": null}});
        if let Some(min) = min {
            b["min_confidence"] = json!(min);
        }
        b
    };
    assert_eq!(route(&server, body(None)).await.status(), 200);
    assert_eq!(route(&server, body(Some(0.2))).await.status(), 200);
    let refused = route(&server, body(Some(0.5))).await;
    assert_eq!(refused.status(), 422);
    let problem: Value = refused.json().await.unwrap();
    assert!(
        problem["type"].as_str().unwrap().ends_with("no-path"),
        "{problem}"
    );
    let bad = route(&server, body(Some(1.5))).await;
    assert_eq!(bad.status(), 422);
    let problem: Value = bad.json().await.unwrap();
    assert_eq!(problem["field"], "min_confidence");
}

#[tokio::test]
async fn inflation_prices_cells_near_dearer_terrain_and_never_closes_a_passage() {
    let (server, row) = server_with_map().await;
    let body = |inflation: Option<f64>| {
        let mut b = json!({"map_id": row.id, "start": START, "goal": GOAL,
                           "costs": {"1": null, "2": 5.0}});
        if let Some(m) = inflation {
            b["inflation_m"] = json!(m);
        }
        b
    };
    let cost_of = |response: reqwest::Response| async move {
        assert_eq!(response.status(), 200);
        let v: Value = response.json().await.unwrap();
        v["cost"].as_f64().unwrap()
    };
    let plain = cost_of(route(&server, body(None)).await).await;
    assert_eq!(cost_of(route(&server, body(Some(0.0))).await).await, plain);
    // One cell: the gap's neighbours price as class 2 too, and the impassable wall does not
    // spread into the gap, so the route still squeezes through, dearer.
    let inflated = cost_of(route(&server, body(Some(RES))).await).await;
    assert!(inflated > plain, "{inflated} vs {plain}");
    let refused = route(&server, body(Some(100.0))).await;
    assert_eq!(refused.status(), 422);
    let problem: Value = refused.json().await.unwrap();
    assert_eq!(problem["field"], "inflation_m");
}

/// The human step's costs (issue 13): `PUT /v1/clusterings/{id}/costs` checks them as a route
/// request would, keys them by cluster index, and the map of that clustering's model serves
/// them with its legend, where the dashboard starts its route costs.
#[tokio::test]
async fn cluster_costs_are_stored_by_index_and_served_with_the_map() {
    use terrasense::store::models::{
        insert_clustering, insert_model, set_names, ModelKind, NewClustering, NewModel,
    };
    let (server, map) = server_with_map().await;
    let clustering = insert_clustering(
        &server.db,
        &NewClustering {
            id: "clustering-1".into(),
            dataset_id: None,
            audio_model_id: None,
            job_id: None,
            num_classes: 3,
            path: "clusterings/clustering-1".into(),
            metrics_json: "{}".into(),
            assignments: Vec::new(),
            roughness: None,
        },
    )
    .await
    .unwrap();
    let names = [Some("grass".to_string()), None, None];
    set_names(&server.db, &clustering.id, &names).await.unwrap();
    insert_model(
        &server.db,
        &NewModel {
            id: "model-1".into(),
            kind: ModelKind::Segmentation,
            dataset_id: None,
            job_id: None,
            parent_id: None,
            clustering_id: Some(clustering.id.clone()),
            path: "models/model-1".into(),
            config_json: "{}".into(),
            metrics_json: "{}".into(),
        },
    )
    .await
    .unwrap();
    let put = |costs: Value| {
        server
            .client
            .put(server.url("/v1/clusterings/clustering-1/costs"))
            .bearer_auth(&server.admin_token)
            .json(&json!({ "costs": costs }))
            .send()
    };
    let stored: Value = put(json!({"grass": 4.0, "2": null, "unknown": 12.0}))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        stored["costs"],
        json!({"0": 4.0, "2": null, "unknown": 12.0}),
        "{stored}"
    );
    let detail: Value = server
        .get(&format!("/v1/maps/{}", map.id))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(detail["clustering_id"], "clustering-1");
    assert_eq!(detail["costs"], stored["costs"]);
    assert_eq!(detail["classes"][0]["name"], "grass");
    for bad in [
        json!({"7": 1.0}),
        json!({"0": -1.0}),
        json!({"gravel": 1.0}),
    ] {
        let response = put(bad.clone()).await.unwrap();
        assert_eq!(response.status().as_u16(), 422, "{bad}");
        problem(response).await;
    }
}

//! The service around ingestion: auth, problem documents for malformed JSON and unknown
//! routes, datasets, deletes, health and metrics, against a real server.

mod api_support;

use api_support::*;
use serde_json::{json, Value};

async fn upload_valid(server: &TestServer) -> String {
    let response = server
        .upload(Bundle::valid().tar(), "application/x-tar")
        .await;
    assert_eq!(response.status().as_u16(), 201);
    let body: Value = response.json().await.unwrap();
    body["id"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn auth_needs_a_valid_token_with_the_scope() {
    let server = TestServer::start().await;
    let url = server.url("/v1/recordings");

    let none = server.client.get(&url).send().await.unwrap();
    assert_eq!(none.status().as_u16(), 401);
    assert!(none.headers()["www-authenticate"]
        .to_str()
        .unwrap()
        .starts_with("Bearer"));
    let body = problem(none).await;
    assert_eq!(body["type"], "urn:terrasense:problem:unauthenticated");

    let unknown = server
        .client
        .get(&url)
        .bearer_auth("ts_not-a-token")
        .send()
        .await
        .unwrap();
    assert_eq!(unknown.status().as_u16(), 401);
    problem(unknown).await;

    // A read token may not upload, an upload token may not read, neither may create datasets.
    let wrong = server
        .client
        .post(&url)
        .bearer_auth(&server.read_token)
        .header("content-type", "application/x-tar")
        .body(Bundle::valid().tar())
        .send()
        .await
        .unwrap();
    assert_eq!(wrong.status().as_u16(), 403);
    let body = problem(wrong).await;
    assert_eq!(body["type"], "urn:terrasense:problem:missing-scope");
    assert!(body["detail"].as_str().unwrap().contains("upload"));
    let wrong = server
        .client
        .get(&url)
        .bearer_auth(&server.upload_token)
        .send()
        .await
        .unwrap();
    assert_eq!(wrong.status().as_u16(), 403);
    let wrong = server
        .client
        .post(server.url("/v1/datasets"))
        .bearer_auth(&server.read_token)
        .json(&json!({"name": "d", "recording_ids": ["x"]}))
        .send()
        .await
        .unwrap();
    assert_eq!(wrong.status().as_u16(), 403);

    let right = server
        .client
        .get(&url)
        .bearer_auth(&server.read_token)
        .send()
        .await
        .unwrap();
    assert_eq!(right.status().as_u16(), 200);
    let id = upload_valid(&server).await;
    assert_eq!(
        server
            .get(&format!("/v1/recordings/{id}"))
            .await
            .status()
            .as_u16(),
        200
    );
}

#[tokio::test]
async fn auth_off_is_refused_on_a_public_address() {
    let dir = tempfile::tempdir().unwrap();
    let mut config =
        terrasense::service::ServeConfig::new(dir.path(), "0.0.0.0:0".parse().unwrap());
    config.auth = terrasense::service::AuthMode::Off;
    let err = terrasense::service::BoundService::bind(config)
        .await
        .err()
        .unwrap();
    assert!(err.to_string().contains("--auth off is refused"), "{err}");
}

#[tokio::test]
async fn malformed_json_unknown_routes_and_methods_get_problem_documents() {
    let server = TestServer::start().await;
    let response = server
        .client
        .post(server.url("/v1/datasets"))
        .bearer_auth(&server.admin_token)
        .header("content-type", "application/json")
        .body(r#"{"name": "d", "recording_ids": ["#)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 400);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:malformed-json");

    let response = server
        .client
        .post(server.url("/v1/datasets"))
        .bearer_auth(&server.admin_token)
        .json(&json!({"name": "d", "recording_ids": "not-a-list"}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 422);
    let body = problem(response).await;
    assert_eq!(body["field"], "recording_ids", "{body}");

    let response = server.get("/v1/no-such-thing").await;
    assert_eq!(response.status().as_u16(), 404);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:no-route");

    let response = server
        .client
        .put(server.url("/v1/recordings"))
        .bearer_auth(&server.admin_token)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 405);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:method-not-allowed");

    let response = server.get("/v1/recordings/no-such-id").await;
    assert_eq!(response.status().as_u16(), 404);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:not-found");
    // The request id is echoed and named in the problem.
    let response = server
        .client
        .get(server.url("/v1/recordings?limit=0"))
        .bearer_auth(&server.read_token)
        .header("x-request-id", "req-42")
        .send()
        .await
        .unwrap();
    assert_eq!(response.headers()["x-request-id"], "req-42");
    let body = problem(response).await;
    assert_eq!(body["instance"], "urn:terrasense:request:req-42");
    assert_eq!(body["field"], "limit");
}

#[tokio::test]
async fn datasets_are_validated_and_hold_their_recordings() {
    let server = TestServer::start().await;
    let id = upload_valid(&server).await;
    let post = |body: Value| {
        server
            .client
            .post(server.url("/v1/datasets"))
            .bearer_auth(&server.admin_token)
            .json(&body)
            .send()
    };

    let response = post(json!({"name": "d", "recording_ids": [id, "missing"]}))
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 422);
    let body = problem(response).await;
    assert_eq!(body["type"], "urn:terrasense:problem:unknown-recording");
    assert_eq!(body["field"], "recording_ids[1]");

    let response = post(json!({"name": "d", "recording_ids": [id], "num_classes": 1}))
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 422);
    assert_eq!(problem(response).await["field"], "num_classes");
    let response = post(json!({"name": "d", "recording_ids": [id], "clip_seconds": 0.0}))
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 422);
    assert_eq!(problem(response).await["field"], "clip_seconds");
    // K left to the data: "auto" and a known criterion, the criterion only with "auto".
    for (body, field) in [
        (json!({"num_classes": "many"}), "num_classes"),
        (json!({"num_classes": -3}), "num_classes"),
        (
            json!({"num_classes": "auto", "k_criterion": "gap"}),
            "k_criterion",
        ),
        (
            json!({"num_classes": 4, "k_criterion": "silhouette"}),
            "k_criterion",
        ),
        (json!({"k_criterion": "silhouette"}), "k_criterion"),
    ] {
        let mut request = json!({"name": "d", "recording_ids": [id]});
        request
            .as_object_mut()
            .unwrap()
            .extend(body.as_object().unwrap().clone());
        let response = post(request.clone()).await.unwrap();
        assert_eq!(response.status().as_u16(), 422, "{request}");
        let body = problem(response).await;
        assert_eq!(body["field"], field, "{request}: {body}");
    }
    for (criterion, stored) in [
        (None, "silhouette"),
        (Some("prediction_strength"), "prediction_strength"),
    ] {
        let mut request = json!({"name": "auto", "recording_ids": [id], "num_classes": "auto"});
        if let Some(c) = criterion {
            request["k_criterion"] = json!(c);
        }
        let response = post(request).await.unwrap();
        assert_eq!(response.status().as_u16(), 201);
        let created: Value = response.json().await.unwrap();
        let dataset: Value = server
            .get(&format!("/v1/datasets/{}", created["id"].as_str().unwrap()))
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(dataset["num_classes"], "auto", "{dataset}");
        assert_eq!(dataset["k_criterion"], stored, "{dataset}");
    }

    let response = post(json!({"name": "field day", "recording_ids": [id]}))
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 201);
    let dataset_id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let dataset: Value = server
        .get(&format!("/v1/datasets/{dataset_id}"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(dataset["recording_ids"], json!([id]));
    assert_eq!(dataset["num_classes"], 5);
    assert!(dataset.get("k_criterion").is_none(), "{dataset}");
    assert_eq!(dataset["clip_seconds"], 0.5);
    let list: Value = server.get("/v1/datasets").await.json().await.unwrap();
    assert_eq!(list["items"][2]["id"], dataset_id, "{list}");

    // A recording in use cannot be deleted.
    let delete = server
        .client
        .delete(server.url(&format!("/v1/recordings/{id}")))
        .bearer_auth(&server.admin_token)
        .send()
        .await
        .unwrap();
    assert_eq!(delete.status().as_u16(), 409);
    assert_eq!(
        problem(delete).await["type"],
        "urn:terrasense:problem:recording-in-use"
    );
}

#[tokio::test]
async fn deleting_a_recording_keeps_blobs_another_one_shares() {
    let server = TestServer::start().await;
    let empty = server.snapshot().await;
    let bundle = Bundle::valid();
    let a = server.upload(bundle.tar(), "application/x-tar").await;
    let a: Value = a.json().await.unwrap();
    // Same files, another archive: shares every file blob, not the archive blob.
    let b = server.upload(bundle.zip(), "application/zip").await;
    let b: Value = b.json().await.unwrap();
    let both = server.snapshot().await;
    assert_eq!(both.blobs.len(), bundle.files.len() + 2);

    let delete = |id: String| {
        server
            .client
            .delete(server.url(&format!("/v1/recordings/{id}")))
            .bearer_auth(&server.admin_token)
            .send()
    };
    assert_eq!(
        delete(a["id"].as_str().unwrap().into())
            .await
            .unwrap()
            .status()
            .as_u16(),
        204
    );
    let one = server.snapshot().await;
    assert_eq!(one.blobs.len(), bundle.files.len() + 1);
    let b_id = b["id"].as_str().unwrap().to_string();
    assert_eq!(
        server
            .get(&format!("/v1/recordings/{b_id}"))
            .await
            .status()
            .as_u16(),
        200
    );
    assert_eq!(delete(b_id.clone()).await.unwrap().status().as_u16(), 204);
    assert_eq!(server.snapshot().await, empty);
    assert_eq!(delete(b_id).await.unwrap().status().as_u16(), 404);
}

#[tokio::test]
async fn readiness_failure_does_not_leak_the_database_error() {
    let server = TestServer::start().await;
    // Closing the pool makes every query fail with sqlx's own text ("... closed pool").
    server.db.reader.close().await;
    let ready = server.get("/readyz").await;
    assert_eq!(ready.status().as_u16(), 503);
    let body: serde_json::Value = ready.json().await.unwrap();
    assert_eq!(body["detail"], "the database does not answer", "{body}");
}

#[tokio::test]
async fn health_readiness_and_metrics() {
    let server = TestServer::start().await;
    let health = server
        .client
        .get(server.url("/healthz"))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status().as_u16(), 200);
    let ready = server
        .client
        .get(server.url("/readyz"))
        .send()
        .await
        .unwrap();
    assert_eq!(ready.status().as_u16(), 200);
    let id = upload_valid(&server).await;
    server.get(&format!("/v1/recordings/{id}")).await;
    server.get("/v1/recordings/nope").await;
    let metrics = server
        .client
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap();
    assert!(metrics.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let text = metrics.text().await.unwrap();
    for line in [
        r#"terrasense_http_requests_total{method="POST",route="/v1/recordings",status="201"} 1"#,
        r#"terrasense_http_requests_total{method="GET",route="/v1/recordings/{id}",status="200"} 1"#,
        r#"terrasense_http_requests_total{method="GET",route="/v1/recordings/{id}",status="404"} 1"#,
        r#"terrasense_http_request_duration_seconds_count{route="/v1/recordings/{id}"} 2"#,
        "# TYPE terrasense_jobs gauge",
        // Every state is reported, zeros included.
        r#"terrasense_jobs{state="queued"} 0"#,
        r#"terrasense_jobs{state="cancelled"} 0"#,
    ] {
        assert!(text.contains(line), "metrics lack {line:?}:\n{text}");
    }
}

#[test]
fn compose_publishes_plain_http_on_loopback_only() {
    let compose =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docker/compose.yaml"))
            .unwrap();
    let ports: Vec<&str> = compose
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("ports:"))
        .collect();
    assert!(!ports.is_empty(), "compose.yaml publishes no port");
    for line in ports {
        assert!(
            line.contains("\"127.0.0.1:"),
            "{line}: published on every interface"
        );
    }
    assert!(
        compose.contains("TLS"),
        "compose.yaml must say a TLS proxy belongs in front"
    );
}

/// GET `path` with `token` (none when `None`); the status.
async fn status_with(server: &TestServer, path: &str, token: Option<&str>) -> u16 {
    let mut request = server.client.get(server.url(path));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    request.send().await.unwrap().status().as_u16()
}

#[tokio::test]
async fn tokens_are_created_listed_revoked_and_expire_over_the_api() {
    let server = TestServer::start().await;
    let created = post_admin(
        &server,
        "/v1/tokens",
        json!({"scopes": ["read"], "expires_in_days": 30}),
    )
    .await;
    assert_eq!(created.status().as_u16(), 201);
    let created: Value = created.json().await.unwrap();
    let (id, secret) = (
        created["id"].as_str().unwrap(),
        created["token"].as_str().unwrap(),
    );
    assert_eq!(created["scopes"], json!(["read"]));
    assert!(
        created["expires_at"].as_str().unwrap() > "2026",
        "{created}"
    );
    assert_eq!(
        status_with(&server, "/v1/recordings", Some(secret)).await,
        200
    );
    // A read token cannot manage tokens.
    assert_eq!(status_with(&server, "/v1/tokens", Some(secret)).await, 403);

    // Listed without its secret.
    let list = server
        .client
        .get(server.url("/v1/tokens"))
        .bearer_auth(&server.admin_token)
        .send()
        .await
        .unwrap();
    let list: Value = list.json().await.unwrap();
    let row = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["id"] == id)
        .unwrap();
    assert_eq!(row["revoked_at"], Value::Null);
    assert!(!list.to_string().contains(secret), "a list shows a secret");

    // Revoked: refused at once; revoking again is still 204; an unknown id is a 404.
    let revoke = |id: String| {
        let server = &server;
        async move {
            server
                .client
                .delete(server.url(&format!("/v1/tokens/{id}")))
                .bearer_auth(&server.admin_token)
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    assert_eq!(revoke(id.to_string()).await, 204);
    assert_eq!(
        status_with(&server, "/v1/recordings", Some(secret)).await,
        401
    );
    assert_eq!(revoke(id.to_string()).await, 204);
    assert_eq!(revoke("no-such-token".into()).await, 404);

    // Expired: refused at once (the expiry moved into the past in the database).
    let other: Value = post_admin(&server, "/v1/tokens", json!({"scopes": ["read"]}))
        .await
        .json()
        .await
        .unwrap();
    let other_secret = other["token"].as_str().unwrap();
    assert_eq!(other["expires_at"], Value::Null);
    assert_eq!(
        status_with(&server, "/v1/recordings", Some(other_secret)).await,
        200
    );
    sqlx::query("UPDATE tokens SET expires_at = '2020-01-01T00:00:00.000Z' WHERE id = $1")
        .bind(other["id"].as_str().unwrap())
        .execute(&server.db.writer)
        .await
        .unwrap();
    assert_eq!(
        status_with(&server, "/v1/recordings", Some(other_secret)).await,
        401
    );

    // Bad requests name the field.
    for (body, field) in [
        (json!({"scopes": ["write"]}), "scopes[0]"),
        (json!({"scopes": []}), "scopes"),
        (
            json!({"scopes": ["read"], "expires_in_days": 0}),
            "expires_in_days",
        ),
    ] {
        let response = post_admin(&server, "/v1/tokens", body).await;
        assert_eq!(response.status().as_u16(), 422);
        assert_eq!(problem(response).await["field"], field);
    }
}

#[tokio::test]
async fn every_v1_route_needs_a_token_and_a_scope() {
    let server = TestServer::start().await;
    // A token with no scope at all: every /v1 route must answer 403 to it, and 401 to no token,
    // so a route that forgets its `Authorized<...>` extractor fails here.
    let scopeless = terrasense::store::tokens::create_token(&server.db, &[])
        .await
        .unwrap()
        .secret;
    let mut checked = 0;
    for route in terrasense::api::route_table() {
        if !route.path.starts_with("/v1/") {
            continue;
        }
        // tus discovery: protocol facts only, asked before any token is at hand.
        if route.method == reqwest::Method::OPTIONS && route.path == "/v1/uploads" {
            let r = server
                .client
                .request(route.method.clone(), server.url(route.path));
            assert_eq!(r.send().await.unwrap().status().as_u16(), 204);
            continue;
        }
        // What the presented token may do: asked before a page has a token.
        if route.path == "/v1/auth" {
            continue;
        }
        let path = route.path.replace("{id}", "x").replace("{index}", "0");
        for (token, expected) in [(None, 401), (Some(scopeless.as_str()), 403)] {
            let mut request = server
                .client
                .request(route.method.clone(), server.url(&path));
            if let Some(token) = token {
                request = request.bearer_auth(token);
            }
            let status = request.send().await.unwrap().status().as_u16();
            assert_eq!(
                status, expected,
                "{} {path} with token {token:?}",
                route.method
            );
        }
        checked += 1;
    }
    assert!(checked > 20, "only {checked} routes checked");
}

/// `GET /v1/auth` needs no token and tells a page whether it must ask for one and what the one
/// it has may do; an invalid token is reported, not refused.
#[tokio::test]
async fn the_auth_route_tells_a_page_what_its_token_may_do() {
    let server = TestServer::start().await;
    let ask = |token: Option<&str>| {
        let mut request = server.client.get(server.url("/v1/auth"));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        async move {
            let response = request.send().await.unwrap();
            assert_eq!(response.status().as_u16(), 200);
            response.json::<serde_json::Value>().await.unwrap()
        }
    };
    assert_eq!(
        ask(None).await,
        serde_json::json!({"auth": "on", "token": "absent", "scopes": []})
    );
    assert_eq!(
        ask(Some("nope")).await,
        serde_json::json!({"auth": "on", "token": "invalid", "scopes": []})
    );
    assert_eq!(
        ask(Some(&server.read_token)).await,
        serde_json::json!({"auth": "on", "token": "valid", "scopes": ["read"]})
    );
    let open = TestServer::start_with(|c| c.auth = terrasense::service::AuthMode::Off).await;
    let answer: serde_json::Value = open.get("/v1/auth").await.json().await.unwrap();
    assert_eq!(
        answer,
        serde_json::json!({"auth": "off", "token": "ignored", "scopes": ["upload", "read", "admin"]})
    );
}

/// The dashboard's files need no token (a page must load before it can ask for one), carry
/// their media types and a Content-Security-Policy, and nothing but the embedded files is
/// served under `/dashboard/`.
#[tokio::test]
async fn the_dashboard_is_served_without_a_token() {
    let server = TestServer::start().await;
    for (path, media_type) in [
        ("/", "text/html; charset=utf-8"),
        ("/dashboard/index.html", "text/html; charset=utf-8"),
        ("/dashboard/app.js", "text/javascript; charset=utf-8"),
        ("/dashboard/style.css", "text/css; charset=utf-8"),
    ] {
        let response = server.client.get(server.url(path)).send().await.unwrap();
        assert_eq!(response.status().as_u16(), 200, "{path}");
        assert_eq!(response.headers()["content-type"], media_type, "{path}");
        let csp = response.headers()["content-security-policy"]
            .to_str()
            .unwrap();
        assert!(csp.contains("default-src 'self'"), "{path}: {csp}");
        assert_eq!(response.headers()["x-content-type-options"], "nosniff");
    }
    let page = server.client.get(server.url("/")).send().await.unwrap();
    assert!(page.text().await.unwrap().contains("/dashboard/app.js"));
    for path in [
        "/dashboard/nope.js",
        "/dashboard/..%2FCargo.toml",
        "/dashboard/",
    ] {
        let response = server.client.get(server.url(path)).send().await.unwrap();
        assert_eq!(response.status().as_u16(), 404, "{path}");
        problem(response).await;
    }
}

/// A worker or a serving process with workers that cannot find the ImageNet weights refuses to
/// start, naming the path, instead of failing every learning job later.
#[test]
fn without_weights_a_worker_refuses_to_start() {
    let data = tempfile::tempdir().unwrap();
    let missing = data.path().join("no-such-weights.safetensors");
    for args in [
        vec!["worker", "--data-dir"],
        vec!["serve", "--workers", "1", "--data-dir"],
    ] {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_terrasense"))
            .args(&args)
            .arg(data.path())
            .env("TERRASENSE_WEIGHTS", &missing)
            .output()
            .unwrap();
        assert!(!output.status.success(), "{args:?} started");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains("no-such-weights.safetensors") && stderr.contains("make setup"),
            "{args:?}: {stderr}"
        );
    }
}

/// Started from another directory with no TERRASENSE_WEIGHTS, a worker finds the weights
/// `make setup` installed in the checkout its binary was built in, and keeps running.
#[test]
fn a_worker_started_elsewhere_finds_the_checkouts_weights() {
    let data = tempfile::tempdir().unwrap();
    let elsewhere = tempfile::tempdir().unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_terrasense"))
        .args(["worker", "--data-dir"])
        .arg(data.path())
        .current_dir(elsewhere.path())
        .env_remove("TERRASENSE_WEIGHTS")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(3));
    let exited = child.try_wait().unwrap();
    let _ = child.kill();
    let output = child.wait_with_output().unwrap();
    assert!(
        exited.is_none(),
        "the worker stopped: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

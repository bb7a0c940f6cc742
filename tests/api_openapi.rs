//! The checked-in openapi.yaml and the router's route table must list the same routes, in
//! both directions; the served document is the checked-in one.

mod api_support;

use std::collections::BTreeSet;

use api_support::TestServer;

/// (method, path) of every operation under `paths:`, by a line scan of the document's fixed
/// layout: paths at two spaces of indent, operations at four.
fn yaml_operations(yaml: &str) -> BTreeSet<(String, String)> {
    const METHODS: [&str; 7] = ["get", "post", "put", "patch", "delete", "head", "options"];
    let mut operations = BTreeSet::new();
    let mut in_paths = false;
    let mut path: Option<String> = None;
    for line in yaml.lines() {
        if !line.starts_with(' ') && !line.trim().is_empty() {
            in_paths = line.trim_end() == "paths:";
            path = None;
            continue;
        }
        if !in_paths {
            continue;
        }
        if let Some(key) = line.strip_prefix("  ").filter(|l| !l.starts_with(' ')) {
            let key = key.trim_end().trim_end_matches(':');
            assert!(key.starts_with('/'), "unexpected key {key:?} under paths");
            path = Some(key.to_string());
        } else if let Some(key) = line.strip_prefix("    ").filter(|l| !l.starts_with(' ')) {
            let key = key.split(':').next().unwrap_or("");
            if METHODS.contains(&key) {
                let path = path.clone().expect("an operation outside a path");
                operations.insert((key.to_uppercase(), path));
            }
        }
    }
    operations
}

#[test]
fn openapi_and_route_table_list_the_same_routes() {
    let yaml =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
    let documented = yaml_operations(&yaml);
    let routed: BTreeSet<(String, String)> = terrasense::api::route_table()
        .iter()
        .map(|r| (r.method.to_string(), r.path.to_string()))
        .collect();
    let undocumented: Vec<_> = routed.difference(&documented).collect();
    let unrouted: Vec<_> = documented.difference(&routed).collect();
    assert!(
        undocumented.is_empty(),
        "routes missing from openapi.yaml: {undocumented:?}"
    );
    assert!(
        unrouted.is_empty(),
        "openapi.yaml operations with no route: {unrouted:?}"
    );
    // The contract's core must be among them.
    for (method, path) in [
        ("POST", "/v1/recordings"),
        ("GET", "/v1/recordings/{id}"),
        ("POST", "/v1/datasets"),
    ] {
        assert!(routed.contains(&(method.to_string(), path.to_string())));
    }
}

#[test]
fn the_scan_sees_both_directions_of_drift() {
    let yaml = "openapi: 3.1.0\npaths:\n  /a:\n    parameters: []\n    get:\n      x: 1\n  /b/{id}:\n    delete:\n      y: 2\ncomponents:\n  get:\n    post: {}\n";
    let ops = yaml_operations(yaml);
    let expected: BTreeSet<_> = [("GET", "/a"), ("DELETE", "/b/{id}")]
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(ops, expected);
}

#[tokio::test]
async fn the_served_document_is_the_checked_in_one() {
    let server = TestServer::start().await;
    let response = server
        .client
        .get(server.url("/openapi.yaml"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 200);
    let served = response.text().await.unwrap();
    let yaml =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
    assert_eq!(served, yaml);
}

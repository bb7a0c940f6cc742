//! A small Prometheus registry: requests by route template and status, a latency histogram
//! per route, job durations by kind (the queue reports them), and queue depth by state (read
//! from the store when `/metrics` is scraped). Rendered in the Prometheus text format 0.0.4.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

use crate::service::AppState;

/// Request latency buckets, seconds.
const LATENCY_BUCKETS_S: [f64; 12] = [
    0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0, 60.0,
];
/// Job duration buckets, seconds: training runs for minutes to hours.
const JOB_BUCKETS_S: [f64; 9] = [1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 14400.0, 86400.0];

#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    /// Non-cumulative counts per bucket; the last entry is +Inf.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: vec![0; bounds.len() + 1],
            sum: 0.0,
            count: 0,
        }
    }

    fn observe(&mut self, value: f64) {
        let bucket = self
            .bounds
            .iter()
            .position(|&b| value <= b)
            .unwrap_or(self.bounds.len());
        self.counts[bucket] += 1;
        self.sum += value;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let mut cumulative = 0;
        for (i, count) in self.counts.iter().enumerate() {
            cumulative += count;
            let le = self
                .bounds
                .get(i)
                .map_or_else(|| "+Inf".to_string(), |b| b.to_string());
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{le}\"}} {cumulative}");
        }
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

#[derive(Debug, Default)]
struct Registry {
    /// (method, route template, status) → count.
    requests: BTreeMap<(String, String, u16), u64>,
    /// route template → latency.
    latency: BTreeMap<String, Histogram>,
    /// job kind → duration.
    job_durations: BTreeMap<String, Histogram>,
}

/// The process's metrics; shared through [`AppState`].
#[derive(Debug, Default)]
pub struct Metrics {
    registry: Mutex<Registry>,
}

/// Prometheus label values escape `\`, `"` and newlines.
fn escape(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    pub fn observe_request(&self, method: &str, route: &str, status: u16, seconds: f64) {
        // A poisoned lock only means a panic elsewhere mid-update; the counts stay usable.
        let mut registry = self
            .registry
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        *registry
            .requests
            .entry((method.to_string(), route.to_string(), status))
            .or_default() += 1;
        registry
            .latency
            .entry(route.to_string())
            .or_insert_with(|| Histogram::new(&LATENCY_BUCKETS_S))
            .observe(seconds);
    }

    /// Called by the job queue when a job finishes (any final state).
    pub fn observe_job(&self, kind: &str, seconds: f64) {
        let mut registry = self
            .registry
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        registry
            .job_durations
            .entry(kind.to_string())
            .or_insert_with(|| Histogram::new(&JOB_BUCKETS_S))
            .observe(seconds);
    }

    /// The text exposition; `queue_depth` is (state, count) as read from the store.
    pub fn render(&self, queue_depth: &[(String, i64)]) -> String {
        let registry = self
            .registry
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let mut out = String::new();
        out.push_str(
            "# HELP terrasense_http_requests_total HTTP requests by route template and status.\n",
        );
        out.push_str("# TYPE terrasense_http_requests_total counter\n");
        for ((method, route, status), count) in &registry.requests {
            let _ = writeln!(
                out,
                "terrasense_http_requests_total{{method=\"{}\",route=\"{}\",status=\"{status}\"}} {count}",
                escape(method),
                escape(route)
            );
        }
        out.push_str("# HELP terrasense_http_request_duration_seconds HTTP request latency by route template.\n");
        out.push_str("# TYPE terrasense_http_request_duration_seconds histogram\n");
        for (route, histogram) in &registry.latency {
            let labels = format!("route=\"{}\"", escape(route));
            histogram.render(
                &mut out,
                "terrasense_http_request_duration_seconds",
                &labels,
            );
        }
        out.push_str("# HELP terrasense_jobs Jobs in the queue by state.\n");
        out.push_str("# TYPE terrasense_jobs gauge\n");
        for (state, count) in queue_depth {
            let _ = writeln!(
                out,
                "terrasense_jobs{{state=\"{}\"}} {count}",
                escape(state)
            );
        }
        out.push_str("# HELP terrasense_job_duration_seconds Job run time by kind.\n");
        out.push_str("# TYPE terrasense_job_duration_seconds histogram\n");
        for (kind, histogram) in &registry.job_durations {
            let labels = format!("kind=\"{}\"", escape(kind));
            histogram.render(&mut out, "terrasense_job_duration_seconds", &labels);
        }
        out
    }
}

/// Records every request under its route template (`/v1/recordings/{id}`), never the raw path,
/// so that ids do not explode the label space.
pub async fn metrics_middleware(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = request.method().to_string();
    let started = Instant::now();
    let response = next.run(request).await;
    state.metrics.observe_request(
        &method,
        &route,
        response.status().as_u16(),
        started.elapsed().as_secs_f64(),
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_requests_counted_by_template() {
        let metrics = Metrics::default();
        metrics.observe_request("GET", "/v1/recordings/{id}", 200, 0.002);
        metrics.observe_request("GET", "/v1/recordings/{id}", 200, 0.3);
        metrics.observe_request("GET", "/v1/recordings/{id}", 404, 0.001);
        let text = metrics.render(&[("queued".into(), 3)]);
        assert!(text.contains(
            "terrasense_http_requests_total{method=\"GET\",route=\"/v1/recordings/{id}\",status=\"200\"} 2"
        ));
        assert!(text.contains(
            "terrasense_http_request_duration_seconds_bucket{route=\"/v1/recordings/{id}\",le=\"0.005\"} 2"
        ));
        assert!(text.contains(
            "terrasense_http_request_duration_seconds_bucket{route=\"/v1/recordings/{id}\",le=\"+Inf\"} 3"
        ));
        assert!(text.contains("terrasense_jobs{state=\"queued\"} 3"));
    }
}

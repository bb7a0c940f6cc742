//! The service's Prometheus metrics, through the `prometheus` crate: requests by method, route
//! template and status, a latency histogram per route, job durations by kind (the queue reports
//! them), queue depth by state and by kind and state (read from the store when `/metrics` is
//! scraped), and the process's own (resident memory, open file descriptors, CPU time, threads).
//! Every label takes values from a bounded set: methods outside the standard ones count as
//! `other`, paths as their route template or `unmatched`, kinds and states as the queue knows
//! them. Rendered in the Prometheus text format 0.0.4.

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::Method;
use axum::middleware::Next;
use axum::response::Response;
use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGaugeVec, Opts, Registry, TextEncoder,
};

use crate::service::AppState;

/// Request latency buckets, seconds.
const LATENCY_BUCKETS_S: [f64; 12] = [
    0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0, 60.0,
];
/// Job duration buckets, seconds: training runs for minutes to hours.
const JOB_BUCKETS_S: [f64; 9] = [1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 14400.0, 86400.0];

/// The process's metrics; shared through [`AppState`].
pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    latency: HistogramVec,
    job_durations: HistogramVec,
    jobs: IntGaugeVec,
    jobs_by_kind: IntGaugeVec,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new().expect("the metric names and labels are valid and registered once")
    }
}

/// The method as a label: the standard methods by name, anything else `other`.
fn method_label(method: &Method) -> &'static str {
    const KNOWN: [Method; 7] = [
        Method::GET,
        Method::HEAD,
        Method::POST,
        Method::PUT,
        Method::DELETE,
        Method::PATCH,
        Method::OPTIONS,
    ];
    KNOWN
        .iter()
        .find(|m| *m == method)
        .map_or("other", |m| m.as_str())
}

impl Metrics {
    fn new() -> prometheus::Result<Self> {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new(
                "terrasense_http_requests_total",
                "HTTP requests by route template and status.",
            ),
            &["method", "route", "status"],
        )?;
        let latency = HistogramVec::new(
            HistogramOpts::new(
                "terrasense_http_request_duration_seconds",
                "HTTP request latency by route template.",
            )
            .buckets(LATENCY_BUCKETS_S.to_vec()),
            &["route"],
        )?;
        let job_durations = HistogramVec::new(
            HistogramOpts::new("terrasense_job_duration_seconds", "Job run time by kind.")
                .buckets(JOB_BUCKETS_S.to_vec()),
            &["kind"],
        )?;
        let jobs = IntGaugeVec::new(
            Opts::new("terrasense_jobs", "Jobs in the queue by state."),
            &["state"],
        )?;
        let jobs_by_kind = IntGaugeVec::new(
            Opts::new(
                "terrasense_jobs_by_kind",
                "Jobs in the queue by kind and state.",
            ),
            &["kind", "state"],
        )?;
        registry.register(Box::new(requests.clone()))?;
        registry.register(Box::new(latency.clone()))?;
        registry.register(Box::new(job_durations.clone()))?;
        registry.register(Box::new(jobs.clone()))?;
        registry.register(Box::new(jobs_by_kind.clone()))?;
        #[cfg(target_os = "linux")]
        registry.register(Box::new(
            prometheus::process_collector::ProcessCollector::for_self(),
        ))?;
        Ok(Self {
            registry,
            requests,
            latency,
            job_durations,
            jobs,
            jobs_by_kind,
        })
    }

    pub fn observe_request(&self, method: &Method, route: &str, status: u16, seconds: f64) {
        self.requests
            .with_label_values(&[method_label(method), route, &status.to_string()])
            .inc();
        self.latency.with_label_values(&[route]).observe(seconds);
    }

    /// Called by the job queue when a job finishes (any final state).
    pub fn observe_job(&self, kind: &str, seconds: f64) {
        self.job_durations
            .with_label_values(&[kind])
            .observe(seconds);
    }

    /// The text exposition; `by_state` is (state, count) for every state, `by_kind` (kind,
    /// state, count) for the pairs the queue holds, both as read from the store.
    pub fn render(&self, by_state: &[(String, i64)], by_kind: &[(String, String, i64)]) -> String {
        for (state, n) in by_state {
            self.jobs.with_label_values(&[state]).set(*n);
        }
        // Pairs that left the queue must not linger at their last value.
        self.jobs_by_kind.reset();
        for (kind, state, n) in by_kind {
            self.jobs_by_kind.with_label_values(&[kind, state]).set(*n);
        }
        let mut out = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut out) {
            tracing::warn!(error = %e, "cannot encode the metrics");
        }
        String::from_utf8(out).unwrap_or_default()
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
    let method = request.method().clone();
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
        metrics.observe_request(&Method::GET, "/v1/recordings/{id}", 200, 0.002);
        metrics.observe_request(&Method::GET, "/v1/recordings/{id}", 200, 0.3);
        metrics.observe_request(&Method::GET, "/v1/recordings/{id}", 404, 0.001);
        let text = metrics.render(
            &[("queued".into(), 3)],
            &[("pipeline".into(), "queued".into(), 2)],
        );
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
        assert!(text.contains("terrasense_jobs_by_kind{kind=\"pipeline\",state=\"queued\"} 2"));
        // A pair that left the queue is gone at the next scrape.
        let text = metrics.render(&[("queued".into(), 0)], &[]);
        assert!(!text.contains("terrasense_jobs_by_kind{"), "{text}");
    }

    #[test]
    fn unknown_methods_share_one_label() {
        let metrics = Metrics::default();
        for name in ["BREW", "WHEN", "PROPFIND"] {
            let method = Method::from_bytes(name.as_bytes()).unwrap();
            metrics.observe_request(&method, "unmatched", 405, 0.001);
        }
        let text = metrics.render(&[], &[]);
        assert!(text.contains(
            "terrasense_http_requests_total{method=\"other\",route=\"unmatched\",status=\"405\"} 3"
        ));
        assert!(!text.contains("BREW"));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn process_metrics_are_exported() {
        let text = Metrics::default().render(&[], &[]);
        for name in ["process_resident_memory_bytes", "process_open_fds"] {
            assert!(text.contains(&format!("\n{name} ")), "{name} missing");
        }
    }
}

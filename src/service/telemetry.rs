//! Logs and Prometheus metrics.
//!
//! Metric names (all prefixed `gantrack_`):
//! - `requests_total{protocol, method, outcome, class}` and
//!   `request_duration_seconds{protocol, method, outcome, class}` (histogram): one
//!   per unary call, HTTP request or Track stream message, also those refused
//!   before a handler ran (authentication, undecodable or oversized gRPC
//!   messages, unknown HTTP routes); `outcome` is the status code name (`OK`,
//!   `INVALID_ARGUMENT`, ...) and `class` is [`outcome_class`] of it: `ok`,
//!   `client_error` or `server_error`, so error-rate alerts can watch
//!   `class="server_error"` and ignore callers' mistakes;
//! - `active_scenes` (gauge), `scenes_created_total`, `scenes_expired_total`;
//! - `filter_update_duration_seconds` (histogram), `effective_sample_size`
//!   (histogram of the ESS after each update, in particles);
//! - `prediction_duration_seconds` (histogram), `worker_queue_depth` (gauge);
//! - `models_loaded` (gauge), `model_reloads_total{outcome}`.
//!
//! The recorder is process-global: [`metrics_handle`] installs it once and every
//! later call (a second server in the same test process) gets the same handle.

use std::sync::OnceLock;
use std::time::Duration;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use super::config::{LogFormat, ServeConfig};

/// Histogram buckets for request and update durations, seconds.
const DURATION_BUCKETS: [f64; 14] =
    [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0];
/// Histogram buckets for the effective sample size, particles.
const ESS_BUCKETS: [f64; 12] = [1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0, 75.0, 100.0, 250.0, 1000.0, 5000.0];

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// The process-wide Prometheus handle (installed on first use); `None` if another
/// recorder was installed first by the embedding program.
pub fn metrics_handle() -> Option<PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("duration_seconds".into()), &DURATION_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full("gantrack_effective_sample_size".into()), &ESS_BUCKETS)
                })
                .ok()?;
            let handle = builder.install_recorder().ok()?;
            describe();
            Some(handle)
        })
        .clone()
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram};
    describe_counter!(
        "gantrack_requests_total",
        "Requests (unary calls, HTTP requests, Track stream messages) by outcome"
    );
    describe_histogram!("gantrack_request_duration_seconds", metrics::Unit::Seconds, "Request handling time");
    describe_gauge!("gantrack_active_scenes", "Tracked scenes held by the server");
    describe_counter!("gantrack_scenes_created_total", "Scenes created");
    describe_counter!("gantrack_scenes_expired_total", "Scenes removed after their idle timeout");
    describe_histogram!(
        "gantrack_filter_update_duration_seconds",
        metrics::Unit::Seconds,
        "Filter update time (worker)"
    );
    describe_histogram!("gantrack_effective_sample_size", "Effective sample size after each filter update");
    describe_histogram!(
        "gantrack_prediction_duration_seconds",
        metrics::Unit::Seconds,
        "Rollout and summary time (worker)"
    );
    describe_gauge!("gantrack_worker_queue_depth", "CPU jobs waiting for a worker");
    describe_gauge!("gantrack_models_loaded", "Models in the served set");
    describe_counter!("gantrack_model_reloads_total", "Model reloads by outcome");
}

/// The class of a status code name: `ok` for `OK`; `server_error` for the codes
/// that stand for a fault or overload of the server (`INTERNAL`, `UNAVAILABLE`,
/// `UNKNOWN`, `DATA_LOSS`, `DEADLINE_EXCEEDED`: HTTP 5xx); `client_error` for
/// every other code (HTTP 4xx): the caller can fix the request. Capacity
/// refusals (RESOURCE_EXHAUSTED, 429) count as client errors; watch their `outcome`.
pub fn outcome_class(outcome: &str) -> &'static str {
    match outcome {
        "OK" => "ok",
        "INTERNAL" | "UNAVAILABLE" | "UNKNOWN" | "DATA_LOSS" | "DEADLINE_EXCEEDED" => "server_error",
        _ => "client_error",
    }
}

/// Records one request.
pub fn record_request(protocol: &'static str, method: &str, outcome: &'static str, elapsed: Duration) {
    let labels = [
        ("protocol", protocol.to_string()),
        ("method", method.to_string()),
        ("outcome", outcome.to_string()),
        ("class", outcome_class(outcome).to_string()),
    ];
    metrics::counter!("gantrack_requests_total", &labels).increment(1);
    metrics::histogram!("gantrack_request_duration_seconds", &labels).record(elapsed.as_secs_f64());
}

/// Installs the tracing subscriber for the binary: text or JSON lines on stderr,
/// filtered by `RUST_LOG` if set, else by the configured filter.
pub fn init_logging(config: &ServeConfig) -> Result<(), String> {
    use tracing_subscriber::EnvFilter;
    let filter = match std::env::var("RUST_LOG") {
        Ok(v) if !v.is_empty() => EnvFilter::try_new(v),
        _ => EnvFilter::try_new(&config.log_filter),
    }
    .map_err(|e| format!("invalid log filter: {e}"))?;
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let result = match config.log_format {
        LogFormat::Json => builder.json().with_current_span(true).with_span_list(true).try_init(),
        LogFormat::Text => builder.try_init(),
    };
    result.map_err(|e| format!("cannot install the logger: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_metrics_render() {
        let handle = metrics_handle().expect("recorder");
        record_request("grpc", "Predict", "OK", Duration::from_millis(3));
        let text = handle.render();
        assert!(
            text.contains("gantrack_requests_total{protocol=\"grpc\",method=\"Predict\",outcome=\"OK\",class=\"ok\"}"),
            "{text}"
        );
        assert!(text.contains("gantrack_request_duration_seconds_bucket"), "{text}");
        record_request("http", "POST /v1/predict", "INVALID_ARGUMENT", Duration::from_millis(1));
        let text = handle.render();
        assert!(text.contains("outcome=\"INVALID_ARGUMENT\",class=\"client_error\"}"), "{text}");
        assert_eq!(outcome_class("INTERNAL"), "server_error");
        assert_eq!(outcome_class("UNAVAILABLE"), "server_error");
        assert_eq!(outcome_class("UNIMPLEMENTED"), "client_error");
        assert_eq!(outcome_class("RESOURCE_EXHAUSTED"), "client_error");
        // A second call returns the same recorder.
        assert!(metrics_handle().is_some());
    }
}

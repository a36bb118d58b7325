//! Server configuration: every flag has an environment variable (`GANTRACK_*`)
//! and a default that serves the shipped model on loopback.
//!
//! [`ServeConfig`] is parsed by clap in the `gantrack-serve` binary; tests and
//! embedders can also build it with [`ServeConfig::for_models`]. [`Limits`] is the
//! part the request validation needs.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use serde::Serialize;

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line (for log collectors).
    Json,
}

/// Caps on what one request or the whole server may use.
#[derive(Debug, Clone, PartialEq, Serialize, clap::Args)]
pub struct Limits {
    /// Concurrent tracked scenes; more is RESOURCE_EXHAUSTED (HTTP 429).
    #[arg(long, env = "GANTRACK_MAX_SCENES", default_value_t = 1000)]
    pub max_scenes: usize,
    /// Particles of one scene; more is INVALID_ARGUMENT (HTTP 400).
    #[arg(long, env = "GANTRACK_MAX_PARTICLES", default_value_t = 5000)]
    pub max_particles: usize,
    /// Particles summed over all scenes (bounds the filters' memory); more is RESOURCE_EXHAUSTED.
    #[arg(long, env = "GANTRACK_MAX_TOTAL_PARTICLES", default_value_t = 500_000)]
    pub max_total_particles: usize,
    /// Sampled futures per request; more is INVALID_ARGUMENT.
    #[arg(long, env = "GANTRACK_MAX_SAMPLES", default_value_t = 1000)]
    pub max_samples: usize,
    /// Prediction horizon in steps; more is INVALID_ARGUMENT.
    #[arg(long, env = "GANTRACK_MAX_HORIZON", default_value_t = 200)]
    pub max_horizon: usize,
    /// Samples x horizon x state components of one prediction (bounds the response size).
    #[arg(long, env = "GANTRACK_MAX_PREDICTION_VALUES", default_value_t = 2_000_000)]
    pub max_prediction_values: usize,
    /// Representative trajectories per request.
    #[arg(long, env = "GANTRACK_MAX_REPRESENTATIVES", default_value_t = 16)]
    pub max_representatives: usize,
    /// Quantile levels per request.
    #[arg(long, env = "GANTRACK_MAX_QUANTILES", default_value_t = 16)]
    pub max_quantiles: usize,
    /// Mixture components of one scene.
    #[arg(long, env = "GANTRACK_MAX_COMPONENTS", default_value_t = 16)]
    pub max_components: usize,
    /// Model time steps one measurement may skip (each is a pure prediction step).
    #[arg(long, env = "GANTRACK_MAX_GAP_STEPS", default_value_t = 100)]
    pub max_gap_steps: usize,
    /// History steps of a one-off prediction request.
    #[arg(long, env = "GANTRACK_MAX_HISTORY_STEPS", default_value_t = 1000)]
    pub max_history_steps: usize,
    /// Largest request message (gRPC message or HTTP body), bytes.
    #[arg(long, env = "GANTRACK_MAX_REQUEST_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub max_request_bytes: usize,
    /// Largest response message, bytes.
    #[arg(long, env = "GANTRACK_MAX_RESPONSE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_response_bytes: usize,
    /// CPU jobs (filter updates, rollouts) waiting for a worker; more is RESOURCE_EXHAUSTED.
    #[arg(long, env = "GANTRACK_MAX_QUEUE", default_value_t = 4096)]
    pub max_queue: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_scenes: 1000,
            max_particles: 5000,
            max_total_particles: 500_000,
            max_samples: 1000,
            max_horizon: 200,
            max_prediction_values: 2_000_000,
            max_representatives: 16,
            max_quantiles: 16,
            max_components: 16,
            max_gap_steps: 100,
            max_history_steps: 1000,
            max_request_bytes: 4 * 1024 * 1024,
            max_response_bytes: 64 * 1024 * 1024,
            max_queue: 4096,
        }
    }
}

/// Defaults filled into requests that leave a value unset.
#[derive(Debug, Clone, PartialEq, Serialize, clap::Args)]
pub struct Defaults {
    /// Particles of a new scene.
    #[arg(long = "default-particles", env = "GANTRACK_DEFAULT_PARTICLES", default_value_t = 100)]
    pub particles: usize,
    /// Mixture components of a new scene.
    #[arg(long = "default-components", env = "GANTRACK_DEFAULT_COMPONENTS", default_value_t = 4)]
    pub components: usize,
    /// Measurement standard deviation of every state component, in the model's units.
    #[arg(long = "default-measurement-std", env = "GANTRACK_DEFAULT_MEASUREMENT_STD", default_value_t = 0.05)]
    pub measurement_std: f64,
    /// Sampled futures K when a request asks for a prediction without saying how many.
    #[arg(long = "default-samples", env = "GANTRACK_DEFAULT_SAMPLES", default_value_t = 100)]
    pub samples: usize,
    /// Horizon of a one-off prediction that gives none.
    #[arg(long = "default-horizon", env = "GANTRACK_DEFAULT_HORIZON", default_value_t = 25)]
    pub horizon: usize,
    /// Representative trajectories.
    #[arg(long = "default-representatives", env = "GANTRACK_DEFAULT_REPRESENTATIVES", default_value_t = 3)]
    pub representatives: usize,
}

impl Default for Defaults {
    fn default() -> Self {
        Self { particles: 100, components: 4, measurement_std: 0.05, samples: 100, horizon: 25, representatives: 3 }
    }
}

/// Everything `gantrack-serve` can be told.
#[derive(Debug, Clone, Parser, Serialize)]
#[command(name = "gantrack-serve", version, about = "gantrack prediction service: gRPC and HTTP/JSON")]
pub struct ServeConfig {
    /// Directory of model directories (each with card.json and model.safetensors), or one model directory.
    #[arg(long, env = "GANTRACK_MODELS_DIR", default_value = "models")]
    pub models_dir: PathBuf,
    /// Model id used when a request names none (a model directory's name); it must exist, or start-up fails.
    /// Unset: `lotka-volterra` if the models directory has it, else its only model. Reloads keep the default.
    #[arg(long, env = "GANTRACK_DEFAULT_MODEL")]
    pub default_model: Option<String>,
    /// gRPC listen address (port 0 = any free port; the bound address is logged).
    #[arg(long, env = "GANTRACK_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// HTTP/JSON listen address.
    #[arg(long, env = "GANTRACK_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Worker threads for filter updates and rollouts (0 = one per CPU).
    #[arg(long, env = "GANTRACK_WORKERS", default_value_t = 0)]
    pub workers: usize,
    /// Idle time after which a scene is removed, seconds.
    #[arg(long, env = "GANTRACK_SCENE_IDLE_TIMEOUT_S", default_value_t = 300.0)]
    pub scene_idle_timeout_s: f64,
    /// Time in-flight requests and stream messages get to finish after SIGTERM/SIGINT, seconds.
    #[arg(long, env = "GANTRACK_SHUTDOWN_TIMEOUT_S", default_value_t = 10.0)]
    pub shutdown_timeout_s: f64,
    /// Bearer token required on every API call (health, readiness and metrics stay open). Unset = no authentication.
    #[arg(long, env = "GANTRACK_AUTH_TOKEN", hide_env_values = true)]
    #[serde(skip)]
    pub auth_token: Option<String>,
    /// File holding the bearer token (alternative to --auth-token; trailing whitespace is ignored).
    #[arg(long, env = "GANTRACK_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// PEM certificate chain: serve gRPC and HTTP over TLS (needs --tls-key).
    #[arg(long, env = "GANTRACK_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for --tls-cert.
    #[arg(long, env = "GANTRACK_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Log format.
    #[arg(long, env = "GANTRACK_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Log filter (tracing-subscriber EnvFilter syntax); RUST_LOG overrides it.
    #[arg(long, env = "GANTRACK_LOG", default_value = "info")]
    pub log_filter: String,
    /// Request caps.
    #[command(flatten)]
    pub limits: Limits,
    /// Request defaults.
    #[command(flatten)]
    pub defaults: Defaults,
}

impl ServeConfig {
    /// The defaults with another model directory and loopback ports chosen by the OS.
    pub fn for_models(models_dir: impl Into<PathBuf>) -> Self {
        let mut config = Self::parse_from(["gantrack-serve"]);
        config.models_dir = models_dir.into();
        config.grpc_addr = SocketAddr::from(([127, 0, 0, 1], 0));
        config.http_addr = SocketAddr::from(([127, 0, 0, 1], 0));
        config
    }

    /// Worker count after resolving 0 to the number of CPUs.
    pub fn worker_count(&self) -> usize {
        if self.workers > 0 { self.workers } else { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) }
    }

    /// Idle timeout as a duration (non-finite or negative values are rejected by [`ServeConfig::validate`]).
    pub fn scene_idle_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.scene_idle_timeout_s.max(0.0))
    }

    /// Shutdown drain timeout.
    pub fn shutdown_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_timeout_s.max(0.0))
    }

    /// Checks values clap cannot: finite positive durations, defaults within the caps.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 && v < 1e9 { Ok(()) } else { Err(format!("{name} must be positive, got {v}")) }
        };
        positive("--scene-idle-timeout-s", self.scene_idle_timeout_s)?;
        positive("--shutdown-timeout-s", self.shutdown_timeout_s)?;
        positive("--default-measurement-std", self.defaults.measurement_std)?;
        let (l, d) = (&self.limits, &self.defaults);
        let within = |name: &str, v: usize, max: usize, cap: &str| {
            if v >= 1 && v <= max { Ok(()) } else { Err(format!("{name} = {v} must be in 1..={max} ({cap})")) }
        };
        within("--default-particles", d.particles, l.max_particles, "--max-particles")?;
        within("--default-components", d.components, l.max_components, "--max-components")?;
        within("--default-samples", d.samples, l.max_samples, "--max-samples")?;
        within("--default-horizon", d.horizon, l.max_horizon, "--max-horizon")?;
        within("--default-representatives", d.representatives, l.max_representatives, "--max-representatives")?;
        if l.max_request_bytes < 1024 || l.max_response_bytes < 1024 {
            return Err("--max-request-bytes and --max-response-bytes must be at least 1024".into());
        }
        if l.max_scenes == 0 || l.max_total_particles < d.particles {
            return Err("--max-scenes must be positive and --max-total-particles at least --default-particles".into());
        }
        Ok(())
    }

    /// The effective configuration as JSON for the start-up log (the token is never included).
    pub fn to_log_json(&self) -> String {
        let mut value = serde_json::to_value(self).unwrap_or_default();
        if let Some(map) = value.as_object_mut() {
            map.insert(
                "auth".into(),
                serde_json::Value::Bool(self.auth_token.is_some() || self.auth_token_file.is_some()),
            );
        }
        value.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_the_token_is_not_logged() {
        let mut c = ServeConfig::parse_from(["gantrack-serve", "--auth-token", "s3cret"]);
        assert!(c.validate().is_ok());
        assert_eq!(c.limits, Limits::default());
        assert_eq!(c.defaults, Defaults::default());
        let log = c.to_log_json();
        assert!(!log.contains("s3cret") && log.contains("\"auth\":true"), "{log}");
        c.defaults.particles = c.limits.max_particles + 1;
        assert!(c.validate().unwrap_err().contains("--default-particles"));
        let c = ServeConfig::parse_from(["gantrack-serve", "--scene-idle-timeout-s", "nan"]);
        assert!(c.validate().is_err());
    }

    #[test]
    fn tls_needs_both_files() {
        assert!(ServeConfig::try_parse_from(["gantrack-serve", "--tls-cert", "c.pem"]).is_err());
        assert!(ServeConfig::try_parse_from(["gantrack-serve", "--tls-cert", "c.pem", "--tls-key", "k.pem"]).is_ok());
    }
}

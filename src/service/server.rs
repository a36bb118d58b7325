//! Running the server: bind the gRPC and HTTP listeners (two ports; see
//! `../shared/notes/rust-stack.md` for why), load the models, handle signals,
//! expire idle scenes, and drain on shutdown.
//!
//! Start-up logs the effective configuration and every bound address; `/readyz`
//! and the gRPC health service report NOT_SERVING until the models are loaded
//! (and again once shutdown begins). SIGTERM or SIGINT: stop accepting, let
//! in-flight requests and stream messages finish within the shutdown timeout,
//! then return (exit 0). SIGHUP: reload the models (validated before the swap).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic_health::ServingStatus;
use tracing::{error, info, warn};

use super::auth::BearerAuth;
use super::config::ServeConfig;
use super::engine::Engine;
use super::grpc;
use super::http;
use super::telemetry::metrics_handle;

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A configuration value is invalid.
    #[error("configuration: {0}")]
    Config(String),
    /// A listener could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
    /// TLS files could not be read or used.
    #[error("TLS: {0}")]
    Tls(String),
    /// The initial model load failed.
    #[error("models: {0}")]
    Models(String),
    /// The runtime or a server failed.
    #[error("server: {0}")]
    Runtime(String),
}

/// Addresses the server bound.
#[derive(Debug, Clone, Copy)]
pub struct BoundAddrs {
    /// gRPC.
    pub grpc: SocketAddr,
    /// HTTP.
    pub http: SocketAddr,
}

fn read_token(config: &ServeConfig) -> Result<Option<String>, ServeError> {
    let token = match (&config.auth_token, &config.auth_token_file) {
        (Some(_), Some(_)) => {
            return Err(ServeError::Config("give --auth-token or --auth-token-file, not both".into()));
        }
        (Some(t), None) => Some(t.clone()),
        (None, Some(path)) => Some(
            std::fs::read_to_string(path)
                .map_err(|e| ServeError::Config(format!("--auth-token-file {}: {e}", path.display())))?
                .trim_end()
                .to_string(),
        ),
        (None, None) => None,
    };
    if token.as_deref() == Some("") {
        return Err(ServeError::Config("the bearer token is empty".into()));
    }
    Ok(token)
}

/// Builds a runtime and serves until SIGTERM/SIGINT (the binary's entry point).
/// The process environment is the caller's: `gantrack-serve`'s `main` sets
/// `RAYON_NUM_THREADS=1` unless it is set (see the binary for why and why
/// only `main` may), and a library function cannot know that no other thread
/// runs, so this one changes nothing of the environment.
pub fn run(config: ServeConfig) -> Result<(), ServeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("gantrack-io")
        .build()
        .map_err(|e| ServeError::Runtime(e.to_string()))?;
    let drain = config.shutdown_timeout();
    let result = runtime.block_on(serve(config, wait_for_shutdown_signal(), |_| {}));
    // Jobs still running on blocking threads get the drain time once more, then the process exits.
    runtime.shutdown_timeout(drain);
    result
}

/// Resolves on SIGTERM or SIGINT.
pub async fn wait_for_shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) {
            (Ok(mut term), Ok(mut int)) => {
                tokio::select! {
                    _ = term.recv() => info!(signal = "SIGTERM", "shutting down"),
                    _ = int.recv() => info!(signal = "SIGINT", "shutting down"),
                }
            }
            _ => {
                warn!("cannot install signal handlers; Ctrl-C only");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Reloads the models on every SIGHUP.
async fn reload_on_sighup(engine: Arc<Engine>, health: tonic_health::server::HealthReporter) {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let Ok(mut hup) = signal(SignalKind::hangup()) else {
            warn!("cannot install the SIGHUP handler; use the admin reload call");
            return;
        };
        while hup.recv().await.is_some() {
            info!(signal = "SIGHUP", "reloading models");
            if engine.load_models().await.is_ok() {
                health.set_service_status("", ServingStatus::Serving).await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (engine, health);
    }
}

/// Serves until `shutdown` resolves, then drains. `on_bound` is called with the
/// bound addresses once both listeners are up (tests use it with port 0).
pub async fn serve(
    config: ServeConfig,
    shutdown: impl Future<Output = ()>,
    on_bound: impl FnOnce(BoundAddrs),
) -> Result<(), ServeError> {
    config.validate().map_err(ServeError::Config)?;
    let auth = BearerAuth::new(read_token(&config)?);
    info!(config = %config.to_log_json(), "effective configuration");
    let engine = Arc::new(Engine::new(&config));
    let metrics = metrics_handle();
    if metrics.is_none() {
        warn!("another metrics recorder is installed; /metrics will answer 500");
    }

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_service_status("", ServingStatus::NotServing).await;
    health_reporter
        .set_not_serving::<super::pb::prediction_service_server::PredictionServiceServer<grpc::GrpcService>>()
        .await;
    let routes = grpc::routes(engine.clone(), auth.clone(), health_service).map_err(ServeError::Runtime)?;
    let router = http::router(engine.clone(), metrics, auth.clone());

    let grpc_listener = TcpListener::bind(config.grpc_addr)
        .await
        .map_err(|source| ServeError::Bind { addr: config.grpc_addr, source })?;
    let http_listener = TcpListener::bind(config.http_addr)
        .await
        .map_err(|source| ServeError::Bind { addr: config.http_addr, source })?;
    let bound = BoundAddrs {
        grpc: grpc_listener.local_addr().map_err(|e| ServeError::Runtime(e.to_string()))?,
        http: http_listener.local_addr().map_err(|e| ServeError::Runtime(e.to_string()))?,
    };
    let tls = match (&config.tls_cert, &config.tls_key) {
        (Some(cert), Some(key)) => {
            let read =
                |p: &std::path::Path| std::fs::read(p).map_err(|e| ServeError::Tls(format!("{}: {e}", p.display())));
            Some((read(cert)?, read(key)?))
        }
        _ => None,
    };
    let scheme = if tls.is_some() { "https" } else { "http" };
    info!(
        grpc_addr = %bound.grpc, http_addr = %bound.http, tls = tls.is_some(), auth = auth.enabled(),
        "listening: gRPC on {} and HTTP on {scheme}://{}", bound.grpc, bound.http
    );
    on_bound(bound);

    // The shutdown fan-out: one signal for the engine (streams), tonic and axum.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let drain = config.shutdown_timeout();

    let mut grpc_builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        .trace_fn(|request| tracing::info_span!("grpc", path = %request.uri().path()));
    if let Some((cert, key)) = &tls {
        let identity = tonic::transport::Identity::from_pem(cert, key);
        grpc_builder = grpc_builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| ServeError::Tls(e.to_string()))?;
    }
    let grpc_incoming = tonic::transport::server::TcpIncoming::from(grpc_listener).with_nodelay(Some(true));
    let mut grpc_stop = stop_rx.clone();
    let grpc_server = grpc_builder.add_routes(routes).serve_with_incoming_shutdown(grpc_incoming, async move {
        let _ = grpc_stop.wait_for(|s| *s).await;
    });

    let http_handle = axum_server::Handle::new();
    let http_app = router.into_make_service();
    let http_std = http_listener.into_std().map_err(|e| ServeError::Runtime(e.to_string()))?;
    let http_server = {
        let handle = http_handle.clone();
        async move {
            match &tls {
                Some((cert, key)) => {
                    let rustls = axum_server::tls_rustls::RustlsConfig::from_pem(cert.clone(), key.clone())
                        .await
                        .map_err(|e| ServeError::Tls(e.to_string()))?;
                    axum_server::from_tcp_rustls(http_std, rustls)
                        .map_err(|e| ServeError::Runtime(e.to_string()))?
                        .handle(handle)
                        .serve(http_app)
                        .await
                        .map_err(|e| ServeError::Runtime(e.to_string()))
                }
                None => axum_server::from_tcp(http_std)
                    .map_err(|e| ServeError::Runtime(e.to_string()))?
                    .handle(handle)
                    .serve(http_app)
                    .await
                    .map_err(|e| ServeError::Runtime(e.to_string())),
            }
        }
    };

    // Load the models after the listeners are up, so liveness answers at once and
    // readiness flips when they are loaded.
    let loader = {
        let engine = engine.clone();
        let health = health_reporter.clone();
        async move {
            match engine.load_models().await {
                Ok(_) => {
                    health.set_service_status("", ServingStatus::Serving).await;
                    health.set_serving::<super::pb::prediction_service_server::PredictionServiceServer<grpc::GrpcService>>().await;
                    Ok(())
                }
                Err(e) => Err(ServeError::Models(e.to_string())),
            }
        }
    };
    let expiry = {
        let engine = engine.clone();
        async move {
            let mut tick = tokio::time::interval(engine.expiry_interval());
            loop {
                tick.tick().await;
                let removed = engine.expire_idle();
                if removed > 0 {
                    info!(removed, "expired idle scenes");
                }
            }
        }
    };
    let sighup = tokio::spawn(reload_on_sighup(engine.clone(), health_reporter.clone()));
    let expiry = tokio::spawn(expiry);

    let servers = async {
        let (g, h) = tokio::join!(grpc_server, http_server);
        g.map_err(|e| ServeError::Runtime(format!("gRPC: {e}")))?;
        h
    };
    tokio::pin!(servers);
    let stop = {
        let engine = engine.clone();
        let health = health_reporter.clone();
        let http_handle = http_handle.clone();
        move || async move {
            engine.begin_shutdown();
            health.set_service_status("", ServingStatus::NotServing).await;
            health
                .set_not_serving::<super::pb::prediction_service_server::PredictionServiceServer<grpc::GrpcService>>()
                .await;
            let _ = stop_tx.send(true);
            http_handle.graceful_shutdown(Some(drain));
        }
    };

    let outcome = tokio::select! {
        r = &mut servers => Some(r),
        r = loader => match r {
            Ok(()) => {
                // Models are loaded: serve until the shutdown signal or a server error.
                tokio::select! {
                    r = &mut servers => Some(r),
                    _ = shutdown => None,
                }
            }
            Err(e) => {
                error!(error = %e, "initial model load failed; stopping");
                stop().await;
                let _ = tokio::time::timeout(drain, &mut servers).await;
                sighup.abort();
                expiry.abort();
                return Err(e);
            }
        },
    };
    let result = match outcome {
        Some(r) => r,
        None => {
            stop().await;
            match tokio::time::timeout(drain, &mut servers).await {
                Ok(r) => {
                    info!("drained; bye");
                    r
                }
                Err(_) => {
                    warn!(timeout_s = drain.as_secs_f64(), "in-flight requests did not finish in time; exiting anyway");
                    Ok(())
                }
            }
        }
    };
    sighup.abort();
    expiry.abort();
    result
}

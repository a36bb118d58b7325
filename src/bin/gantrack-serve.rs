//! `gantrack-serve`: the prediction service (gRPC and HTTP/JSON). Every flag has
//! a `GANTRACK_*` environment variable; `gantrack-serve --help` lists them.

use anyhow::Context;
use clap::Parser;
use gantrack::service::{ServeConfig, run, telemetry::init_logging};

/// The gemm thread count the service runs with unless the environment sets one.
const DEFAULT_RAYON_THREADS: &str = "1";

fn main() -> anyhow::Result<()> {
    // On two cores one gemm thread per worker is faster than the workers
    // competing for a shared rayon pool, so RAYON_NUM_THREADS defaults to 1.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: `set_var` is sound only while no other thread can read or
        // write the environment. This is the first statement of `main`: no
        // thread has been started yet (no runtime, no logger, no rayon pool;
        // the standard library starts none before `main`), and nothing here
        // reads the environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", DEFAULT_RAYON_THREADS) };
    }
    let config = ServeConfig::parse();
    init_logging(&config).map_err(anyhow::Error::msg)?;
    run(config).context("gantrack-serve")
}

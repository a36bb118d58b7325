//! `gantrack-serve`: the prediction service (gRPC and HTTP/JSON). Every flag has
//! a `GANTRACK_*` environment variable; `gantrack-serve --help` lists them.

use anyhow::Context;
use clap::Parser;
use gantrack::service::{ServeConfig, run, telemetry::init_logging};

fn main() -> anyhow::Result<()> {
    let config = ServeConfig::parse();
    init_logging(&config).map_err(anyhow::Error::msg)?;
    run(config).context("gantrack-serve")
}

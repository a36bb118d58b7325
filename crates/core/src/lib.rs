//! gantrack-core: the vocabulary every other gantrack crate shares.
//!
//! Model configuration ([`config`]), dynamic systems and their registry
//! ([`systems`]: Lotka-Volterra, the six-car highway scene), windowed data sets
//! ([`dataset`]), normalisation and model directories ([`model`]), and the
//! statistics the filter, the service and the studies use ([`stats`]).
//!
//! Invariant: this crate knows no network layer (candle), no inference kernel,
//! no wire protocol and no recorded data format; it is plain data and
//! arithmetic. See `ARCHITECTURE.md` for the crate graph.

pub mod config;
pub mod dataset;
pub mod model;
pub mod stats;
pub mod systems;

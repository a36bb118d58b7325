//! gantrack-studies: the paper's studies and their reports.
//!
//! Evaluation and report pages ([`eval`]), SVG figures ([`plot`]), the highway
//! training recipes of the model and the baselines ([`jobs`]), and the
//! `gantrack-train` binary on top.
//!
//! Invariant: nothing depends on this crate; it may use every crate but the service.

pub mod eval;
pub mod jobs;
pub mod plot;

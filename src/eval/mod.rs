//! Evaluation: distribution statistics and the paper's studies.

pub mod eth_ucy;
pub mod eth_ucy_report;
pub mod highway;
pub mod highway_crossval;
pub mod highway_report;
pub mod lotka_volterra;
pub mod stats;
pub mod tracking;

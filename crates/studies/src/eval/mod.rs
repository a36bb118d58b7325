//! Evaluation: the paper's studies (the statistics they use are `gantrack_core::stats`).

pub mod calibration;
pub mod eth_ucy;
pub mod eth_ucy_report;
pub mod eth_ucy_tracking;
pub mod highway;
pub mod highway_crossval;
pub mod highway_report;
pub mod lotka_volterra;
pub mod tracking;
pub mod tracking_defaults;

//! The commands of `gantrack-train`, one module per domain; `common` holds
//! what several of them share.

pub mod calibration;
pub mod common;
pub mod eth_ucy;
pub mod highway;
pub mod lotka_volterra;
pub mod tracking;

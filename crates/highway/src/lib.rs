//! gantrack-highway: the highway data pipeline (paper Section V).
//!
//! Recorded and simulated traffic in one track representation ([`track`]), the
//! NGSIM and CommonRoad readers ([`ngsim`], [`commonroad`]), the traffic
//! simulator ([`simulator`]), EKF smoothing ([`smoothing`]), simulated versus
//! real statistics ([`calibration`]), six-car case cutting with labels, splits
//! and folds ([`scenes`]), the checked-in split of the real windows
//! ([`pinned_split`]), and training sets ([`dataset`]).
//!
//! The scene itself (state layout, update, agents) is `gantrack_core::systems::highway`.
//! Invariant: this crate never knows networks, training, inference or reports.

pub mod calibration;
pub mod commonroad;
pub mod dataset;
pub mod ngsim;
pub mod pinned_split;
pub mod scenes;
pub mod simulator;
pub mod smoothing;
pub mod track;

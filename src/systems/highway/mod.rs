//! Highway vehicles (paper Section V): NGSIM readers, a traffic simulator,
//! EKF smoothing and the six-car scenes the networks learn from.

pub mod calibration;
pub mod commonroad;
pub mod dataset;
pub mod ngsim;
pub mod scenes;
pub mod simulator;
pub mod smoothing;
pub mod track;

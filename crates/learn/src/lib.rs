//! gantrack-learn: training.
//!
//! The candle networks and the fused LSTM op ([`nn`]), consensus optimisation,
//! RMSProp, the trainer and export ([`train`]), model directories with both
//! networks' trainable parameters ([`model`]), and the baselines ([`baselines`]).
//!
//! Invariant: this crate is the only one that knows candle (besides the studies
//! that drive it); it never knows a recorded data format, a report, or the
//! service.

pub mod baselines;
pub mod model;
pub mod nn;
pub mod train;

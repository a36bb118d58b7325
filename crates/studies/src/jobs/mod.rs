//! Training recipes of the highway study: the vehicle model (simulated
//! pre-training, real fine-tuning) and the Table I baselines.

pub mod baselines;
pub mod highway;

//! Training recipes of the studies: the highway vehicle model (simulated
//! pre-training, real fine-tuning), the Table I baselines, and the ETH/UCY
//! pedestrian models.

pub mod baselines;
pub mod highway;
pub mod pedestrian;

//! gantrack-pedestrian: the pedestrian data pipeline (ETH/UCY).
//!
//! The ETH/UCY text format, the five leave-one-out splits and Social GAN's
//! test windows ([`eth_ucy`]), and recordings as crowds and training examples
//! of the pedestrian scene ([`dataset`]).
//!
//! The scene itself (state layout, causal neighbour rule, agents, joint crowd
//! rollouts) is `gantrack_core::systems::pedestrian`.
//! Invariant: this crate never knows networks, training, inference or reports,
//! and the service does not link it.

pub mod dataset;
pub mod eth_ucy;

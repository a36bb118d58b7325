//! Training: datasets, RMSProp, GAN update directions with consensus
//! optimisation, the start-up self-test, checkpoints and the training loop.

pub mod dataset;
pub mod gan_step;
pub mod highway;
pub mod job;
pub mod pedestrian;
pub mod rmsprop;
pub mod selftest;
pub mod trainer;

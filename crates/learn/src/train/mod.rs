//! Training: RMSProp, GAN update directions with consensus
//! optimisation, the start-up self-test, checkpoints and the training loop.

pub mod gan_step;
pub mod job;
pub mod rmsprop;
pub mod selftest;
pub mod trainer;

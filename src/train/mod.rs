//! Training: datasets, optimiser, GAN steps with consensus optimisation, checkpoints.

pub mod dataset;

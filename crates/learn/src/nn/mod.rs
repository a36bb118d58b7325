//! The networks: the conditional GAN's generator and discriminator (paper
//! Section III-B) as differentiable candle graphs for training (the graph-free
//! `f32` path for inference is `gantrack_infer::inference`).
//!
//! Invariants: parameter order and names are fixed by
//! `gantrack_core::model::params::param_specs`; the autograd forward ([`gan`])
//! and the inference forward (`gantrack_infer::inference`) compute the same
//! function (tested in [`gan`]); every op used in training is twice
//! differentiable (consensus optimisation needs second derivatives).

pub mod cell_op;
pub mod gan;
pub mod lstm_op;
pub mod params;

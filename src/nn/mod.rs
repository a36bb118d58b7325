//! The networks: the conditional GAN's generator and discriminator (paper
//! Section III-B), as differentiable candle graphs for training and as a
//! graph-free `f32` path for inference.
//!
//! Invariants: parameter order and names are fixed by [`params::param_specs`];
//! the autograd forward ([`gan`]) and the inference forward ([`inference`])
//! compute the same function; every op used in training is twice
//! differentiable (consensus optimisation needs second derivatives).

pub mod cell_op;
pub mod gan;
pub mod inference;
pub mod kernels;
pub mod lstm_op;
pub mod params;

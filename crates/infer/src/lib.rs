//! gantrack-infer: what a trained model does at run time, without candle.
//!
//! The graph-free `f32` generator on `gemm` ([`inference`], [`kernels`]),
//! loading a model directory straight into its weights ([`model`]), the
//! autoregressive rollout ([`rollout`]), the mixture particle filter with the
//! generator as proposal ([`tracking`]) and planner summaries ([`summary`]).
//!
//! Invariant: this crate never knows the training stack (candle, optimisers,
//! the discriminator's weights), the studies, or a wire protocol. The service
//! links it and `gantrack-core` only.

pub mod inference;
pub mod kernels;
pub mod model;
pub mod rollout;
pub mod summary;
pub mod tracking;

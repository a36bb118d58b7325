//! gantrack: interaction-aware multi-agent tracking and probabilistic behaviour
//! prediction with a conditional GAN (Li, Ma, Tomizuka, ICRA 2019).
//!
//! See `ARCHITECTURE.md` for the bird's-eye view and the code map.

pub mod baselines;
pub mod config;
pub mod eval;
pub mod model;
pub mod nn;
pub mod plot;
pub mod rollout;
pub mod service;
pub mod summary;
pub mod systems;
pub mod tracking;
pub mod train;

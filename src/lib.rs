//! gantrack: interaction-aware multi-agent tracking and probabilistic behaviour
//! prediction with a conditional GAN (Li, Ma, Tomizuka, ICRA 2019).
//!
//! This crate is the service, `gantrack-serve`: a protocol-free engine behind
//! thin gRPC and HTTP adapters. It builds on `gantrack-core` (systems, model
//! cards, statistics) and `gantrack-infer` (the generator, rollouts, the
//! filter) only. See `ARCHITECTURE.md` for the crate graph.

pub mod service;

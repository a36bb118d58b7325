//! The prediction service: a long-running gRPC and HTTP/JSON server that loads
//! trained generators, keeps one mixture particle filter per tracked scene, takes
//! streamed measurements and returns sampled multi-agent trajectory distributions
//! with planner-ready summaries.
//!
//! Layers, and the one rule between them: only the adapters know protobuf and JSON.
//! - Protocol-free core: [`engine`] (scenes, models, worker pool, limits),
//!   [`scene`] (one scene's filter and time grid), [`prediction`] (rollouts and
//!   summaries), [`request`] (request types and validation), [`models`] (the
//!   served set and hot reload), [`agents`] (named agents over the flat state),
//!   [`pool`], [`error`], [`config`], [`auth`], [`telemetry`].
//! - Adapters: [`grpc`] (tonic services, health, reflection) and [`http`]
//!   (axum routes), both via [`convert`] to and from the generated [`pb`] types.
//! - [`server`]: binds both listeners, handles signals (SIGTERM/SIGINT: graceful
//!   shutdown; SIGHUP: model reload), expires idle scenes.

pub mod agents;
pub mod auth;
pub mod codec;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod grpc;
pub mod http;
pub mod models;
pub mod pb;
pub mod pool;
pub mod prediction;
pub mod request;
pub mod scene;
pub mod server;
pub mod telemetry;
pub mod time;

pub use config::ServeConfig;
pub use engine::Engine;
pub use error::{ErrorKind, ServiceError};
pub use server::{run, serve};

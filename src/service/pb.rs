//! The generated protobuf messages and services of `proto/gantrack/v1`, their
//! protobuf-JSON serde implementations (pbjson: the HTTP API's bodies), and the
//! encoded descriptor set that server reflection serves.

#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("gantrack.v1");
include!(concat!(env!("OUT_DIR"), "/gantrack.v1.serde.rs"));

/// The encoded `FileDescriptorSet` of the gantrack.v1 protos (for reflection).
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("gantrack_v1_descriptor");

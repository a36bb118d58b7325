//! Compiles `proto/gantrack/v1/*.proto` with the pure-Rust `protox` compiler (no
//! system protoc needed, also in CI and the Docker builder stage) and generates
//! from its descriptor set:
//! - the prost messages and tonic services (`gantrack.v1.rs`), whose gRPC codec is
//!   `service::codec::WireCodec` (prost, with undecodable messages answered
//!   INVALID_ARGUMENT instead of tonic's INTERNAL);
//! - serde implementations that follow the canonical protobuf JSON mapping
//!   (`gantrack.v1.serde.rs`, by pbjson-build) for the HTTP API's bodies: 64-bit
//!   integers as strings, both lowerCamelCase and proto field names accepted,
//!   unknown fields rejected; written with the proto field names and with every
//!   field, defaults included;
//! - the encoded descriptor set for server reflection (`compile_fds` does not
//!   write it itself).

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let protos = ["proto/gantrack/v1/gantrack.proto"];
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let encoded = fds.encode_to_vec();
    std::fs::write(out.join("gantrack_v1_descriptor.bin"), &encoded)?;
    tonic_prost_build::configure().codec_path("crate::service::codec::WireCodec").compile_fds(fds)?;
    pbjson_build::Builder::new()
        .register_descriptors(&encoded)?
        .preserve_proto_field_names()
        .emit_fields()
        .build(&[".gantrack.v1"])?;
    Ok(())
}

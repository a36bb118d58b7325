//! Compiles `proto/gantrack/v1/*.proto` with the pure-Rust `protox` compiler (no
//! system protoc needed, also in CI and the Docker builder stage) and generates
//! the prost messages and tonic services from its descriptor set. The descriptor
//! set is written to OUT_DIR for server reflection: `compile_fds` does not write
//! it itself.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let protos = ["proto/gantrack/v1/gantrack.proto"];
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("gantrack_v1_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        // The same messages are the HTTP API's JSON bodies (snake_case fields,
        // absent fields take their protobuf defaults).
        .type_attribute(".gantrack.v1", "#[derive(serde::Serialize, serde::Deserialize)] #[serde(default)]")
        .compile_fds(fds)?;
    Ok(())
}

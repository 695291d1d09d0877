//! Generates ciql.v1 from proto/ with protox (a pure-Rust protobuf compiler), so no system
//! protoc is needed, and writes the file descriptor set that gRPC reflection serves.
use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "ciql/v1/system.proto",
        "ciql/v1/envs.proto",
        "ciql/v1/datasets.proto",
        "ciql/v1/jobs.proto",
        "ciql/v1/policies.proto",
        "ciql/v1/sweeps.proto",
        "ciql/v1/video.proto",
    ];
    for proto in protos {
        println!("cargo:rerun-if-changed={proto}");
    }
    let fds = protox::compile(protos, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("ciql_v1_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}

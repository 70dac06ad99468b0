//! Generates TensorBoard's event messages from `proto/tensorboard/event.proto` with prost (messages only, no
//! service), with the protoc binary vendored so that a fresh machine needs no system protoc.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let file = "proto/tensorboard/event.proto";
    config.compile_protos(&[file], &["proto"])?;
    println!("cargo:rerun-if-changed={file}");
    Ok(())
}

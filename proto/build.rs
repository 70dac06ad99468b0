//! Generates the `vsn.v1` prost messages and tonic service from `proto/vsn/v1/learner.proto`, with the protoc
//! binary vendored so that a fresh machine needs no system protoc.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    // Payloads stay `bytes::Bytes` so a weight broadcast is shared, not copied, across subscribers.
    config.bytes(["."]);
    let files = ["proto/vsn/v1/learner.proto"];
    tonic_prost_build::configure().compile_with_config(config, &files, &["proto"])?;
    for file in files {
        println!("cargo:rerun-if-changed={file}");
    }
    Ok(())
}

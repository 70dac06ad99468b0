//! Generates the `vsn.v1` prost messages and tonic service from `proto/vsn/v1/learner.proto`, with the protoc
//! binary vendored so that a fresh machine needs no system protoc.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY of intent: build scripts are single-threaded; the variable tells prost-build where protoc is.
    unsafe { std::env::set_var("PROTOC", protoc) };
    tonic_prost_build::configure().compile_protos(&["proto/vsn/v1/learner.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto/vsn/v1/learner.proto");
    Ok(())
}

//! gRPC wire types of the `vsn.v1` package, shared by the learner and the actors.
//!
//! Generated at build time from `proto/vsn/v1/learner.proto` by tonic-prost-build. The binaries (and their
//! tests) use this crate; `common` never sees a wire type.
//!
//! # Layout
//! - [`v1`]: the generated messages and the `Learner` service.
//! - [`codec`]: flat `f32` vectors as f32 or bf16 bytes, checked on decode.
//! - [`convert`]: this build's model fingerprint and its check; rollout statistics to and from the wire.
//! - [`transport`]: HTTP/2 settings both ends share, TLS from PEM files, token files.
//!
//! Architecture invariant: this crate is the wire only; the options and plumbing of a process are
//! `vsn-runtime`'s, the files a run leaves `vsn-artifacts`'.

pub mod codec;
pub mod convert;
pub mod transport;

/// Package `vsn.v1`, generated; the .proto file documents the messages.
#[allow(missing_docs)]
pub mod v1 {
    tonic::include_proto!("vsn.v1");
}

/// The largest message either side accepts: many times a gradient of the paper's network (4 bytes a parameter
/// in f32), leaving room for larger layouts while refusing absurd ones.
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

//! What a process of this project needs beyond its own job, the same in the `learner` and `actor` binaries.
//!
//! # Layout
//! - [`cli`]: the command-line options both binaries flatten in (codec, log format, metrics listener, client
//!   TLS files), the shutdown signal, and the mapping of a command's result to the exit status.
//! - [`telemetry`]: logging to stderr as text or JSON lines, and the Prometheus endpoint.
//!
//! Architecture invariant: nothing below this crate (`vsn-common`, `vsn-artifacts`, the wire in `vsn-proto`) runs
//! a server, installs a signal handler or a global logger; those are a process's choices, made here.

pub mod cli;
pub mod telemetry;

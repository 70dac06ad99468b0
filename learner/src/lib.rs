//! The learner: the process that holds the global policy, and the home of the project's commands.
//!
//! # Layout
//! - [`cli`]: the `learner` command line, dispatching to [`cmd`].
//! - [`cmd`]: one module per subcommand (`train`, `serve`, `eval`, …) and what they share.
//! - [`server`]: the gRPC service: push validation, rate limits, the apply thread, weight delivery, counters.
//! - [`relay`]: `learner relay`, one per host: its actors' gradients summed into one push per learner batch.
//!
//! The files a run leaves (checkpoints, metrics records, TensorBoard events, pictures) are `vsn-artifacts`';
//! the policies by name `vsn_common::registry`'s; the process plumbing `vsn-runtime`'s.

pub mod cli;
pub mod cmd;
pub mod relay;
pub mod server;

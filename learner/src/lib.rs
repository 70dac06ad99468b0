//! The learner: the process that holds the global policy, and the home of the project's commands.
//!
//! # Layout
//! - [`cli`]: the `learner` command line, dispatching to [`cmd`].
//! - [`cmd`]: one module per subcommand (`train`, `serve`, `eval`, …) and what they share.
//! - [`server`]: the gRPC service: push validation, rate limits, the apply thread, weight delivery, counters.
//! - [`checkpoint`]: safetensors checkpoints, written atomically, resumed from the newest valid one.
//! - [`tensorboard`]: TensorBoard event files (TFRecord framing of the `tensorboard` protobuf events).
//! - [`draw`]: pictures of the scene (embedded-graphics on an RGB canvas), GIF and PNG output.

pub mod checkpoint;
pub mod cli;
pub mod cmd;
pub mod draw;
pub mod server;
pub mod tensorboard;

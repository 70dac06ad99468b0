//! What a run leaves on disk, in the formats other tools read: safetensors checkpoints, the run dir's atomic
//! writes, the `metrics.jsonl` record, TensorBoard event files and pictures of the scene (PNG, GIF).
//!
//! # Layout
//! - [`checkpoint`]: the global parameters, optimizer state and version in one safetensors file; resuming from
//!   the newest valid one, pruning, keeping an earlier run's aside.
//! - [`run_dir`]: writes a crash cannot tear, and numbered places for what is kept aside.
//! - [`metrics`]: one line of `metrics.jsonl` (the learner's counters and vital signs), as written and read back.
//! - [`tensorboard`]: TensorBoard event files (TFRecord framing of the generated [`events`] messages).
//! - [`draw`]: pictures of the scene (embedded-graphics on an RGB canvas), episode strips, GIF and PNG output.
//!
//! Architecture invariant: this crate knows the files, not who writes them: no gRPC, tokio or server (checked
//! by `tests/tests/integration/architecture.rs`), so the Python package and any offline tool can read a run.

pub mod checkpoint;
pub mod draw;
pub mod metrics;
pub mod run_dir;
pub mod tensorboard;

/// Package `tensorboard`, generated: the `Event` and `Summary` messages of TensorBoard's event files, with
/// TensorFlow's field numbers.
#[allow(missing_docs)]
pub mod events {
    include!(concat!(env!("OUT_DIR"), "/tensorboard.rs"));
}

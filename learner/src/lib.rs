//! The learner: the process that holds the global policy, and the home of the project's commands.
//!
//! # Layout
//! - [`cli`]: the `learner` command line.
//! - [`draw`]: pictures of the scene (embedded-graphics on an RGB canvas), GIF and PNG output.
//! - [`eval_cmd`]: `learner eval`, the Table 1 evaluation of baselines and learned policies on shared seeds.
//! - [`serve_cmd`]: `learner serve` and the run-config options it shares with `train`.
//! - [`server`]: the gRPC service, the single apply thread, weight broadcast, metrics.
//! - [`checkpoint`]: safetensors checkpoints, written atomically, resumed from the newest valid one.
//! - [`explain_cmd`]: `learner explain`, relation contributions of a learned policy.
//! - [`health_cmd`]: `learner health`, one gRPC health check for container probes.
//! - [`plot_cmd`]: `learner plot`, training curves of run dirs.
//! - [`render_cmd`]: `learner render`, an episode as a GIF or PNG frames.
//! - [`replay_cmd`]: `learner replay`, policies over real tracker output.
//! - [`sweep_cmd`]: `learner sweep`, the hyperparameter search of the paper's section 5.
//! - [`train_cmd`]: `learner train`, a learner and actor processes on loopback, then the evaluation.

pub mod checkpoint;
pub mod cli;
pub mod draw;
pub mod eval_cmd;
pub mod explain_cmd;
pub mod health_cmd;
pub mod plot_cmd;
pub mod render_cmd;
pub mod replay_cmd;
pub mod serve_cmd;
pub mod server;
pub mod sweep_cmd;
pub mod train_cmd;

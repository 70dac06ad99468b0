//! The `learner` subcommands, one file each, and what they share.
//!
//! - [`train`]: the main job; a learner and actor processes on loopback, then the evaluation.
//! - [`serve`]: the learner alone, for actors on any host.
//! - [`relay`]: a relay for one host's actors, which sums their gradients for the learner.
//! - [`emulate`]: training as N machines would, in virtual time, on this machine.
//! - [`eval`]: the Table 1 evaluation of baselines and learned policies on shared seeds.
//! - [`explain`]: relation contributions of a learned policy (Fig. 4).
//! - [`sweep`]: the hyperparameter search of the paper's section 5.
//! - [`replay`]: policies over real tracker output (Fig. 5).
//! - [`fit`]: a scenario fitted to a site's tracks, with the check of its statistics.
//! - [`render`]: an episode as a GIF or PNG frames (Fig. 1).
//! - [`plot`]: training curves of run dirs (Fig. 3).
//! - [`health`]: one gRPC health check, for container probes.
//! - [`token`]: a cluster's shared secret, made once (compose makes it at first start).
//! - [`learner_args`]: the learner options `serve`, `train` and `sweep` share.
//! - [`tables`]: what the commands that print policy tables share: `--versus`, seed ranges, the output.

pub mod emulate;
pub mod eval;
pub mod explain;
pub mod fit;
pub mod health;
pub mod learner_args;
pub mod plot;
pub mod relay;
pub mod render;
pub mod replay;
pub mod serve;
pub mod sweep;
pub mod tables;
pub mod token;
pub mod train;

//! The learner: the process that holds the global policy, and the home of the project's commands.
//!
//! # Layout
//! - [`cli`]: the `learner` command line (`eval` today).
//! - [`eval_cmd`]: `learner eval`, the Table 1 evaluation of baselines on shared seeds.

pub mod cli;
pub mod eval_cmd;

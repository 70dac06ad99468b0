//! Everything of the visual sensor network problem that is not networking: the scene simulator, the observation
//! and relation encoding, the baseline policies and the evaluation metric.
//!
//! # Layout
//! - [`config`]: the scenario, training and run configs (TOML), their defaults and their validation, with one
//!   error type.
//! - [`sim`]: the abstract scene: objects that move, stop, turn, reverse, enter and leave; sensors with narrow views
//!   that take one of 5 actions per agent step; captures and the team reward.
//! - [`observe`]: entity vectors stacked over 4 agent steps, and relation rows batched for one matrix product.
//! - [`policy`]: the paper's baselines (`random`, `random-no-stay`, `lawn-mower`) and `greedy`.
//! - [`oracle`]: a planner that sees the future and the reach bound: the headroom above every policy.
//! - [`model`]: the relational network on burn, and its flat parameter vector in a fixed order.
//! - [`kernel`]: g's layers as fused `gemm` kernels on reusable buffers, with their backward written out: the
//!   hot path of acting and of A3C updates.
//! - [`optim`]: the optimizers for flat parameters (A3C's shared RMSProp, Adam), the global norm and its clip.
//! - [`a3c`]: the A3C worker (rollouts over several environments, n-step returns, the loss and its gradient)
//!   and the learned policy for evaluation.
//! - [`eval`]: runs policies on shared seeds in parallel; per-episode capture ratios, the summary table, traces.
//! - [`explain`]: relation contributions (the paper's section 5): which relations drive the chosen action.
//! - [`replay`]: real tracker output (MOTChallenge files) as the objects of an episode.
//! - [`telemetry`]: logging (text or JSON) and the Prometheus metrics endpoint every binary offers.
//!
//! Architecture invariant: this crate knows nothing of gRPC, prost or any wire format (the metrics endpoint is
//! plain HTTP with Prometheus text).

pub mod a3c;
pub mod config;
pub mod eval;
pub mod explain;
pub mod kernel;
pub mod model;
pub mod observe;
pub mod optim;
pub mod oracle;
pub mod policy;
pub mod replay;
pub mod sim;
pub mod telemetry;

/// Bytes no other call makes, in this process or another (the clock in nanoseconds, the process id and a count
/// of the calls in this process): an identity for a learner start or an actor's pushes, not a secret.
pub fn unique_bytes() -> Vec<u8> {
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let mut bytes = nanos.to_le_bytes().to_vec();
    bytes.extend_from_slice(&std::process::id().to_le_bytes());
    bytes.extend_from_slice(&CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed).to_le_bytes());
    bytes
}

pub use config::{ConfigError, ScenarioConfig};
pub use sim::{Action, Episode};

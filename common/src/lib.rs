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
//! - [`registry`]: the policies by name (baselines, the learned policy, the oracle), built for evaluation, and
//!   evaluation on a thread pool with a trace file.
//! - [`replay`]: real tracker output (MOTChallenge files) as the objects of an episode.
//! - [`fit`]: a scenario fitted to a site: traffic statistics of tracks, the config written from them, the check.
//!
//! Architecture invariant: this crate knows nothing of processes, networks or files a run leaves: no gRPC,
//! prost, tokio or HTTP (checked by `tests/tests/integration/architecture.rs`), no checkpoint or metrics file
//! format (those are `vsn-artifacts`).

pub mod a3c;
pub mod config;
pub mod eval;
pub mod explain;
pub mod fit;
pub mod kernel;
pub mod model;
pub mod observe;
pub mod optim;
pub mod oracle;
pub mod planner;
pub mod policy;
pub mod registry;
pub mod replay;
pub mod sim;

/// Sixteen random bytes from the operating system (with the clock, the process id and a count of the calls in
/// this process mixed in, should it have none to give): an identity for a learner start or an actor's pushes
/// that no other process guesses or repeats, even where every container's process id is 1. Not a secret.
pub fn unique_bytes() -> Vec<u8> {
    use rand::TryRng;
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let mut bytes = [0u8; 16];
    if rand::rngs::SysRng.try_fill_bytes(&mut bytes).is_err() {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let calls = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let fallback = nanos ^ (u128::from(std::process::id()) << 96) ^ (u128::from(calls) << 64);
        bytes = fallback.to_le_bytes();
    }
    bytes.to_vec()
}

pub use config::{ConfigError, ScenarioConfig};
pub use sim::{Action, Episode};

#[cfg(test)]
mod tests {
    #[test]
    fn unique_bytes_are_sixteen_and_never_repeat() {
        let drawn: std::collections::HashSet<Vec<u8>> = (0..1000).map(|_| super::unique_bytes()).collect();
        assert_eq!(drawn.len(), 1000);
        assert!(drawn.iter().all(|bytes| bytes.len() == 16));
    }
}

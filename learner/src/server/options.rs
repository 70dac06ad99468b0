//! How a learner serves: its options (run dir, checkpoints, limits, the reproducible mode) and the push limits.

use std::path::PathBuf;
use std::time::Duration;

use vsn_common::config::RunConfig;
use vsn_proto::v1::Codec;

use super::aggregate::AggregationRule;
use super::live_eval::LiveEval;

/// How `learner serve` runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where checkpoints and metrics go.
    pub run_dir: PathBuf,
    /// The scenario and A3C settings handed to actors.
    pub config: RunConfig,
    /// How pushes are gathered into updates: the batch size's target staleness, the down-weighting of stale
    /// gradients and the bound beyond which they are dropped.
    pub aggregation: AggregationRule,
    /// Versions (optimizer steps) between checkpoints.
    pub checkpoint_every: u64,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Checkpoint writes that may fail in a row before the learner stops (0: no bound): a learner that cannot
    /// save goes on for a while (a full disk may be freed) but not for ever with nothing saved.
    pub max_checkpoint_failures: u32,
    /// How long the apply thread may take no push while pushes wait for it before health turns NOT_SERVING
    /// (SERVING again once it takes one).
    pub apply_stall_limit: Duration,
    /// The gradient codec the actors must use.
    pub codec: Codec,
    /// Start from fresh weights even when the run dir holds checkpoints.
    pub fresh: bool,
    /// Seed of the initial weights.
    pub seed: u64,
    /// Limits on what one actor may push.
    pub limits: PushLimits,
    /// The shared secret every Learner RPC must carry as `authorization: Bearer TOKEN`; none when `None`.
    pub token: Option<String>,
    /// The relays' credential, apart from the actors' token: only a client that carries it may push relayed sums
    /// (and speak for the actors registered through it). No relayed sum is taken when `None`.
    pub relay_token: Option<String>,
    /// TLS (and, with a client CA, mutual TLS); plain HTTP/2 when `None`.
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// The reproducible mode: pushes applied in a fixed round-robin order over actor slots; in order of arrival
    /// when `None`.
    pub reproducible: Option<Reproducible>,
    /// TensorBoard event files in `RUN_DIR/tensorboard` (one a start); none when false.
    pub tensorboard: bool,
    /// Evaluations and episode images of the current weights while serving.
    pub live_eval: LiveEval,
}

/// A reproducible run (see [`order`]): the same seed, scenario, slot count and binary give the same updates, so
/// bit-identical checkpoints, run after run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reproducible {
    /// Actor slots: exactly this many actors take part, each pushing in its turn.
    pub slots: u32,
    /// Updates to apply in this start; pushes after them are answered "not applied". No end when `None`.
    pub updates: Option<u64>,
}

/// Limits that bound how much one actor, buggy or poisoned, can move the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushLimits {
    /// Pushes per second one actor id may make, with a burst of as many; 0 for no limit.
    pub max_push_rate: f64,
    /// Gradients whose global norm (before clipping) exceeds this are refused; 0 for no limit.
    pub refuse_norm_above: f64,
    /// Pushes per second from one peer address, whatever actor ids they name, with a burst of as many; 0 for no
    /// limit. What a client cannot step around by choosing new ids.
    pub max_host_push_rate: f64,
    /// `GetWeights` replies that carry parameters (the whole parameter vector each) per second to one client, with a burst of
    /// [`WEIGHTS_BURST_SECONDS`] seconds' worth (every actor of a big host fetching at once); 0 for no limit.
    pub max_host_weights_rate: f64,
}

/// The burst of [`PushLimits::max_host_weights_rate`], in seconds of its rate.
pub const WEIGHTS_BURST_SECONDS: f64 = 15.0;

impl Default for PushLimits {
    fn default() -> Self {
        // Far above what training sends (BENCHMARKS.md has actors' push rates and gradient norms), so only a broken
        // or hostile actor meets them. Every applied gradient is clipped to `max_grad_norm` anyway; the norm limit
        // catches garbage, the clip bounds the step.
        // The host limit is above what one learner absorbs (BENCHMARKS.md "Across hosts"), so only a host that
        // floods it, with one id or many, meets it.
        // Actors take their weights from push replies; `GetWeights` sends parameters only when an actor starts or
        // a push was answered without them, so 20/s (a burst of 300) is far above what a host of actors asks.
        Self { max_push_rate: 50.0, refuse_norm_above: 1e6, max_host_push_rate: 2000.0, max_host_weights_rate: 20.0 }
    }
}

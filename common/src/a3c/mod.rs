//! The A3C worker of the paper's section 4.2: several environments, every sensor controlled by the same policy,
//! and one main agent per environment whose transitions are trained on.
//!
//! One call of [`A3cWorker::rollout`] runs `t_max` agent steps in every environment, with two batched inference
//! passes per step: one over the trained segments (the main agents'), whose g activations are kept, and one over
//! the other sensors. Then it returns the flat gradient of `−log π(a|s)·A − β·H(π) + c_v·(R − V)²`, averaged over
//! the transitions, where `R` is the n-step return bootstrapped from `V` at the end of the rollout (never past the
//! end of an episode) and `A = R − V`. f and the heads are differentiated by burn's autodiff from the kept segment
//! sums; g's gradient is taken from the kept activations by [`crate::kernel::backward`], so g runs once per row
//! and step and never a second time for the update (one row pass in eight saved at five sensors), and no update
//! materialises all of a rollout's rows at once. g itself runs as [`crate::kernel`]'s fused layers.
//!
//! With `baseline = "counterfactual"` the policy gradient's `A` is `R − b` instead, where `b` is COMA's
//! counterfactual baseline taken one step through the simulator: before each real step the worker re-runs it on
//! copies of the scene once per action of each trained sensor, the other sensors' actions kept (the copies carry
//! the scene's generator, so they meet the motion the real step will), and `b = Σ_a π(a|s) · (r(a) + γ·V(s'(a)))`
//! from the re-runs' rewards and the value head on their next states, in one more batched inference pass a step.
//!
//! The main agent, drawn per episode and fixed for it, is credited as `credit` says (its own captures by
//! default, the team's in the paper). With
//! `train_all_sensors` every sensor's transitions are trained on instead, an option beyond the paper. From weights
//! the learner made before using `imitation_updates` gradients ([`A3cWorker::rollout_for`]) the policy term is the cross-entropy to the
//! greedy rule's action in each trained state instead, while the policy still acts (a warm start beyond the
//! paper).
//!
//! With `prior` set ([`PolicyPrior`]), every distribution the policy acts with, in training and in evaluation,
//! is the network's tilted towards a hand-made rule's action, `π(a|s) ∝ exp(f(s)_a + w·[a = rule(s)])`, and the
//! loss differentiates that distribution (residual policy learning over the rule); the entropy bonus is then
//! the network's own distribution's, which pulls its logits level (towards the rule) rather than against the tilt.
//!
//! `worker` holds [`A3cWorker`], `network` the learned policy for evaluation, [`NetworkPolicy`]; this module the
//! rollout's types and the inference helpers both use.

use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use crate::config::{Prior, TrainingConfig};
use crate::kernel::{self, RelationActivations, RelationWeights};
use crate::model::{RELATION_FEATURES, RelationalNet};
use crate::observe::RelationBatch;
use crate::planner::Planner;
use crate::policy::{Greedy, Policy};
use crate::sim::Action;

mod network;
mod worker;

pub use network::NetworkPolicy;
pub use worker::{A3cWorker, Acted};

/// Training episodes draw seeds with the top bit set, so they never meet evaluation seeds (small numbers).
pub const TRAINING_SEED_BIT: u64 = 1 << 63;

/// The rule a learned policy is tilted towards and the tilt ([`crate::config::Prior`], `training.prior_weight`):
/// part of what a trained policy is, as its weights are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyPrior {
    /// The rule; [`Prior::None`] for the network's own distribution.
    pub rule: Prior,
    /// The tilt added to the rule's action's logit.
    pub weight: f32,
}

impl PolicyPrior {
    /// No prior: the network's own distribution.
    pub const NONE: Self = Self { rule: Prior::None, weight: 0.0 };

    /// The prior a run config trains with.
    pub fn of(training: &TrainingConfig) -> Self {
        match training.prior {
            Prior::None => Self::NONE,
            rule => Self { rule, weight: training.prior_weight as f32 },
        }
    }

    /// A fresh instance of the rule, `None` without a prior (or with a tilt of 0, which changes nothing).
    pub(crate) fn rule_policy(&self) -> Option<Box<dyn Policy>> {
        if self.weight == 0.0 {
            return None;
        }
        match self.rule {
            Prior::None => None,
            Prior::Greedy => Some(Box::new(Greedy::default())),
            Prior::Planner => Some(Box::new(Planner::default())),
        }
    }
}

/// Tilts one segment's 5 probabilities towards `action`: its probability times `e^weight`, then all renormalised
/// (the softmax of the logits with `weight` added to `action`'s).
pub(crate) fn tilt(probabilities: &mut [f32], action: Action, weight: f32) {
    probabilities[action.index()] *= weight.exp();
    let total: f32 = probabilities.iter().sum();
    for p in probabilities.iter_mut() {
        *p /= total;
    }
}

/// What a rollout saw and how the model looked, sent beside the gradient.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RolloutStats {
    /// Agent steps taken, summed over environments.
    pub agent_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Captures in the finished episodes.
    pub captured: u64,
    /// Appearances in the finished episodes.
    pub appeared: u64,
    /// Mean policy entropy over the trained transitions, in nats (under a prior, of the network's own
    /// distribution, before the tilt).
    pub entropy: f64,
    /// Fraction of g's 256 output units that were positive for at least one relation row.
    pub live_g_fraction: f64,
    /// Mean L2 norm of the summed relation features of a segment.
    pub summed_feature_norm: f64,
    /// Mean squared error of the value estimates.
    pub value_loss: f64,
    /// `1 − Var(R − V) / Var(R)` over the trained transitions: the share of the returns' variance the value
    /// estimates account for (1 at best, 0 no better than the returns' mean, below 0 worse).
    pub explained_variance: f64,
}

/// A gradient and what it was computed from.
#[derive(Debug, Clone)]
pub struct RolloutGradient {
    /// Flat gradient in the model's parameter order.
    pub gradient: Vec<f32>,
    /// Rollout statistics and vital signs.
    pub stats: RolloutStats,
}

/// g over a batch with the fused kernels, and each segment's sum of relations into `summed`.
pub(super) fn relation_sums(
    weights: &RelationWeights,
    features: &[f32],
    row_segments: &[u32],
    segments: usize,
    activations: &mut RelationActivations,
    summed: &mut Vec<f32>,
) {
    kernel::forward(weights, features, activations);
    summed.clear();
    summed.resize(segments * RELATION_FEATURES, 0.0);
    kernel::add_segment_sums(activations, row_segments, summed);
}

/// f and the heads of the inference model on segment sums: 5 action probabilities a segment, and the values.
pub(super) fn heads(model: &RelationalNet, summed: &[f32], segments: usize, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let summed = Tensor::<2>::from_data(TensorData::new(summed.to_vec(), [segments, RELATION_FEATURES]), device);
    let (logits, values) = model.heads(summed);
    let probabilities = softmax(logits, 1).try_into_vec_as::<f32>().expect("probabilities read back");
    (probabilities, values.try_into_vec_as::<f32>().expect("values read back"))
}

/// Picks an action index from logits: the most likely, or a draw from the softmax.
pub(super) fn choose(probabilities: &[f32], deterministic: bool, rng: &mut Pcg64Mcg) -> usize {
    if deterministic {
        let mut best = 0;
        for (i, &p) in probabilities.iter().enumerate() {
            if p > probabilities[best] {
                best = i;
            }
        }
        return best;
    }
    let total: f32 = probabilities.iter().sum();
    let mut draw = rng.random::<f32>() * total;
    for (i, &p) in probabilities.iter().enumerate() {
        if draw < p {
            return i;
        }
        draw -= p;
    }
    probabilities.len() - 1
}

/// The action probabilities and values of every segment of a batch (5 probabilities a segment); `scratch` holds
/// one block of g's activations and the segment sums.
pub(super) fn action_probabilities(
    model: &RelationalNet,
    weights: &RelationWeights,
    batch: &RelationBatch,
    scratch: &mut (RelationActivations, Vec<f32>),
    device: &Device,
) -> (Vec<f32>, Vec<f32>) {
    let (activations, summed) = scratch;
    summed.clear();
    summed.resize(batch.segments() * RELATION_FEATURES, 0.0);
    kernel::forward_sums(weights, batch.features(), batch.row_segments(), summed, activations);
    heads(model, summed, batch.segments(), device)
}

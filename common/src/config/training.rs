//! The A3C settings: rollouts, losses, the optimizer and the learning-rate schedule. The optimizers themselves
//! are in [`crate::optim`].

use serde::{Deserialize, Serialize};

use super::{ConfigError, load};

/// Which optimizer the learner applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    /// A3C's RMSProp with statistics shared by all actors.
    Rmsprop,
    /// Adam with bias correction.
    Adam,
}

/// How the learning rate grows with the number of gradients one update averages (the learner aggregates the
/// pushes that arrive for one update into their mean; see ARCHITECTURE.md, "How gradients become updates").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BatchLrScaling {
    /// As n steps at once: the step is the sum of the n gradients' steps, each normalised by the running scale of
    /// single gradients (the optimizer's statistics take the batch's mean square, not the square of its mean), so
    /// an update of n pushes moves as far as n sequential updates from the same weights would, whether the
    /// gradients agree (n times one step) or are noise (√n times one step).
    Sum,
    /// The mean's step times √n, with the statistics of the mean: the square-root rule for adaptive optimizers
    /// (Malladi et al. 2022).
    Sqrt,
    /// The mean's step times n, with the statistics of the mean: the linear scaling rule of Goyal et al.
    /// (2017), made for SGD.
    Linear,
    /// The same rate whatever n.
    None,
    /// AdaScale (Johnson et al. 2020): the rate times the gain r = (1 + φ)/(1 + φ/n), where φ is the learner's
    /// measured gradient noise scale in single gradients, so the rate grows as n while the gradients are mostly
    /// noise and stays while they agree; the learning-rate schedule advances by r per update (scale-invariant
    /// iterations) instead of by n, and the statistics are those of single gradients, as with `sum`. No warm-up:
    /// the gain is 1 until the noise scale is measured.
    #[serde(rename = "adascale")]
    AdaScale,
}

impl BatchLrScaling {
    /// The factor for a batch of `n` gradients when the measured noise scale is `noise_scale` (in single
    /// gradients; `None` before it is measured, when AdaScale's gain is 1).
    pub fn factor(self, n: usize, noise_scale: Option<f64>) -> f64 {
        let n = n.max(1) as f64;
        match self {
            BatchLrScaling::Sqrt => n.sqrt(),
            BatchLrScaling::Sum | BatchLrScaling::Linear => n,
            BatchLrScaling::None => 1.0,
            BatchLrScaling::AdaScale => noise_scale.map_or(1.0, |phi| adascale_gain(phi, n)),
        }
    }

    /// Whether the optimizer's statistics take the batch's mean square (the scale of single gradients) rather
    /// than the square of its mean.
    pub fn single_gradient_statistics(self) -> bool {
        matches!(self, BatchLrScaling::Sum | BatchLrScaling::AdaScale)
    }
}

/// AdaScale's gain for `n` gradients averaged at noise scale `phi`: (1 + φ)/(1 + φ/n), between 1 (φ = 0: the
/// gradients agree, averaging them buys nothing) and n (φ → ∞: pure noise, the mean is worth n steps). A noise
/// scale that is not a finite number at or above 0 gives 1.
pub fn adascale_gain(phi: f64, n: f64) -> f64 {
    let n = n.max(1.0);
    if !(phi.is_finite() && phi >= 0.0) {
        return 1.0;
    }
    (1.0 + phi) / (1.0 + phi / n)
}

/// One update's learning rate and how far it advances the learning-rate schedule (in single gradients).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchStep {
    /// The rate of this update.
    pub lr: f64,
    /// What the schedule's position moves by: the batch's gradients, or AdaScale's gain.
    pub advance: f64,
}

/// How far back the optimizer's running means (RMSProp's mean square, Adam's moments) remember, when an update
/// averages several gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MomentHorizon {
    /// They decay once per gradient an update averages (α^n for n of them): a horizon of about 1/(1 − α)
    /// gradients whatever the batch, so about 100/n updates at α = 0.99.
    #[default]
    Gradients,
    /// They decay once per update (α whatever n): a horizon of about 1/(1 − α) updates, n times the gradients,
    /// so that a large batch's statistics still average many updates.
    Updates,
}

impl MomentHorizon {
    /// Whether this is the default, per gradient.
    fn is_gradients(&self) -> bool {
        *self == MomentHorizon::Gradients
    }
}

/// Who is credited with a capture in the trained transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Credit {
    /// The paper's rule: every trained sensor gets the team reward, all captures.
    Team,
    /// Each sensor gets the captures its own view made (beyond the paper).
    Sensor,
    /// Each sensor gets its difference reward (`Episode::difference_rewards`): the captures the team would not
    /// have made in the step without its view, so a capture another view makes as well counts for no one and a
    /// sensor gains nothing from following an object another holds (Wolpert & Tumer's difference utility, the
    /// counterfactual of COMA computed by the simulator instead of a learned critic; beyond the paper).
    Difference,
}

/// What the policy gradient subtracts from each trained transition's n-step return `R`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Baseline {
    /// The value head's estimate of the state, `V(s)` (A3C's, the paper's).
    #[default]
    Value,
    /// COMA's counterfactual baseline (Foerster et al. 2018), with the critic's `Q` taken one step through the
    /// simulator: `Σ_a' π(a'|s) · (r(a') + γ·V(s'(a')))` over the sensor's 5 actions, each step re-run with the
    /// other sensors' actions kept, its reward credited as the transitions' are and its next state valued by the
    /// value head (which sees every sensor and every present object: a critic of the joint state). So a sensor
    /// is credited only with what its own action changed, now and in the value of the state it leaves, against
    /// what its other actions would have made (beyond the paper).
    Counterfactual,
}

impl Baseline {
    /// Whether this is the default, the value estimate.
    fn is_value(&self) -> bool {
        *self == Baseline::Value
    }
}

/// A hand-made rule whose action the learned policy's logits are tilted towards, in training and wherever the
/// policy acts (residual policy learning over a rule, beyond the paper): `π(a|s) ∝ exp(f(s)_a + w·[a = rule(s)])`,
/// `w` being `prior_weight`. The network learns where to leave the rule; with its own logits level, the
/// deterministic policy is the rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Prior {
    /// No tilt: the network's own distribution (the paper's).
    #[default]
    None,
    /// The greedy rule's action (`policy::Greedy`).
    Greedy,
    /// The planner's action (`planner::Planner`: the present objects' tracks predicted, sensors assigned to them).
    Planner,
}

impl Prior {
    /// Whether this is the default, no prior.
    pub fn is_none(&self) -> bool {
        *self == Prior::None
    }
}

/// Whose actions the imitation phase (`imitation_updates`) trains the policy towards, in the states the policy
/// visits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The greedy rule: what a camera that sees only the present would do.
    #[default]
    Greedy,
    /// The planner that sees the future (`oracle::Oracle`), a privileged teacher: it runs in the actors at
    /// training time only, reading each training episode's future once when it starts imitating on it.
    Oracle,
    /// The planner that sees only the present (`planner::Planner`): the oracle's assignment over tracks predicted
    /// from the boxes a camera sees, a policy the cameras could run themselves.
    Planner,
    /// Both (`oracle::MixedTeacher`): the oracle's action for a sensor the oracle sends to an object still to
    /// enter, the present-only planner's for every other sensor; privileged, training time only.
    Mixed,
}

/// How the Kickstarting cross-entropy is weighted across a rollout's transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KickstartWeighting {
    /// Every transition the same: `policy gradient + w · cross-entropy` (Kickstarting).
    #[default]
    Uniform,
    /// ADVISOR-style (Weihs et al. 2021), per state by how well the policy can follow the teacher there: with
    /// `p` the policy's probability of the teacher's action (held constant in the gradient), a transition's
    /// terms are `(1 − p) · policy gradient + w · p · cross-entropy`, so the policy imitates where it can tell
    /// what the teacher does and learns from reward where the teacher acts on what it cannot see. ADVISOR
    /// measures `p` with an auxiliary head trained by imitation alone; this uses the policy's own head.
    Agreement,
}

/// What a rollout's policy loss is, by the gradients the learner had used when it made the rollout's weights
/// ([`TrainingConfig::loss_phase`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LossPhase {
    /// The cross-entropy to the teacher's actions alone (behaviour cloning on the policy's own states).
    Imitation,
    /// The policy gradient plus the cross-entropy to the teacher's actions with this weight (Kickstarting,
    /// Schmitt et al. 2018).
    Kickstart(f64),
    /// The policy gradient alone.
    Reinforcement,
}

/// The A3C settings: rollouts, losses and the optimizer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// Learning rate at the start.
    pub lr: f64,
    /// Learning rate reached after `lr_anneal_updates` gradients, linearly, and kept after; equal to `lr` for no
    /// annealing.
    /// By default a tenth of `lr`: a constant rate diverged late in a long run where the annealed one did not
    /// (BENCHMARKS.md has the runs).
    pub lr_final: f64,
    /// Experience over which the learning rate anneals, in pushes of this config's size (`envs_per_actor ×
    /// t_max` agent steps; a push of fewer environments counts its share, whatever the batches it was applied
    /// in); 0 for none. Every schedule counts experience so, not optimizer steps, so that it means the same
    /// whatever the batch size and the actors' `--envs`.
    pub lr_anneal_updates: u64,
    /// How the rate of one update grows with the gradients it averages.
    pub batch_lr_scaling: BatchLrScaling,
    /// Experience (in pushes of this config's size) over which that growth is reached, linearly from no growth
    /// (a warm-up after Goyal et al.); 0 for none.
    pub batch_lr_warmup: u64,
    /// The most gradients one update's step is scaled for: a batch of more averages them all (a less noisy
    /// mean) but steps as a batch of this many, in its rate factor and in how far the optimizer's running means
    /// decay. `None` (the default): derived from the optimizer's decay ([`TrainingConfig::step_batch_cap`]), so
    /// that no update replaces more than [`MAX_MEMORY_REPLACED`] of the squared statistics. Written only where
    /// it is set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_step_batch: Option<u64>,
    /// Entropy regularisation weight β (while imitating, and where the schedule starts).
    pub entropy_beta: f64,
    /// The entropy weight reached `entropy_anneal_updates` pushes' experience after imitation ends, linearly from
    /// `entropy_beta`, and kept after: an entropy schedule after the warm start. `None` (the default) keeps
    /// `entropy_beta` all run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entropy_beta_final: Option<f64>,
    /// Experience (in pushes of this config's size) after `imitation_updates` over which β anneals to
    /// `entropy_beta_final`; 0 for a step to it.
    pub entropy_anneal_updates: u64,
    /// Standardise each rollout's advantages (subtract their mean, divide by their standard deviation) before
    /// the policy gradient, so its scale no longer follows the returns' (beyond the paper; off by default).
    pub normalise_advantages: bool,
    /// Reward discount γ; 0.95 by default (with sensor credit), the paper tuned it per run.
    pub gamma: f64,
    /// Agent steps per rollout.
    pub t_max: u32,
    /// Weight of the value loss c_v.
    pub value_coef: f64,
    /// Global-norm clip applied to each gradient before it is applied; 0 for none.
    pub max_grad_norm: f64,
    /// The optimizer the learner applies gradients with; its state is checkpointed with the weights.
    pub optimizer: OptimizerKind,
    /// How far back the optimizer's running means remember when an update averages several gradients: per
    /// gradient (the default) or per update. Written only where it is not the default, so that the training
    /// settings a learner sends stay readable by actors of earlier builds.
    #[serde(skip_serializing_if = "MomentHorizon::is_gradients")]
    pub moment_horizon: MomentHorizon,
    /// RMSProp decay α.
    pub rmsprop_alpha: f64,
    /// RMSProp ε, inside the square root. Small: the loss is a mean over transitions, so gradient entries are
    /// small, and an ε of 0.1 (a common A3C value for summed losses) turns RMSProp into plain SGD with a tiny
    /// step (BENCHMARKS.md).
    pub rmsprop_eps: f64,
    /// Adam β₁.
    pub adam_beta1: f64,
    /// Adam β₂.
    pub adam_beta2: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// Train on the transitions of every sensor instead of the paper's one main agent per environment.
    pub train_all_sensors: bool,
    /// Reward credit of the trained transitions. The default is `sensor` (beyond the paper), which learns far
    /// faster than the paper's `team` rule (BENCHMARKS.md).
    pub credit: Credit,
    /// What the policy gradient subtracts from the returns: the value estimate, or COMA's counterfactual over
    /// the sensor's actions. Written only where it is not the default, so that the training settings a learner
    /// sends stay readable by actors of earlier builds.
    #[serde(skip_serializing_if = "Baseline::is_value")]
    pub baseline: Baseline,
    /// The rule the policy's logits are tilted towards ([`Prior`]); none by default. Part of the trained policy:
    /// evaluation reads it from the run dir's `config.toml`. Written only where it is not the default, as
    /// `baseline` is.
    #[serde(skip_serializing_if = "Prior::is_none")]
    pub prior: Prior,
    /// The tilt `w` added to the prior rule's action's logit; 2 by default (with level logits the rule's action is
    /// drawn with probability e²/(e² + 4) ≈ 0.65; at 3 the network did not move in 35,000 gradients,
    /// BENCHMARKS.md). Written only where it is not the default.
    #[serde(skip_serializing_if = "is_default_prior_weight")]
    pub prior_weight: f64,
    /// Environments simulated by each actor (an actor's `--envs` may differ); with `t_max`, the size of the
    /// push every schedule counts experience in.
    pub envs_per_actor: u32,
    /// Dropout probability on f's output in the loss's forward pass; acting never drops. The model's
    /// [`crate::model::DROPOUT`] by default; 0 makes the policy that is differentiated the one that acted.
    pub loss_dropout: f64,
    /// Experience at the start of a run, in pushes of this config's size (while the learner has used less;
    /// counted like `lr_anneal_updates`), whose rollouts imitate the greedy rule
    /// instead of following the policy gradient: the policy acts, and its trained transitions are scored by the
    /// cross-entropy to the greedy rule's action in the same state (DAgger-style behaviour cloning) with the
    /// value loss as usual; 0 for none. 2,000 by default (beyond the paper): the same policy gradient after it
    /// learns several times faster and was not worse at 30 minutes (BENCHMARKS.md).
    pub imitation_updates: u64,
    /// The teacher of the imitation phase; the greedy rule by default.
    pub imitation_teacher: Teacher,
    /// Weight of the cross-entropy to the teacher added to the policy gradient when imitation ends (Kickstarting),
    /// annealed linearly to 0 over `kickstart_updates`; 0 for none (imitation, then the policy gradient
    /// alone). 1 by default (beyond the paper): the policy reaches the teacher's level several times sooner and
    /// ends where imitation alone does (BENCHMARKS.md, "Kickstarting").
    pub kickstart_weight: f64,
    /// Experience (in pushes of this config's size) after `imitation_updates` over which `kickstart_weight`
    /// anneals to 0; 20,000 by default. With
    /// `imitation_updates = 0` kickstarting starts at the first gradient (set `kickstart_weight = 0` for the
    /// policy gradient alone).
    pub kickstart_updates: u64,
    /// How the Kickstarting cross-entropy is weighted across transitions.
    pub kickstart_weighting: KickstartWeighting,
}

/// `prior_weight`'s default.
pub const DEFAULT_PRIOR_WEIGHT: f64 = 2.0;

/// The largest share of the optimizer's squared statistics (RMSProp's, Adam's second moment) that one update may
/// replace when `max_step_batch` is not set: the step batch B* is the largest with decay^B* ≥ 1 − this, 16
/// gradients at RMSProp's α = 0.99.
///
/// Why: the √B rule with the statistics decayed B times stands for B single-gradient steps only while B(1 − α)
/// is small (the square-root scaling of adaptive optimizers, Malladi et al. 2022, holds while κ(1 − β₂) ≪ 1).
/// Past it the statistics become the last mean's own square, and the update degenerates into a sign step of
/// lr·√B in every parameter whatever its gradient says: 256 emulated machines (B ≈ 116, decay 0.31 an update)
/// left a policy below random. The largest batch measured to learn well scaled by the rule, 16 at 32 machines
/// (decay 0.85), sets the share (BENCHMARKS.md, "Past 32 machines").
pub const MAX_MEMORY_REPLACED: f64 = 0.15;

fn is_default_prior_weight(weight: &f64) -> bool {
    *weight == DEFAULT_PRIOR_WEIGHT
}

/// The most environments one actor may simulate (`envs_per_actor`, `actor --envs`); the learner refuses rollout
/// statistics beyond what so many can produce.
pub const MAX_ENVS_PER_ACTOR: u32 = 1024;

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            lr: 7e-4,
            lr_final: 7e-5,
            lr_anneal_updates: 30_000,
            batch_lr_scaling: BatchLrScaling::Sqrt,
            batch_lr_warmup: 1_000,
            max_step_batch: None,
            entropy_beta: 0.01,
            entropy_beta_final: None,
            entropy_anneal_updates: 20_000,
            normalise_advantages: false,
            gamma: 0.95,
            t_max: 20,
            value_coef: 0.5,
            max_grad_norm: 40.0,
            optimizer: OptimizerKind::Rmsprop,
            moment_horizon: MomentHorizon::Gradients,
            rmsprop_alpha: 0.99,
            rmsprop_eps: 1e-5,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            train_all_sensors: false,
            credit: Credit::Sensor,
            baseline: Baseline::Value,
            prior: Prior::None,
            prior_weight: DEFAULT_PRIOR_WEIGHT,
            envs_per_actor: 8,
            loss_dropout: crate::model::DROPOUT,
            imitation_updates: 2_000,
            imitation_teacher: Teacher::Greedy,
            kickstart_weight: 1.0,
            kickstart_updates: 20_000,
            kickstart_weighting: KickstartWeighting::Uniform,
        }
    }
}

impl TrainingConfig {
    /// Parses the `[training]` table's keys from a TOML string (as the learner sends them to actors) and
    /// validates them.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        load(text, None, Self::validate)
    }

    /// Checks every value; the error names the first field at fault, as `training.FIELD`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |field: &str, value: f64, expected| ConfigError::OutOfRange {
            field: format!("training.{field}"),
            value: value.to_string(),
            expected,
        };
        let positive = [("lr", self.lr), ("rmsprop_eps", self.rmsprop_eps), ("adam_eps", self.adam_eps)];
        for (field, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(err(field, value, "a finite value above 0"));
            }
        }
        let non_negative = [
            ("lr_final", self.lr_final),
            ("entropy_beta", self.entropy_beta),
            ("value_coef", self.value_coef),
            ("max_grad_norm", self.max_grad_norm),
            ("kickstart_weight", self.kickstart_weight),
            ("prior_weight", self.prior_weight),
        ];
        for (field, value) in non_negative {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(err(field, value, "a finite value of at least 0"));
            }
        }
        if let Some(value) = self.entropy_beta_final
            && !(value >= 0.0 && value.is_finite())
        {
            return Err(err("entropy_beta_final", value, "a finite value of at least 0"));
        }
        let unit = [
            ("gamma", self.gamma),
            ("rmsprop_alpha", self.rmsprop_alpha),
            ("adam_beta1", self.adam_beta1),
            ("adam_beta2", self.adam_beta2),
        ];
        for (field, value) in unit {
            // γ may be 1 (no discount); the decay rates must stay below 1.
            let allowed = (0.0..1.0).contains(&value) || (field == "gamma" && value == 1.0);
            if !allowed {
                return Err(err(field, value, "between 0 and 1"));
            }
        }
        if !(0.0..1.0).contains(&self.loss_dropout) {
            return Err(err("loss_dropout", self.loss_dropout, "at least 0 and below 1"));
        }
        if self.t_max == 0 {
            return Err(err("t_max", 0.0, "at least 1"));
        }
        if self.max_step_batch == Some(0) {
            return Err(err("max_step_batch", 0.0, "at least 1 (leave it out for the optimizer's own)"));
        }
        if !(1..=MAX_ENVS_PER_ACTOR).contains(&self.envs_per_actor) {
            return Err(err("envs_per_actor", f64::from(self.envs_per_actor), "between 1 and 1024"));
        }
        Ok(())
    }

    /// Agent steps of one push of this config's size (`envs_per_actor × t_max`): the unit in which every
    /// schedule counts experience.
    pub fn push_agent_steps(&self) -> u64 {
        u64::from(self.envs_per_actor) * u64::from(self.t_max)
    }

    /// The experience of pushes that ran `agent_steps` agent steps, in pushes of this config's size: what they
    /// advance the schedules by. A push of the configured size is 1, a push of a quarter the environments ¼.
    pub fn experience(&self, agent_steps: u64) -> f64 {
        agent_steps as f64 / self.push_agent_steps().max(1) as f64
    }

    /// The policy loss of a rollout from weights made at schedule position `position` (the experience the learner
    /// had used, in pushes of the configured size): imitation below `imitation_updates`, then the policy gradient
    /// with the annealed Kickstarting weight while it is above 0.
    pub fn loss_phase(&self, position: f64) -> LossPhase {
        let imitation = self.imitation_updates as f64;
        if position < imitation {
            return LossPhase::Imitation;
        }
        let after = position - imitation;
        if self.kickstart_weight > 0.0 && after < self.kickstart_updates as f64 {
            let left = 1.0 - after / self.kickstart_updates as f64;
            return LossPhase::Kickstart(self.kickstart_weight * left);
        }
        LossPhase::Reinforcement
    }

    /// The entropy weight β of a rollout from weights made at schedule position `position`: `entropy_beta` while
    /// imitating, then annealed linearly to `entropy_beta_final` over `entropy_anneal_updates` where one is set.
    pub fn entropy_beta_at(&self, position: f64) -> f64 {
        let Some(last) = self.entropy_beta_final else { return self.entropy_beta };
        let imitation = self.imitation_updates as f64;
        if position < imitation {
            return self.entropy_beta;
        }
        if self.entropy_anneal_updates == 0 {
            return last;
        }
        let progress = ((position - imitation) / self.entropy_anneal_updates as f64).min(1.0);
        self.entropy_beta + (last - self.entropy_beta) * progress
    }

    /// The most gradients one update's step is scaled for: `max_step_batch` where set, else the largest B with
    /// decay^B ≥ 1 − [`MAX_MEMORY_REPLACED`], the decay being RMSProp's α or Adam's β₂ (at least 1).
    pub fn step_batch_cap(&self) -> u64 {
        if let Some(cap) = self.max_step_batch {
            return cap.max(1);
        }
        let decay = match self.optimizer {
            OptimizerKind::Rmsprop => self.rmsprop_alpha,
            OptimizerKind::Adam => self.adam_beta2,
        };
        if !(decay > 0.0 && decay < 1.0) {
            return 1;
        }
        // A hair of slack so that a decay whose power lands on the bound (in exact arithmetic) counts it.
        let cap = ((1.0 - MAX_MEMORY_REPLACED).ln() / decay.ln() + 1e-9).floor();
        (cap as u64).max(1)
    }

    /// The gradients an update of `batch` is stepped as: `batch`, at most [`TrainingConfig::step_batch_cap`].
    pub fn step_batch(&self, batch: u64) -> u64 {
        batch.clamp(1, self.step_batch_cap())
    }

    /// The learning rate of an update that averages `batch` pushes of the configured size at schedule position
    /// `position`: the annealed rate times the batch's factor, reached over the warm-up. Every rule but AdaScale
    /// (which needs the noise scale: [`TrainingConfig::batch_step`]).
    pub fn lr_for_batch(&self, position: f64, batch: usize) -> f64 {
        self.batch_step(position, batch, batch as f64, None).lr
    }

    /// The step of an update that averages `batch` gradients holding `experience` (in pushes of the configured
    /// size, [`TrainingConfig::experience`]), with the schedule at `schedule` and the measured noise scale
    /// `noise_scale`. AdaScale: the rate at the schedule's position times its gain, advancing the schedule by the
    /// gain times the batch's mean experience a gradient. The others: the rate at the position times the batch's
    /// factor, reached over the warm-up, advancing the schedule by the batch's experience.
    pub fn batch_step(&self, schedule: f64, batch: usize, experience: f64, noise_scale: Option<f64>) -> BatchStep {
        let stepped = usize::try_from(self.step_batch(batch as u64)).unwrap_or(usize::MAX);
        let full = self.batch_lr_scaling.factor(stepped, noise_scale);
        if self.batch_lr_scaling == BatchLrScaling::AdaScale {
            return BatchStep { lr: self.lr_at(schedule) * full, advance: full * experience / batch.max(1) as f64 };
        }
        let reached = if self.batch_lr_warmup == 0 { 1.0 } else { (schedule / self.batch_lr_warmup as f64).min(1.0) };
        BatchStep { lr: self.lr_at(schedule) * (1.0 + (full - 1.0) * reached), advance: experience }
    }

    /// The learning rate for one gradient with the schedule at `schedule` (the anneal alone).
    pub fn lr_at(&self, schedule: f64) -> f64 {
        if self.lr_anneal_updates == 0 {
            return self.lr;
        }
        let progress = (schedule / self.lr_anneal_updates as f64).clamp(0.0, 1.0);
        self.lr + (self.lr_final - self.lr) * progress
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_batch_of_zero_is_refused_naming_it_and_one_set_is_read_and_written() {
        let error = TrainingConfig::from_toml_str("max_step_batch = 0").unwrap_err().to_string();
        assert!(error.contains("training.max_step_batch") && error.contains("at least 1"), "{error}");
        let set = TrainingConfig::from_toml_str("max_step_batch = 40").unwrap();
        assert_eq!((set.max_step_batch, set.step_batch(100), set.step_batch(0)), (Some(40), 40, 1));
        let text = toml::to_string(&TrainingConfig::default()).unwrap();
        assert!(!text.contains("max_step_batch"), "not written where not set: actors of earlier builds read it");
    }

    #[test]
    fn lr_anneals_linearly() {
        let config = TrainingConfig { lr: 1.0, lr_final: 0.0, lr_anneal_updates: 10, ..TrainingConfig::default() };
        assert_eq!(config.lr_at(0.0), 1.0);
        assert!((config.lr_at(5.0) - 0.5).abs() < 1e-12);
        assert_eq!(config.lr_at(20.0), 0.0);
    }

    #[test]
    fn adascale_gain_runs_from_one_for_agreeing_gradients_to_n_for_pure_noise() {
        assert_eq!(adascale_gain(0.0, 16.0), 1.0, "no noise: averaging buys nothing");
        assert!((adascale_gain(3.0, 16.0) - 4.0 / (1.0 + 3.0 / 16.0)).abs() < 1e-12);
        assert!((adascale_gain(1e9, 16.0) - 16.0).abs() < 1e-6, "pure noise: the mean is worth n steps");
        assert_eq!(adascale_gain(7.0, 1.0), 1.0, "one gradient is one gradient");
        assert!((adascale_gain(4.0, 4.0) - 2.5).abs() < 1e-12, "n = φ: (1 + n)/2");
        for bad in [f64::NAN, f64::INFINITY, -1.0] {
            assert_eq!(adascale_gain(bad, 16.0), 1.0, "{bad}");
        }
        let scaling = BatchLrScaling::AdaScale;
        assert_eq!(scaling.factor(16, None), 1.0, "no gain before the noise scale is measured");
        assert!(scaling.single_gradient_statistics(), "normalised by single gradients' scale, as `sum`");
    }

    #[test]
    fn adascale_advances_the_schedule_by_its_gain_and_the_others_by_the_batch() {
        let config = TrainingConfig {
            lr: 1.0,
            lr_final: 0.0,
            lr_anneal_updates: 1_000,
            batch_lr_scaling: BatchLrScaling::AdaScale,
            batch_lr_warmup: 500,
            ..TrainingConfig::default()
        };
        // 100 updates of 8 at φ = 8: a gain of 9 / 2 = 4.5 each, so the schedule is at 450 single gradients after
        // 800 were used, and each rate is the single-gradient rate there times the gain (no warm-up).
        let mut schedule = 0.0;
        for _ in 0..100 {
            let step = config.batch_step(schedule, 8, 8.0, Some(8.0));
            assert!((step.advance - 4.5).abs() < 1e-12);
            assert!((step.lr - config.lr_at(schedule) * 4.5).abs() < 1e-12, "{step:?} at {schedule}");
            schedule += step.advance;
        }
        assert!((schedule - 450.0).abs() < 1e-9);
        assert!((config.lr_at(schedule) - 0.55).abs() < 1e-9, "annealed as 450 single gradients, not 800");
        // Pushes of half the configured size: the gain's advance is in their experience.
        assert!((config.batch_step(0.0, 8, 4.0, Some(8.0)).advance - 2.25).abs() < 1e-12);
        // Every other rule: the schedule follows the experience used, the rate the warm-up.
        let sqrt = TrainingConfig { batch_lr_scaling: BatchLrScaling::Sqrt, ..config };
        let step = sqrt.batch_step(800.0, 16, 16.0, Some(8.0));
        assert_eq!(step.advance, 16.0);
        assert!((step.lr - sqrt.lr_at(800.0) * 4.0).abs() < 1e-12);
        assert_eq!(sqrt.batch_step(800.0, 16, 4.0, None).advance, 4.0, "16 pushes of a quarter the size");
        assert_eq!(sqrt.lr_for_batch(250.0, 16), sqrt.lr_at(250.0) * 2.5, "half way through the warm-up");
    }

    #[test]
    fn the_batch_rate_grows_with_the_batch_over_the_warm_up() {
        let config = TrainingConfig {
            lr: 1.0,
            lr_final: 1.0,
            batch_lr_scaling: BatchLrScaling::Sqrt,
            batch_lr_warmup: 100,
            ..TrainingConfig::default()
        };
        assert_eq!(config.lr_for_batch(0.0, 16), 1.0, "no growth at the start of the warm-up");
        assert!((config.lr_for_batch(50.0, 16) - 2.5).abs() < 1e-12, "half way: 1 + (4 - 1) / 2");
        assert_eq!(config.lr_for_batch(500.0, 16), 4.0);
        assert_eq!(config.lr_for_batch(500.0, 1), 1.0, "one gradient is one gradient");
        let linear = TrainingConfig { batch_lr_scaling: BatchLrScaling::Linear, batch_lr_warmup: 0, ..config.clone() };
        assert_eq!(linear.lr_for_batch(0.0, 16), 16.0);
        let none = TrainingConfig { batch_lr_scaling: BatchLrScaling::None, ..config };
        assert_eq!(none.lr_for_batch(500.0, 16), 1.0);
        let sum = TrainingConfig { batch_lr_scaling: BatchLrScaling::Sum, batch_lr_warmup: 0, ..Default::default() };
        assert_eq!(sum.lr_for_batch(0.0, 16), 16.0 * sum.lr, "as 16 steps at once");
        assert!(sum.batch_lr_scaling.single_gradient_statistics());
        assert!(!TrainingConfig::default().batch_lr_scaling.single_gradient_statistics(), "the default: sqrt");
    }

    #[test]
    fn the_entropy_weight_anneals_after_imitation_only_when_asked() {
        let constant = TrainingConfig { entropy_beta: 0.01, imitation_updates: 100, ..TrainingConfig::default() };
        assert_eq!(constant.entropy_beta_at(0.0), 0.01);
        assert_eq!(constant.entropy_beta_at(f64::MAX), 0.01, "no final weight: no schedule");
        let annealed =
            TrainingConfig { entropy_beta_final: Some(0.0), entropy_anneal_updates: 1_000, ..constant.clone() };
        assert_eq!(annealed.entropy_beta_at(99.0), 0.01, "imitation keeps β");
        assert_eq!(annealed.entropy_beta_at(100.0), 0.01);
        assert!((annealed.entropy_beta_at(600.0) - 0.005).abs() < 1e-15, "half way");
        assert_eq!(annealed.entropy_beta_at(1_100.0), 0.0);
        assert_eq!(annealed.entropy_beta_at(f64::MAX), 0.0);
        let step = TrainingConfig { entropy_anneal_updates: 0, ..annealed };
        assert_eq!(step.entropy_beta_at(100.0), 0.0);
        let text = toml::to_string(&constant).expect("serialises");
        assert!(!text.contains("entropy_beta_final"), "None is left out of the TOML: {text}");
        let round = TrainingConfig::from_toml_str(&toml::to_string(&step).expect("serialises")).expect("parses");
        assert_eq!(round, step);
        let message = TrainingConfig::from_toml_str("entropy_beta_final = -1.0\n").unwrap_err().to_string();
        assert!(message.contains("training.entropy_beta_final: -1"), "{message}");
    }

    #[test]
    fn the_moment_horizon_is_written_only_where_it_is_not_the_default() {
        let table = |config: &TrainingConfig| toml::to_string(config).unwrap();
        assert!(!table(&TrainingConfig::default()).contains("moment_horizon"), "actors of earlier builds read it");
        let updates = TrainingConfig { moment_horizon: MomentHorizon::Updates, ..TrainingConfig::default() };
        let text = table(&updates);
        assert!(text.contains("moment_horizon = \"updates\""), "{text}");
        assert_eq!(TrainingConfig::from_toml_str(&text).unwrap(), updates);
    }

    #[test]
    fn errors_name_the_training_field() {
        let message = TrainingConfig::from_toml_str("gamma = 1.5\n").unwrap_err().to_string();
        assert!(message.contains("training.gamma: 1.5"), "{message}");
        let message = TrainingConfig::from_toml_str("colour = 1\n").unwrap_err().to_string();
        assert!(message.contains("colour"), "{message}");
        let message = TrainingConfig::from_toml_str("prior_weight = -1.0\n").unwrap_err().to_string();
        assert!(message.contains("training.prior_weight: -1"), "{message}");
        let message = TrainingConfig::from_toml_str("prior = \"wizard\"\n").unwrap_err().to_string();
        assert!(message.contains("prior") && message.contains("planner"), "{message}");
    }

    #[test]
    fn the_prior_is_written_only_where_it_is_not_the_default() {
        let table = |config: &TrainingConfig| toml::to_string(config).unwrap();
        let defaults = table(&TrainingConfig::default());
        assert!(!defaults.contains("prior"), "actors of earlier builds read it: {defaults}");
        let planner = TrainingConfig { prior: Prior::Planner, ..TrainingConfig::default() };
        let text = table(&planner);
        assert!(text.contains("prior = \"planner\"") && !text.contains("prior_weight"), "{text}");
        assert_eq!(TrainingConfig::from_toml_str(&text).unwrap(), planner);
    }
}

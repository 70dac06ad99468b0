//! The learner options `serve`, `train` and `sweep` share: the run config and its command-line overrides,
//! staleness, checkpoints, codec, seed, the push limits, TensorBoard and the evaluations while training.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use vsn_common::ScenarioConfig;
use vsn_common::config::{
    Baseline, BatchLrScaling, Credit, KickstartWeighting, MomentHorizon, OptimizerKind, Prior, RunConfig, Teacher,
    TrainingConfig,
};
use vsn_runtime::cli::{CodecOption, MetricsOption};

use crate::server::{AggregationRule, LiveEval, PushLimits, ServeOptions};

/// The optimizer, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OptimizerArg {
    /// A3C's RMSProp with shared statistics.
    Rmsprop,
    /// Adam.
    Adam,
}

impl From<OptimizerArg> for OptimizerKind {
    fn from(value: OptimizerArg) -> Self {
        match value {
            OptimizerArg::Rmsprop => OptimizerKind::Rmsprop,
            OptimizerArg::Adam => OptimizerKind::Adam,
        }
    }
}

/// How far back the optimizer's running means remember, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MomentHorizonArg {
    /// They decay once per gradient an update averages.
    Gradients,
    /// They decay once per update, whatever its batch.
    Updates,
}

impl From<MomentHorizonArg> for MomentHorizon {
    fn from(value: MomentHorizonArg) -> Self {
        match value {
            MomentHorizonArg::Gradients => MomentHorizon::Gradients,
            MomentHorizonArg::Updates => MomentHorizon::Updates,
        }
    }
}

/// Command-line overrides of the run config's A3C settings.
#[derive(Debug, Clone, Default, Args)]
pub struct TrainingOverrides {
    /// Learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Learning rate at the end of annealing.
    #[arg(long)]
    pub lr_final: Option<f64>,
    /// Experience, in pushes of envs_per_actor × t_max agent steps (every schedule counts so: a push of fewer
    /// environments counts its share), over which the learning rate anneals linearly to --lr-final.
    #[arg(long)]
    pub lr_anneal_updates: Option<u64>,
    /// How an update's step grows with the pushes it averages: sum (as n steps at once), sqrt (√n), linear (n)
    /// or none.
    #[arg(long, value_enum)]
    pub batch_lr_scaling: Option<BatchLrScalingArg>,
    /// Experience (in pushes of the configured size) over which that growth is reached, linearly (0: at once).
    #[arg(long)]
    pub batch_lr_warmup: Option<u64>,
    /// Entropy regularisation β.
    #[arg(long)]
    pub entropy_beta: Option<f64>,
    /// The entropy weight reached `--entropy-anneal-updates` pushes' experience after imitation, linearly from β
    /// (none: β all run).
    #[arg(long)]
    pub entropy_beta_final: Option<f64>,
    /// Experience (in pushes of the configured size) after imitation over which β anneals to
    /// `--entropy-beta-final`.
    #[arg(long)]
    pub entropy_anneal_updates: Option<u64>,
    /// Standardise each rollout's advantages before the policy gradient.
    #[arg(long)]
    pub normalise_advantages: Option<bool>,
    /// Discount γ.
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Agent steps per rollout.
    #[arg(long)]
    pub t_max: Option<u32>,
    /// Value loss weight c_v.
    #[arg(long)]
    pub value_coef: Option<f64>,
    /// Global-norm gradient clip (0 for none).
    #[arg(long)]
    pub max_grad_norm: Option<f64>,
    /// The optimizer: rmsprop (A3C's shared RMSProp) or adam.
    #[arg(long, value_enum)]
    pub optimizer: Option<OptimizerArg>,
    /// How far back the optimizer's running means remember when an update averages n gradients: gradients (they
    /// decay α^n, a horizon of about 1/(1 − α) gradients) or updates (they decay α, 1/(1 − α) updates).
    #[arg(long, value_enum)]
    pub moment_horizon: Option<MomentHorizonArg>,
    /// Environments per actor.
    #[arg(long)]
    pub envs_per_actor: Option<u32>,
    /// Train on every sensor's transitions (beyond the paper's one main agent per environment).
    #[arg(long)]
    pub train_all_sensors: Option<bool>,
    /// Reward credit: team (the paper's), sensor (each sensor its own captures) or difference (the captures the
    /// team would not have made without the sensor's view).
    #[arg(long, value_enum)]
    pub credit: Option<CreditArg>,
    /// What the policy gradient subtracts from the returns: value (the value estimate, A3C's) or counterfactual
    /// (COMA's: the policy's mean over the sensor's 5 actions of the step's reward and the next state's value,
    /// each action's step re-run with the other sensors' actions kept).
    #[arg(long, value_enum)]
    pub baseline: Option<BaselineArg>,
    /// A hand-made rule the policy's logits are tilted towards, in training and wherever the trained policy acts
    /// (residual policy learning over the rule): none (the paper's), greedy or planner. Recorded in the run dir's
    /// config.toml, where eval, replay, render and explain read it.
    #[arg(long, value_enum)]
    pub prior: Option<PriorArg>,
    /// The tilt added to the prior rule's action's logit (2: with level logits the rule's action is drawn 65% of
    /// the time).
    #[arg(long)]
    pub prior_weight: Option<f64>,
    /// Dropout on f's output in the loss (acting never drops; 0: the trained policy is the acting one).
    #[arg(long)]
    pub loss_dropout: Option<f64>,
    /// Experience at the start (in pushes of the configured size) whose rollouts imitate the teacher (behaviour
    /// cloning on the policy's own states).
    #[arg(long)]
    pub imitation_updates: Option<u64>,
    /// Whose actions imitation trains towards: greedy (the rule), oracle (the planner that sees the future, run
    /// in the actors at training time only) or planner (the planner that sees only the present).
    #[arg(long, value_enum)]
    pub imitation_teacher: Option<TeacherArg>,
    /// Weight of the cross-entropy to the teacher added to the policy gradient after imitation (Kickstarting),
    /// annealed to 0 over --kickstart-updates pushes' experience; 0 for none.
    #[arg(long)]
    pub kickstart_weight: Option<f64>,
    /// Experience (in pushes of the configured size) after imitation over which --kickstart-weight anneals to 0.
    #[arg(long)]
    pub kickstart_updates: Option<u64>,
    /// How the Kickstarting cross-entropy is weighted: uniform, or agreement (ADVISOR-style: per state by the
    /// policy's probability of the teacher's action, the policy gradient by the rest).
    #[arg(long, value_enum)]
    pub kickstart_weighting: Option<KickstartWeightingArg>,
}

/// The Kickstarting weighting, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KickstartWeightingArg {
    /// Every transition the same.
    Uniform,
    /// By the policy's agreement with the teacher (ADVISOR-style).
    Agreement,
}

impl From<KickstartWeightingArg> for KickstartWeighting {
    fn from(value: KickstartWeightingArg) -> Self {
        match value {
            KickstartWeightingArg::Uniform => KickstartWeighting::Uniform,
            KickstartWeightingArg::Agreement => KickstartWeighting::Agreement,
        }
    }
}

/// The imitation teacher, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TeacherArg {
    /// The greedy rule.
    Greedy,
    /// The planner that sees the future.
    Oracle,
    /// The planner that sees only the present.
    Planner,
    /// The oracle's action for a sensor bound to an arrival, the planner's for the others.
    Mixed,
}

impl From<TeacherArg> for Teacher {
    fn from(value: TeacherArg) -> Self {
        match value {
            TeacherArg::Greedy => Teacher::Greedy,
            TeacherArg::Oracle => Teacher::Oracle,
            TeacherArg::Planner => Teacher::Planner,
            TeacherArg::Mixed => Teacher::Mixed,
        }
    }
}

/// The batch learning-rate rule, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BatchLrScalingArg {
    /// As n steps at once: n times the rate, the statistics of single gradients.
    Sum,
    /// The rate times √n.
    Sqrt,
    /// The rate times n.
    Linear,
    /// The same rate whatever n.
    None,
    /// AdaScale: the rate times (1 + φ)/(1 + φ/n) from the measured noise scale φ, the schedule advanced by it.
    Adascale,
}

impl From<BatchLrScalingArg> for BatchLrScaling {
    fn from(value: BatchLrScalingArg) -> Self {
        match value {
            BatchLrScalingArg::Sum => BatchLrScaling::Sum,
            BatchLrScalingArg::Sqrt => BatchLrScaling::Sqrt,
            BatchLrScalingArg::Linear => BatchLrScaling::Linear,
            BatchLrScalingArg::None => BatchLrScaling::None,
            BatchLrScalingArg::Adascale => BatchLrScaling::AdaScale,
        }
    }
}

/// The reward credit, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CreditArg {
    /// All captures to every trained sensor.
    Team,
    /// Each sensor its own captures.
    Sensor,
    /// Each sensor the captures the team would not have made without its view.
    Difference,
}

impl From<CreditArg> for Credit {
    fn from(value: CreditArg) -> Self {
        match value {
            CreditArg::Team => Credit::Team,
            CreditArg::Sensor => Credit::Sensor,
            CreditArg::Difference => Credit::Difference,
        }
    }
}

/// The policy gradient's baseline, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BaselineArg {
    /// The value estimate V(s).
    Value,
    /// COMA's counterfactual over the sensor's actions, one step through the simulator.
    Counterfactual,
}

impl From<BaselineArg> for Baseline {
    fn from(value: BaselineArg) -> Self {
        match value {
            BaselineArg::Value => Baseline::Value,
            BaselineArg::Counterfactual => Baseline::Counterfactual,
        }
    }
}

/// The prior rule, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PriorArg {
    /// The network's own distribution.
    None,
    /// The greedy rule.
    Greedy,
    /// The planner that sees only the present.
    Planner,
}

impl From<PriorArg> for Prior {
    fn from(value: PriorArg) -> Self {
        match value {
            PriorArg::None => Prior::None,
            PriorArg::Greedy => Prior::Greedy,
            PriorArg::Planner => Prior::Planner,
        }
    }
}

impl TrainingOverrides {
    /// Applies the given overrides to `config`.
    pub fn apply(&self, config: &mut RunConfig) {
        let training = &mut config.training;
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(value) = self.$field { training.$field = value; })* };
        }
        set!(lr, lr_final, lr_anneal_updates, entropy_beta, gamma, t_max, value_coef, max_grad_norm);
        set!(envs_per_actor, train_all_sensors, loss_dropout, imitation_updates, batch_lr_warmup);
        set!(kickstart_weight, kickstart_updates, entropy_anneal_updates, normalise_advantages, prior_weight);
        if let Some(prior) = self.prior {
            training.prior = prior.into();
        }
        if let Some(last) = self.entropy_beta_final {
            training.entropy_beta_final = Some(last);
        }
        if let Some(scaling) = self.batch_lr_scaling {
            training.batch_lr_scaling = scaling.into();
        }
        if let Some(weighting) = self.kickstart_weighting {
            training.kickstart_weighting = weighting.into();
        }
        if let Some(teacher) = self.imitation_teacher {
            training.imitation_teacher = teacher.into();
        }
        if let Some(credit) = self.credit {
            training.credit = credit.into();
        }
        if let Some(baseline) = self.baseline {
            training.baseline = baseline.into();
        }
        if let Some(optimizer) = self.optimizer {
            training.optimizer = optimizer.into();
        }
        if let Some(horizon) = self.moment_horizon {
            training.moment_horizon = horizon.into();
        }
        if self.lr.is_some() && self.lr_final.is_none() {
            // A new starting rate keeps the default schedule's shape: the same final fraction of it.
            let defaults = TrainingConfig::default();
            training.lr_final = if training.lr_anneal_updates == 0 {
                training.lr
            } else {
                training.lr * defaults.lr_final / defaults.lr
            };
        }
    }
}

/// The learner options `serve`, `train` and `sweep` share: the run config, staleness, checkpoints, codec, seed.
#[derive(Debug, Clone, Args)]
pub struct LearnerArgs {
    /// Run config (TOML with [scenario] and [training]); otherwise the run dir's config.toml, else the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Scenario config (TOML) replacing the run config's scenario.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// The staleness, in versions, that updates aim at: each update averages ⌈2N / (this + 1)⌉ pushes for the N
    /// actors whose pushes keep arriving (one push at 2 actors); weight streams held open do not count.
    #[arg(long, default_value_t = AggregationRule::default().target_staleness)]
    pub target_staleness: u64,
    /// Pushes every update aims at, whatever the actors (a quorum: the deadline still applies what arrived);
    /// unset, the batch follows the actors that push (--target-staleness).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=4096))]
    pub batch_size: Option<u64>,
    /// Gradients up to this many versions old count fully in their update; older ones are weighted by this
    /// number over their staleness.
    #[arg(long, default_value_t = AggregationRule::default().staleness_tolerance)]
    pub staleness_tolerance: u64,
    /// Gradients older than this many versions are dropped (a bound that training rarely meets).
    #[arg(long, default_value_t = AggregationRule::default().max_staleness)]
    pub max_staleness: u64,
    /// Versions (optimizer steps) between checkpoints.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run dir.
    #[arg(long, default_value_t = 3)]
    pub keep_checkpoints: usize,
    /// Checkpoint writes that may fail in a row (each said and counted while training goes on) before the learner
    /// stops with an error, its newest checkpoint on disk (0: never stop for it).
    #[arg(long, default_value_t = 10)]
    pub max_checkpoint_failures: u32,
    /// Seconds the apply thread may take no push while pushes wait for it before health turns NOT_SERVING
    /// (SERVING again once it takes one).
    #[arg(long, default_value_t = 30.0, value_parser = seconds)]
    pub apply_stall_limit: f64,
    /// The codec actors must match.
    #[command(flatten)]
    pub codec: CodecOption,
    /// Start from fresh weights even when the run dir holds checkpoints.
    #[arg(long)]
    pub fresh: bool,
    /// Seed of the initial weights (and, in `train`, of the actors).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Pushes per second one actor id may make (0: no limit); more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = PushLimits::default().max_push_rate)]
    pub max_push_rate: f64,
    /// Gradients with a global norm above this, before clipping, are refused with OUT_OF_RANGE (0: no limit).
    /// Not the clip (training.max_grad_norm), which scales the gradients it lets through. Also
    /// `--max-gradient-norm`, its earlier name.
    #[arg(long, alias = "max-gradient-norm", default_value_t = PushLimits::default().refuse_norm_above)]
    pub refuse_norm_above: f64,
    /// Pushes per second from one client, whatever actor ids it names (0: no limit). A client is its
    /// certificate's subject under mutual TLS, else its address.
    #[arg(long, default_value_t = PushLimits::default().max_host_push_rate)]
    pub max_host_push_rate: f64,
    /// `GetWeights` replies with parameters per second to one client, with a burst of 15 seconds' worth (0: no
    /// limit); more are refused with RESOURCE_EXHAUSTED, and actors wait and ask again.
    #[arg(long, default_value_t = PushLimits::default().max_host_weights_rate)]
    pub max_host_weights_rate: f64,
    /// Reproducible: apply pushes round-robin over a fixed set of actor slots, each computed from the weights that
    /// order implies, so that the same seed, scenario, actor count and binary give bit-identical checkpoints.
    /// Slower than applying pushes as they come; per-actor rate limits and --max-staleness do not apply. The slots
    /// are `train`'s --actors, or `serve`'s.
    #[arg(long)]
    pub reproducible: bool,
    /// Writes no TensorBoard event files (by default each learner start writes one to RUN_DIR/tensorboard).
    #[arg(long)]
    pub no_tensorboard: bool,
    /// Minutes between evaluations of the current weights while training: rl-deterministic on
    /// --live-eval-episodes held-out seeds, at the lowest CPU priority, into metrics.jsonl and TensorBoard (0: none).
    #[arg(long, default_value_t = 2.0, value_parser = minutes)]
    pub eval_every: f64,
    /// Episodes of each evaluation while training, on the seeds from --live-eval-seed.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub live_eval_episodes: u64,
    /// First seed of the evaluations while training: a range of its own, so that choosing a checkpoint from the
    /// live curve says nothing about the final evaluation's seeds (`train` refuses ranges that overlap).
    #[arg(long, default_value_t = LIVE_EVAL_SEED)]
    pub live_eval_seed: u64,
    /// Minutes between TensorBoard images of an episode of the current policy, drawn as `learner render` draws
    /// it, at the lowest CPU priority (0: none).
    #[arg(long, default_value_t = 5.0, value_parser = minutes)]
    pub render_every: f64,
    /// The Prometheus endpoint.
    #[command(flatten)]
    pub metrics: MetricsOption,
    /// A3C settings.
    #[command(flatten)]
    pub training: TrainingOverrides,
}

impl LearnerArgs {
    /// The run config from `--config`, else the run dir's `config.toml`, else the defaults; then `--scenario`
    /// and the overrides.
    pub fn run_config(&self, run_dir: &Path) -> Result<RunConfig> {
        let recorded = run_dir.join("config.toml");
        let mut run_config = match &self.config {
            Some(path) => RunConfig::from_file(path)?,
            None if recorded.is_file() => RunConfig::from_file(&recorded)?,
            None => RunConfig::default(),
        };
        if let Some(path) = &self.scenario {
            run_config.scenario = ScenarioConfig::from_file(path)?;
        }
        self.training.apply(&mut run_config);
        run_config.validate().context("invalid run config from the command line")?;
        Ok(run_config)
    }

    /// The serve options for `run_dir` with `config`.
    pub fn serve_options(&self, run_dir: &Path, config: RunConfig, token: Option<String>) -> ServeOptions {
        ServeOptions {
            tls: None,
            limits: PushLimits {
                max_push_rate: self.max_push_rate,
                refuse_norm_above: self.refuse_norm_above,
                max_host_push_rate: self.max_host_push_rate,
                max_host_weights_rate: self.max_host_weights_rate,
            },
            token,
            relay_token: None,
            run_dir: run_dir.to_owned(),
            config,
            aggregation: AggregationRule {
                target_staleness: self.target_staleness,
                staleness_tolerance: self.staleness_tolerance,
                max_staleness: self.max_staleness,
                quorum_wait: None,
                fixed_batch: self.batch_size.map(|b| b as usize),
            },
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            max_checkpoint_failures: self.max_checkpoint_failures,
            apply_stall_limit: std::time::Duration::from_secs_f64(self.apply_stall_limit),
            codec: self.codec.codec.into(),
            fresh: self.fresh,
            seed: self.seed,
            reproducible: None,
            tensorboard: !self.no_tensorboard,
            live_eval: LiveEval {
                every: interval(self.eval_every),
                render_every: interval(self.render_every),
                episodes: self.live_eval_episodes,
                first_seed: self.live_eval_seed,
            },
        }
    }
}

/// The first seed of the live evaluations by default: far from the final evaluation's (from 1), so that the two
/// never share a seed.
pub const LIVE_EVAL_SEED: u64 = 1_000_001;

/// A positive number of seconds.
fn seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(value) if value.is_finite() && value > 0.0 && value < 1e9 => Ok(value),
        Ok(_) => Err(format!("{text} seconds: give a positive number")),
        Err(error) => Err(format!("{text:?} is not a number of seconds: {error}")),
    }
}

/// A number of minutes, 0 or more, for an interval option.
fn minutes(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(value) if value.is_finite() && value >= 0.0 => Ok(value),
        Ok(_) => Err(format!("{text} minutes: give 0 (none) or a positive number")),
        Err(error) => Err(format!("{text:?} is not a number of minutes: {error}")),
    }
}

/// The interval of `minutes`; none for 0.
fn interval(minutes: f64) -> Option<std::time::Duration> {
    (minutes > 0.0).then(|| std::time::Duration::from_secs_f64(minutes * 60.0))
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Overrides {
        #[command(flatten)]
        training: TrainingOverrides,
    }

    fn applied(args: &[&str]) -> TrainingConfig {
        let overrides = Overrides::try_parse_from([&["test"], args].concat()).expect("parses").training;
        let mut config = RunConfig::default();
        overrides.apply(&mut config);
        config.training
    }

    #[test]
    fn the_schedule_and_advantage_flags_reach_the_training_config() {
        let defaults = applied(&[]);
        assert_eq!(defaults, TrainingConfig::default());
        let set = applied(&[
            "--entropy-beta-final",
            "0.002",
            "--entropy-anneal-updates",
            "500",
            "--normalise-advantages",
            "true",
        ]);
        assert_eq!(set.entropy_beta_final, Some(0.002));
        assert_eq!(set.entropy_anneal_updates, 500);
        assert!(set.normalise_advantages);
        assert_eq!(
            TrainingConfig {
                entropy_beta_final: None,
                entropy_anneal_updates: 20_000,
                normalise_advantages: false,
                ..set
            },
            defaults
        );
    }
}

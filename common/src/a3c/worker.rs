//! The A3C worker: environments, rollouts with kept activations, n-step returns, the loss and its flat gradient.

use burn::module::Module;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::ScenarioConfig;
use crate::config::{Baseline, Credit, KickstartWeighting, LossPhase, Teacher, TrainingConfig};
use crate::kernel::{self, BackwardScratch, RelationActivations, RelationWeights};
use crate::model::{RELATION_FEATURES, RELATION_PARAMETER_COUNT, RelationalNet};
use crate::observe::{ObservationHistory, RelationBatch};
use crate::oracle::{MixedTeacher, Oracle};
use crate::planner::Planner;
use crate::policy::{Greedy, Policy};
use crate::sim::{Action, Episode};

use super::*;

struct EnvSlot {
    episode: Episode,
    history: ObservationHistory,
    main: usize,
    /// The teacher of this episode, made (and the oracle's future read) the first time it labels a step.
    teacher: Option<Box<dyn Policy>>,
    /// The prior rule of this episode ([`PolicyPrior`]), when the policy has one.
    prior: Option<Box<dyn Policy>>,
}

/// What one agent step kept of its trained segments for the update. Kept in a pool: its buffers only grow.
#[derive(Clone, Default)]
struct TrainedStep {
    /// The trained rows, 60 values each, and the segment of each.
    features: Vec<f32>,
    row_segments: Vec<u32>,
    /// g's activations of those rows.
    activations: RelationActivations,
    /// The trained segments' relation sums, `[segments × 256]`, one segment per transition of the step in order.
    summed: Vec<f32>,
    segments: usize,
}

/// Stored transitions of one rollout, step-major.
struct Rollout {
    steps: Vec<TrainedStep>,
    actions: Vec<i32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// `env * max_sensors + sensor`, the trajectory each transition belongs to.
    keys: Vec<usize>,
    /// While the loss imitates: the teacher's action index in each transition's state.
    labels: Vec<i32>,
    /// With a prior: the prior rule's action index in each transition's state, whose logit the loss tilts.
    priors: Vec<i32>,
    /// This rollout's policy loss (see `TrainingConfig::loss_phase`).
    phase: LossPhase,
    /// This rollout's entropy weight β (see `TrainingConfig::entropy_beta_at`).
    entropy_beta: f64,
    /// Whether the policy gradient subtracts `baselines` (COMA's counterfactual) instead of the value estimates.
    counterfactual: bool,
    /// With `counterfactual`: each transition's baseline, `Σ_a π(a|s) · (r(a) + γ·V(s'(a)))`.
    baselines: Vec<f32>,
}

impl Default for Rollout {
    fn default() -> Self {
        Self {
            steps: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            keys: Vec::new(),
            labels: Vec::new(),
            priors: Vec::new(),
            phase: LossPhase::Reinforcement,
            entropy_beta: 0.0,
            counterfactual: false,
            baselines: Vec::new(),
        }
    }
}

impl Rollout {
    /// Whether the loss has a cross-entropy to the teacher, so the transitions need its labels.
    fn labelled(&self) -> bool {
        self.phase != LossPhase::Reinforcement
    }

    fn clear(&mut self) {
        self.steps.clear();
        self.actions.clear();
        self.rewards.clear();
        self.dones.clear();
        self.keys.clear();
        self.labels.clear();
        self.priors.clear();
        self.baselines.clear();
    }

    fn len(&self) -> usize {
        self.actions.len()
    }
}

/// The counterfactual baseline's re-runs of one agent step ([`Baseline::Counterfactual`]): each trained
/// transition's step once per action of its sensor, the other sensors' actions kept.
#[derive(Default)]
struct Counterfactuals {
    /// One segment per trained transition and action: the sensor's observation after that action's step.
    batch: RelationBatch,
    /// Per trained transition and action: the re-run step's reward, credited as the transitions' are, and
    /// whether it ended the episode.
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// Per trained transition: the policy's 5 action probabilities in its state.
    probabilities: Vec<f32>,
    /// The joint action of one re-run.
    actions: Vec<Action>,
}

impl Counterfactuals {
    fn clear(&mut self) {
        self.batch.clear();
        self.rewards.clear();
        self.dones.clear();
        self.probabilities.clear();
    }

    /// Re-runs `episode`'s next step once per action of `sensor` with the others' `actions` kept, on copies
    /// (the scene's own generator is copied with it, so every re-run meets the motion the real step will: the
    /// objects' motion does not depend on the views), and keeps each one's reward and next observation.
    fn rerun(
        &mut self,
        (episode, history): (&Episode, &ObservationHistory),
        actions: &[Action],
        sensor: usize,
        probabilities: &[f32],
        credit: Credit,
    ) {
        self.probabilities.extend_from_slice(probabilities);
        for action in Action::ALL {
            let mut episode = episode.clone();
            self.actions.clear();
            self.actions.extend_from_slice(actions);
            self.actions[sensor] = action;
            let team_reward = episode.step(&self.actions);
            self.rewards.push(credited(credit, team_reward, &episode, sensor));
            self.dones.push(episode.is_done());
            let mut history = history.clone();
            history.record(&episode);
            self.batch.push_environment(&episode, &history, [sensor]);
        }
    }

    /// Appends each re-run transition's baseline to `out`, in order, from the values of the re-runs' segments:
    /// `Σ_a π(a) · (r(a) + γ·V(s'(a)))`, no value past an episode's end.
    fn baselines(&self, values: &[f32], gamma: f32, out: &mut Vec<f32>) {
        for (k, probabilities) in self.probabilities.chunks_exact(Action::COUNT).enumerate() {
            let mut baseline = 0.0;
            for (a, &p) in probabilities.iter().enumerate() {
                let i = k * Action::COUNT + a;
                let next = if self.dones[i] { 0.0 } else { values[i] };
                baseline += p * (self.rewards[i] + gamma * next);
            }
            out.push(baseline);
        }
    }
}

/// A trained sensor's reward for a step under `credit`, from the team's and the episode's bookkeeping.
fn credited(credit: Credit, team_reward: u32, episode: &Episode, sensor: usize) -> f32 {
    match credit {
        Credit::Team => team_reward as f32,
        Credit::Sensor => episode.sensor_rewards()[sensor] as f32,
        Credit::Difference => episode.difference_rewards()[sensor] as f32,
    }
}

/// Several environments, a local copy of the network, and the A3C loss.
pub struct A3cWorker {
    scenario: ScenarioConfig,
    training: TrainingConfig,
    device: Device,
    inference_device: Device,
    model: RelationalNet,
    /// The same weights without autodiff, for f and the heads when acting.
    inference: RelationalNet,
    /// g's weights for the fused kernels.
    weights: RelationWeights,
    envs: Vec<EnvSlot>,
    /// The rule every distribution the policy acts with is tilted towards, and the tilt.
    prior: PolicyPrior,
    /// The prior rule's actions for one environment's step.
    prior_actions: Vec<Action>,
    max_sensors: usize,
    rng: Pcg64Mcg,
    /// The trained segments of a step (the main agents', or all with `train_all_sensors`).
    batch: RelationBatch,
    /// The segments of a step that only act.
    acting: RelationBatch,
    /// One block of g's activations and the segment sums, for passes that keep nothing.
    acting_scratch: (RelationActivations, Vec<f32>),
    /// Steps' buffers from earlier rollouts, reused.
    step_pool: Vec<TrainedStep>,
    backward_scratch: BackwardScratch,
    rollout: Rollout,
    /// The counterfactual baseline's re-runs of the current step.
    counterfactual: Counterfactuals,
    actions: Vec<Action>,
    /// The teacher's actions for one environment's step, the labels of imitation.
    teacher_actions: Vec<Action>,
    /// Relation rows run through g while acting, every rollout so far.
    relation_rows: u64,
    /// The loss's dropout on f's output: the probability of keeping a unit, and the worker's own generator of
    /// the masks (not burn's one generator of the process), so that workers compute gradients in parallel
    /// threads and stay reproducible.
    dropout: (f64, Pcg64Mcg),
}

/// The stream of a worker's dropout generator, apart from its episodes' and actions'.
const DROPOUT_STREAM: u64 = 0x6d61_736b_2d64_726f;

/// A rollout acted, its returns taken and its gradient still to compute ([`A3cWorker::finish`]).
#[derive(Debug)]
pub struct Acted {
    stats: RolloutStats,
    returns: Vec<f32>,
}

impl A3cWorker {
    /// A worker with `training.envs_per_actor` environments; `seed` drives its episodes, its action draws and
    /// dropout. The weights are random until [`A3cWorker::set_weights`].
    pub fn new(scenario: ScenarioConfig, training: TrainingConfig, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        let inference_device = Device::flex();
        // The loss's dropout is the worker's own (`dropout`), not the module's.
        let model = RelationalNet::new(&device).with_dropout(0.0);
        let dropout = (1.0 - training.loss_dropout, Pcg64Mcg::seed_from_u64(seed ^ DROPOUT_STREAM));
        let inference = model.valid();
        let weights = RelationWeights::from_flat(&model.to_flat());
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let prior = PolicyPrior::of(&training);
        let envs = (0..training.envs_per_actor).map(|_| Self::fresh_env(&scenario, prior, &mut rng)).collect();
        let max_sensors = scenario.sensors.count.max as usize;
        Self {
            scenario,
            training,
            device,
            inference_device,
            model,
            inference,
            weights,
            envs,
            prior,
            prior_actions: Vec::new(),
            max_sensors,
            rng,
            dropout,
            batch: RelationBatch::new(),
            acting: RelationBatch::new(),
            acting_scratch: Default::default(),
            step_pool: Vec::new(),
            backward_scratch: BackwardScratch::default(),
            rollout: Rollout::default(),
            counterfactual: Counterfactuals::default(),
            actions: Vec::new(),
            teacher_actions: Vec::new(),
            relation_rows: 0,
        }
    }

    fn fresh_env(scenario: &ScenarioConfig, prior: PolicyPrior, rng: &mut Pcg64Mcg) -> EnvSlot {
        let seed = TRAINING_SEED_BIT | rng.random::<u64>();
        let episode = Episode::new(scenario, seed);
        let history = ObservationHistory::new(&episode);
        let main = rng.random_range(0..episode.sensors().len());
        let mut prior = prior.rule_policy();
        if let Some(rule) = &mut prior {
            rule.begin_episode(&episode, 0);
        }
        EnvSlot { episode, history, main, teacher: None, prior }
    }

    /// Loads the global weights (flat, in parameter order) into the local model.
    pub fn set_weights(&mut self, flat: &[f32]) -> Result<(), crate::model::LayoutMismatch> {
        let model = std::mem::replace(&mut self.model, RelationalNet::new(&self.device));
        self.model = model.with_flat(flat)?;
        self.inference = self.model.valid();
        self.weights = RelationWeights::from_flat(flat);
        Ok(())
    }

    /// Relation rows this worker has run through g while acting, every rollout so far: the work a rollout's
    /// time follows (a scene's rows fall as its objects are captured and leave the observation).
    pub fn relation_rows(&self) -> u64 {
        self.relation_rows
    }

    /// The local weights, flat.
    pub fn weights(&self) -> Vec<f32> {
        self.model.to_flat()
    }

    /// Runs `t_max` steps in every environment and returns the gradient of the A3C loss on the trained
    /// transitions, never imitating.
    pub fn rollout(&mut self) -> RolloutGradient {
        self.rollout_for(f64::MAX)
    }

    /// [`Self::rollout`] from weights the learner made at schedule position `position` (the experience it had
    /// used, in pushes of the run config's size): below `training.imitation_updates` the loss imitates the teacher
    /// instead of following the policy gradient, and the Kickstarting and entropy weights follow
    /// (`TrainingConfig::loss_phase`).
    pub fn rollout_for(&mut self, position: f64) -> RolloutGradient {
        let acted = self.act_for(position);
        self.finish(acted)
    }

    /// The first part of [`Self::rollout_for`]: the steps acted and their returns; the gradient is
    /// [`Self::finish`]'s. Both draw only from this worker's own generators, so workers may act and compute
    /// gradients in parallel threads and stay reproducible.
    pub fn act_for(&mut self, position: f64) -> Acted {
        let mut stats = RolloutStats::default();
        self.act(&mut stats, self.training.loss_phase(position));
        self.rollout.entropy_beta = self.training.entropy_beta_at(position);
        let returns = self.returns();
        Acted { stats, returns }
    }

    /// The gradient of the rollout [`Self::act_for`] acted, the last this worker acted.
    pub fn finish(&mut self, acted: Acted) -> RolloutGradient {
        let Acted { mut stats, returns } = acted;
        let gradient = self.gradient(&returns, &mut stats);
        RolloutGradient { gradient, stats }
    }

    /// The acting part of a rollout: `t_max` steps in every environment, transitions stored.
    fn act(&mut self, stats: &mut RolloutStats, phase: LossPhase) {
        self.step_pool.append(&mut self.rollout.steps);
        self.rollout.clear();
        self.rollout.phase = phase;
        // Pure imitation has no policy gradient to subtract a baseline from.
        let counterfactual = self.training.baseline == Baseline::Counterfactual && phase != LossPhase::Imitation;
        self.rollout.counterfactual = counterfactual;
        let gamma = self.training.gamma as f32;
        let imitating = self.rollout.labelled();
        let all = self.training.train_all_sensors;
        // Per environment: its first trained segment and its first acting-only segment.
        let mut firsts = Vec::with_capacity(self.envs.len());
        for _ in 0..self.training.t_max {
            self.batch.clear();
            self.acting.clear();
            self.counterfactual.clear();
            firsts.clear();
            for env in &self.envs {
                let sensors = env.episode.sensors().len();
                let (episode, history) = (&env.episode, &env.history);
                firsts.push(if all {
                    (self.batch.push_environment(episode, history, 0..sensors), 0)
                } else {
                    let main = env.main;
                    (
                        self.batch.push_environment(episode, history, [main]),
                        self.acting.push_environment(episode, history, (0..sensors).filter(|&s| s != main)),
                    )
                });
            }
            self.relation_rows += (self.batch.rows() + self.acting.rows()) as u64;
            let mut step = self.step_pool.pop().unwrap_or_default();
            step.features.clear();
            step.features.extend_from_slice(self.batch.features());
            step.row_segments.clear();
            step.row_segments.extend_from_slice(self.batch.row_segments());
            step.segments = self.batch.segments();
            let TrainedStep { features, row_segments, activations, summed, segments } = &mut step;
            relation_sums(&self.weights, features, row_segments, *segments, activations, summed);
            let mut trained_probabilities = heads(&self.inference, summed, *segments, &self.inference_device).0;
            self.rollout.steps.push(step);
            let mut acting_probabilities = if self.acting.segments() == 0 {
                Vec::new()
            } else {
                let device = &self.inference_device;
                action_probabilities(&self.inference, &self.weights, &self.acting, &mut self.acting_scratch, device).0
            };
            for (e, env) in self.envs.iter_mut().enumerate() {
                let (trained_first, acting_first) = firsts[e];
                let sensors = env.episode.sensors().len();
                self.actions.clear();
                if let Some(rule) = &mut env.prior {
                    self.prior_actions.clear();
                    self.prior_actions.resize(sensors, Action::Stay);
                    rule.act(&env.episode, &mut self.prior_actions);
                }
                for s in 0..sensors {
                    let (probabilities, segment) = if all {
                        (&mut trained_probabilities, trained_first + s)
                    } else if s == env.main {
                        (&mut trained_probabilities, trained_first)
                    } else {
                        (&mut acting_probabilities, acting_first + s - usize::from(s > env.main))
                    };
                    let p = &mut probabilities[segment * Action::COUNT..(segment + 1) * Action::COUNT];
                    if env.prior.is_some() {
                        tilt(p, self.prior_actions[s], self.prior.weight);
                    }
                    let index = choose(p, false, &mut self.rng);
                    self.actions.push(Action::from_index(index).expect("5 actions"));
                }
                if imitating {
                    self.teacher_actions.clear();
                    self.teacher_actions.resize(sensors, Action::Stay);
                    let teacher = self.training.imitation_teacher;
                    let episode = &env.episode;
                    let teacher = env.teacher.get_or_insert_with(|| {
                        let mut policy: Box<dyn Policy> = match teacher {
                            Teacher::Greedy => Box::new(Greedy::default()),
                            Teacher::Oracle => Box::new(Oracle::default()),
                            Teacher::Planner => Box::new(Planner::default()),
                            Teacher::Mixed => Box::new(MixedTeacher::default()),
                        };
                        policy.begin_episode(episode, 0);
                        policy
                    });
                    teacher.act(episode, &mut self.teacher_actions);
                }
                let trained: &mut dyn Iterator<Item = usize> =
                    if all { &mut (0..sensors) } else { &mut std::iter::once(env.main) };
                let step_start = self.rollout.len();
                for s in trained {
                    self.rollout.actions.push(self.actions[s].index() as i32);
                    self.rollout.keys.push(e * self.max_sensors + s);
                    if imitating {
                        self.rollout.labels.push(self.teacher_actions[s].index() as i32);
                    }
                    if env.prior.is_some() {
                        self.rollout.priors.push(self.prior_actions[s].index() as i32);
                    }
                    if counterfactual {
                        let segment = if all { trained_first + s } else { trained_first };
                        let p = &trained_probabilities[segment * Action::COUNT..(segment + 1) * Action::COUNT];
                        let scene = (&env.episode, &env.history);
                        self.counterfactual.rerun(scene, &self.actions, s, p, self.training.credit);
                    }
                }
                let team_reward = env.episode.step(&self.actions);
                env.history.record(&env.episode);
                let done = env.episode.is_done();
                for t in step_start..self.rollout.len() {
                    let sensor = self.rollout.keys[t] - e * self.max_sensors;
                    self.rollout.rewards.push(credited(self.training.credit, team_reward, &env.episode, sensor));
                    self.rollout.dones.push(done);
                }
                if done {
                    stats.episodes += 1;
                    stats.captured += u64::from(env.episode.captured());
                    stats.appeared += u64::from(env.episode.appeared());
                    *env = Self::fresh_env(&self.scenario, self.prior, &mut self.rng);
                }
            }
            if counterfactual {
                let re_runs = &self.counterfactual.batch;
                self.relation_rows += re_runs.rows() as u64;
                let device = &self.inference_device;
                let values =
                    action_probabilities(&self.inference, &self.weights, re_runs, &mut self.acting_scratch, device).1;
                self.counterfactual.baselines(&values, gamma, &mut self.rollout.baselines);
            }
            stats.agent_steps += self.envs.len() as u64;
        }
    }

    /// n-step returns of every stored transition, bootstrapped from the value of each trajectory's current state.
    fn returns(&mut self) -> Vec<f32> {
        let mut running = self.bootstrap_values();
        let gamma = self.training.gamma as f32;
        let mut returns = vec![0.0f32; self.rollout.len()];
        for t in (0..self.rollout.len()).rev() {
            let key = self.rollout.keys[t];
            let next = if self.rollout.dones[t] { 0.0 } else { running[key] };
            running[key] = self.rollout.rewards[t] + gamma * next;
            returns[t] = running[key];
        }
        returns
    }

    /// V of every sensor's current state, indexed `env * max_sensors + sensor`, in one inference pass.
    fn bootstrap_values(&mut self) -> Vec<f32> {
        self.batch.clear();
        let mut firsts = Vec::with_capacity(self.envs.len());
        for env in &self.envs {
            firsts.push(self.batch.push_environment(&env.episode, &env.history, 0..env.episode.sensors().len()));
        }
        let device = &self.inference_device;
        let values =
            action_probabilities(&self.inference, &self.weights, &self.batch, &mut self.acting_scratch, device).1;
        let mut running = vec![0.0f32; self.envs.len() * self.max_sensors];
        for (e, env) in self.envs.iter().enumerate() {
            for s in 0..env.episode.sensors().len() {
                running[e * self.max_sensors + s] = values[firsts[e] + s];
            }
        }
        running
    }

    /// The A3C loss of the stored transitions from their action logits and values, `[n, 5]` and `[n]`, and the
    /// values read back: the loss, the mean entropy and the mean squared value error. While imitating, the policy
    /// term is the cross-entropy to the teacher's actions instead; while kickstarting, that cross-entropy with its
    /// weight is added to it. With `normalise_advantages` the policy gradient takes the rollout's advantages
    /// standardised. With a prior the policy terms are of the logits tilted towards the prior's actions, the
    /// entropy of the network's own.
    fn loss(
        &self,
        logits: Tensor<2>,
        values: Tensor<1>,
        estimates: &[f32],
        returns: &[f32],
    ) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
        let n = self.rollout.len();
        let own_log_probs = log_softmax(logits.clone(), 1);
        let log_probs = if self.rollout.priors.len() == n && n > 0 {
            let mut tilt = vec![0.0f32; n * Action::COUNT];
            for (t, &prior) in self.rollout.priors.iter().enumerate() {
                tilt[t * Action::COUNT + prior as usize] = self.prior.weight;
            }
            let tilt = Tensor::<2>::from_data(TensorData::new(tilt, [n, Action::COUNT]), &self.device);
            log_softmax(logits + tilt, 1)
        } else {
            own_log_probs.clone()
        };
        let probs = own_log_probs.clone().exp();
        let log_prob_of = |targets: &[i32]| {
            let indices = Tensor::<1, Int>::from_data(TensorData::new(targets.to_vec(), [n]), &self.device);
            log_probs.clone().gather(1, indices.unsqueeze_dim::<2>(1)).squeeze_dim::<1>(1)
        };
        let entropy = (probs * own_log_probs).sum_dim(1).squeeze_dim::<1>(1).neg();
        // `R − V` from the values read back (`R − b` under the counterfactual baseline), a constant in the gradient.
        let baselines = if self.rollout.counterfactual { &self.rollout.baselines } else { estimates };
        let advantages = if self.training.normalise_advantages {
            standardised_advantages(returns, baselines)
        } else {
            returns.iter().zip(baselines).map(|(r, v)| r - v).collect()
        };
        let advantage = Tensor::<1>::from_data(TensorData::new(advantages, [n]), &self.device);
        let returns = Tensor::<1>::from_data(TensorData::new(returns.to_vec(), [n]), &self.device);
        let value_error = (returns - values).powf_scalar(2.0).mean();
        // Per transition: −log π(a) · advantage and −log π(teacher's a).
        let policy_gradient = || (log_prob_of(&self.rollout.actions) * advantage.clone()).neg();
        let cross_entropy = || log_prob_of(&self.rollout.labels).neg();
        let policy_loss = match (self.rollout.phase, self.training.kickstart_weighting) {
            (LossPhase::Imitation, _) => cross_entropy().mean(),
            (LossPhase::Kickstart(weight), KickstartWeighting::Uniform) => {
                policy_gradient().mean() + cross_entropy().mean().mul_scalar(weight)
            }
            (LossPhase::Kickstart(weight), KickstartWeighting::Agreement) => {
                let cross_entropy = cross_entropy();
                let agreement = cross_entropy.clone().neg().exp().detach();
                let reinforce = policy_gradient() * agreement.clone().neg().add_scalar(1.0);
                reinforce.mean() + (cross_entropy * agreement).mean().mul_scalar(weight)
            }
            (LossPhase::Reinforcement, _) => policy_gradient().mean(),
        };
        let entropy_mean = entropy.mean();
        let loss = policy_loss - entropy_mean.clone().mul_scalar(self.rollout.entropy_beta)
            + value_error.clone().mul_scalar(self.training.value_coef);
        (loss, entropy_mean, value_error)
    }

    /// A dropout mask for `n` segments' f outputs from the worker's generator: each unit kept with the
    /// configured probability and scaled by its inverse, as burn's `Dropout` does; `None` without dropout.
    fn dropout_mask(&mut self, n: usize) -> Option<Tensor<2>> {
        let (keep, rng) = &mut self.dropout;
        if *keep >= 1.0 || n == 0 {
            return None;
        }
        let scale = (1.0 / *keep) as f32;
        let mask: Vec<f32> =
            (0..n * RELATION_FEATURES).map(|_| if rng.random::<f64>() < *keep { scale } else { 0.0 }).collect();
        Some(Tensor::<2>::from_data(TensorData::new(mask, [n, RELATION_FEATURES]), &self.device))
    }

    fn gradient(&mut self, returns: &[f32], stats: &mut RolloutStats) -> Vec<f32> {
        let n = self.rollout.len();
        let mask = self.dropout_mask(n);
        let steps = &self.rollout.steps;
        let mut summed = Vec::with_capacity(n * RELATION_FEATURES);
        for step in steps {
            summed.extend_from_slice(&step.summed);
        }
        let norms: f64 = summed
            .chunks_exact(RELATION_FEATURES)
            .map(|segment| f64::from(segment.iter().map(|v| v * v).sum::<f32>().sqrt()))
            .sum();
        stats.summed_feature_norm = if n == 0 { 0.0 } else { norms / n as f64 };
        // The segment sums are where autodiff starts: burn differentiates f and the heads, the kernel g.
        let summed_leaf =
            Tensor::<2>::from_data(TensorData::new(summed, [n, RELATION_FEATURES]), &self.device).require_grad();
        let (logits, values) = self.model.heads_masked(summed_leaf.clone(), mask);
        let estimates = values.clone().inner().try_into_vec_as::<f32>().expect("values read back as f32");
        stats.explained_variance = explained_variance(returns, &estimates);
        let (loss, entropy_mean, value_error) = self.loss(logits, values, &estimates, returns);
        let gradients = loss.backward();
        let mut flat = self.model.flat_gradients(&gradients);
        let d_summed = summed_leaf
            .grad(&gradients)
            .expect("the segment sums are a leaf of the loss")
            .try_into_vec_as::<f32>()
            .expect("gradients read back as f32");
        let relation_gradient = &mut flat[..RELATION_PARAMETER_COUNT];
        let mut first = 0;
        let mut live = [false; RELATION_FEATURES];
        for step in steps {
            let d_step = &d_summed[first * RELATION_FEATURES..(first + step.segments) * RELATION_FEATURES];
            first += step.segments;
            kernel::backward(
                &self.weights,
                &step.features,
                &step.row_segments,
                &step.activations,
                d_step,
                relation_gradient,
                &mut self.backward_scratch,
            );
            step.activations.mark_live_units(&mut live);
        }

        stats.entropy = f64::from(entropy_mean.inner().into_scalar::<f32>());
        stats.value_loss = f64::from(value_error.inner().into_scalar::<f32>());
        stats.live_g_fraction = live.iter().filter(|&&l| l).count() as f64 / RELATION_FEATURES as f64;
        flat
    }
}

/// The mean and the (population) variance of `values`, in f64.
fn mean_and_variance(values: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = values.clone().count().max(1) as f64;
    let mean = values.clone().sum::<f64>() / n;
    (mean, values.map(|v| (v - mean).powi(2)).sum::<f64>() / n)
}

/// The advantages `R − V` of a rollout, standardised: their mean subtracted, divided by their standard deviation
/// (all 0 when they are all equal).
fn standardised_advantages(returns: &[f32], estimates: &[f32]) -> Vec<f32> {
    let advantages = returns.iter().zip(estimates).map(|(&r, &v)| f64::from(r) - f64::from(v));
    let (mean, variance) = mean_and_variance(advantages.clone());
    let scale = if variance > 0.0 { variance.sqrt() } else { 1.0 };
    advantages.map(|a| ((a - mean) / scale) as f32).collect()
}

/// `1 − Var(R − V) / Var(R)` over a rollout's transitions: 1 when the values predict the returns, 0 when they
/// do no better than the returns' mean, below 0 when worse; 0 when the returns do not vary.
fn explained_variance(returns: &[f32], estimates: &[f32]) -> f64 {
    let (_, of_returns) = mean_and_variance(returns.iter().map(|&r| f64::from(r)));
    if of_returns == 0.0 {
        return 0.0;
    }
    let errors = returns.iter().zip(estimates).map(|(&r, &v)| f64::from(r) - f64::from(v));
    1.0 - mean_and_variance(errors).1 / of_returns
}

#[cfg(test)]
#[path = "tests.rs"]
mod tests;

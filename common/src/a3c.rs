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
//! The main agent, drawn per episode and fixed for it, is credited with the team reward (all captures). With
//! `train_all_sensors` every sensor's transitions are trained on instead, an option beyond the paper. From weights
//! the learner made before using `imitation_updates` gradients ([`A3cWorker::rollout_for`]) the policy term is the cross-entropy to the
//! greedy rule's action in each trained state instead, while the policy still acts (a warm start beyond the
//! paper).

use burn::module::Module;
use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::ScenarioConfig;
use crate::config::{Credit, TrainingConfig};
use crate::kernel::{self, BackwardScratch, RelationActivations, RelationWeights};
use crate::model::{RELATION_FEATURES, RELATION_PARAMETER_COUNT, RelationalNet};
use crate::observe::{EntityVector, ObservationHistory, RelationBatch};
use crate::policy::{Greedy, Policy};
use crate::sim::{Action, Episode};

/// Training episodes draw seeds with the top bit set, so they never meet evaluation seeds (small numbers).
pub const TRAINING_SEED_BIT: u64 = 1 << 63;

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
    /// Mean policy entropy over the trained transitions, in nats.
    pub entropy: f64,
    /// Fraction of g's 256 output units that were positive for at least one relation row.
    pub live_g_fraction: f64,
    /// Mean L2 norm of the summed relation features of a segment.
    pub summed_feature_norm: f64,
    /// Mean squared error of the value estimates.
    pub value_loss: f64,
}

/// A gradient and what it was computed from.
#[derive(Debug, Clone)]
pub struct RolloutGradient {
    /// Flat gradient in the model's parameter order.
    pub gradient: Vec<f32>,
    /// Rollout statistics and vital signs.
    pub stats: RolloutStats,
}

struct EnvSlot {
    episode: Episode,
    history: ObservationHistory,
    main: usize,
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

/// g over a batch with the fused kernels, and each segment's sum of relations into `summed`.
fn relation_sums(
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
fn heads(model: &RelationalNet, summed: &[f32], segments: usize, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let summed = Tensor::<2>::from_data(TensorData::new(summed.to_vec(), [segments, RELATION_FEATURES]), device);
    let (logits, values) = model.heads(summed);
    let probabilities = softmax(logits, 1).try_into_vec_as::<f32>().expect("probabilities read back");
    (probabilities, values.try_into_vec_as::<f32>().expect("values read back"))
}

/// Stored transitions of one rollout, step-major.
#[derive(Default)]
struct Rollout {
    steps: Vec<TrainedStep>,
    actions: Vec<i32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// `env * max_sensors + sensor`, the trajectory each transition belongs to.
    keys: Vec<usize>,
    /// While imitating: the greedy rule's action index in each transition's state.
    labels: Vec<i32>,
    /// Whether this rollout's loss imitates the greedy rule (see `TrainingConfig::imitation_updates`).
    imitating: bool,
}

impl Rollout {
    fn clear(&mut self) {
        self.steps.clear();
        self.actions.clear();
        self.rewards.clear();
        self.dones.clear();
        self.keys.clear();
        self.labels.clear();
    }

    fn len(&self) -> usize {
        self.actions.len()
    }
}

/// Picks an action index from logits: the most likely, or a draw from the softmax.
fn choose(probabilities: &[f32], deterministic: bool, rng: &mut Pcg64Mcg) -> usize {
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
fn action_probabilities(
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
    actions: Vec<Action>,
    /// The greedy rule and its actions for one environment's step, the labels of imitation.
    greedy: Greedy,
    greedy_actions: Vec<Action>,
}

impl A3cWorker {
    /// A worker with `training.envs_per_actor` environments; `seed` drives its episodes, its action draws and
    /// dropout. The weights are random until [`A3cWorker::set_weights`].
    pub fn new(scenario: ScenarioConfig, training: TrainingConfig, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        let inference_device = Device::flex();
        let model = RelationalNet::new(&device).with_dropout(training.loss_dropout);
        let inference = model.valid();
        let weights = RelationWeights::from_flat(&model.to_flat());
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let envs = (0..training.envs_per_actor).map(|_| Self::fresh_env(&scenario, &mut rng)).collect();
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
            max_sensors,
            rng,
            batch: RelationBatch::new(),
            acting: RelationBatch::new(),
            acting_scratch: Default::default(),
            step_pool: Vec::new(),
            backward_scratch: BackwardScratch::default(),
            rollout: Rollout::default(),
            actions: Vec::new(),
            greedy: Greedy::default(),
            greedy_actions: Vec::new(),
        }
    }

    fn fresh_env(scenario: &ScenarioConfig, rng: &mut Pcg64Mcg) -> EnvSlot {
        let seed = TRAINING_SEED_BIT | rng.random::<u64>();
        let episode = Episode::new(scenario, seed);
        let history = ObservationHistory::new(&episode);
        let main = rng.random_range(0..episode.sensors().len());
        EnvSlot { episode, history, main }
    }

    /// Loads the global weights (flat, in parameter order) into the local model.
    pub fn set_weights(&mut self, flat: &[f32]) -> Result<(), crate::model::LayoutMismatch> {
        let model = std::mem::replace(&mut self.model, RelationalNet::new(&self.device));
        self.model = model.with_flat(flat)?;
        self.inference = self.model.valid();
        self.weights = RelationWeights::from_flat(flat);
        Ok(())
    }

    /// The local weights, flat.
    pub fn weights(&self) -> Vec<f32> {
        self.model.to_flat()
    }

    /// Runs `t_max` steps in every environment and returns the gradient of the A3C loss on the trained
    /// transitions, never imitating.
    pub fn rollout(&mut self) -> RolloutGradient {
        self.rollout_for(u64::MAX)
    }

    /// [`Self::rollout`] from weights the learner made after using `gradients` gradients: below
    /// `training.imitation_updates` the loss imitates the greedy rule instead of following the policy gradient.
    pub fn rollout_for(&mut self, gradients: u64) -> RolloutGradient {
        let mut stats = RolloutStats::default();
        let imitating = gradients < self.training.imitation_updates;
        self.act(&mut stats, imitating);
        let returns = self.returns();
        let gradient = self.gradient(&returns, &mut stats);
        RolloutGradient { gradient, stats }
    }

    /// The acting part of a rollout: `t_max` steps in every environment, transitions stored.
    fn act(&mut self, stats: &mut RolloutStats, imitating: bool) {
        self.step_pool.append(&mut self.rollout.steps);
        self.rollout.clear();
        self.rollout.imitating = imitating;
        let all = self.training.train_all_sensors;
        // Per environment: its first trained segment and its first acting-only segment.
        let mut firsts = Vec::with_capacity(self.envs.len());
        for _ in 0..self.training.t_max {
            self.batch.clear();
            self.acting.clear();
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
            let mut step = self.step_pool.pop().unwrap_or_default();
            step.features.clear();
            step.features.extend_from_slice(self.batch.features());
            step.row_segments.clear();
            step.row_segments.extend_from_slice(self.batch.row_segments());
            step.segments = self.batch.segments();
            let TrainedStep { features, row_segments, activations, summed, segments } = &mut step;
            relation_sums(&self.weights, features, row_segments, *segments, activations, summed);
            let trained_probabilities = heads(&self.inference, summed, *segments, &self.inference_device).0;
            self.rollout.steps.push(step);
            let acting_probabilities = if self.acting.segments() == 0 {
                Vec::new()
            } else {
                let device = &self.inference_device;
                action_probabilities(&self.inference, &self.weights, &self.acting, &mut self.acting_scratch, device).0
            };
            for (e, env) in self.envs.iter_mut().enumerate() {
                let (trained_first, acting_first) = firsts[e];
                let sensors = env.episode.sensors().len();
                self.actions.clear();
                for s in 0..sensors {
                    let (probabilities, segment) = if all {
                        (&trained_probabilities, trained_first + s)
                    } else if s == env.main {
                        (&trained_probabilities, trained_first)
                    } else {
                        (&acting_probabilities, acting_first + s - usize::from(s > env.main))
                    };
                    let p = &probabilities[segment * Action::COUNT..(segment + 1) * Action::COUNT];
                    let index = choose(p, false, &mut self.rng);
                    self.actions.push(Action::from_index(index).expect("5 actions"));
                }
                if imitating {
                    // The greedy rule keeps nothing between steps but its buffers' sizes.
                    self.greedy.begin_episode(&env.episode, 0);
                    self.greedy_actions.clear();
                    self.greedy_actions.resize(sensors, Action::Stay);
                    self.greedy.act(&env.episode, &mut self.greedy_actions);
                }
                let trained: &mut dyn Iterator<Item = usize> =
                    if all { &mut (0..sensors) } else { &mut std::iter::once(env.main) };
                let step_start = self.rollout.len();
                for s in trained {
                    self.rollout.actions.push(self.actions[s].index() as i32);
                    self.rollout.keys.push(e * self.max_sensors + s);
                    if imitating {
                        self.rollout.labels.push(self.greedy_actions[s].index() as i32);
                    }
                }
                let team_reward = env.episode.step(&self.actions) as f32;
                env.history.record(&env.episode);
                let done = env.episode.is_done();
                for t in step_start..self.rollout.len() {
                    let sensor = self.rollout.keys[t] - e * self.max_sensors;
                    let reward = match self.training.credit {
                        Credit::Team => team_reward,
                        Credit::Sensor => env.episode.sensor_rewards()[sensor] as f32,
                    };
                    self.rollout.rewards.push(reward);
                    self.rollout.dones.push(done);
                }
                if done {
                    stats.episodes += 1;
                    stats.captured += u64::from(env.episode.captured());
                    stats.appeared += u64::from(env.episode.appeared());
                    *env = Self::fresh_env(&self.scenario, &mut self.rng);
                }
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

    /// The A3C loss of the stored transitions from their action logits and values, `[n, 5]` and `[n]`: the loss,
    /// the mean entropy and the mean squared value error. While imitating, the policy term is the cross-entropy
    /// to the greedy rule's actions instead.
    fn loss(&self, logits: Tensor<2>, values: Tensor<1>, returns: &[f32]) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
        let n = self.rollout.len();
        let log_probs = log_softmax(logits, 1);
        let probs = log_probs.clone().exp();
        let targets = if self.rollout.imitating { &self.rollout.labels } else { &self.rollout.actions };
        let actions = Tensor::<1, Int>::from_data(TensorData::new(targets.clone(), [n]), &self.device);
        let chosen = log_probs.clone().gather(1, actions.unsqueeze_dim::<2>(1)).squeeze_dim::<1>(1);
        let entropy = (probs * log_probs).sum_dim(1).squeeze_dim::<1>(1).neg();
        let returns = Tensor::<1>::from_data(TensorData::new(returns.to_vec(), [n]), &self.device);
        let advantage = (returns.clone() - values.clone()).detach();
        let value_error = (returns - values).powf_scalar(2.0).mean();
        let policy_loss = if self.rollout.imitating { chosen.mean().neg() } else { (chosen * advantage).mean().neg() };
        let entropy_mean = entropy.mean();
        let loss = policy_loss - entropy_mean.clone().mul_scalar(self.training.entropy_beta)
            + value_error.clone().mul_scalar(self.training.value_coef);
        (loss, entropy_mean, value_error)
    }

    fn gradient(&mut self, returns: &[f32], stats: &mut RolloutStats) -> Vec<f32> {
        let n = self.rollout.len();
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
        let (logits, values) = self.model.heads(summed_leaf.clone());
        let (loss, entropy_mean, value_error) = self.loss(logits, values, returns);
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

/// The learned policy as a [`Policy`] for evaluation: every sensor acts on its own relations.
pub struct NetworkPolicy {
    model: RelationalNet,
    weights: RelationWeights,
    scratch: (RelationActivations, Vec<f32>),
    device: Device,
    deterministic: bool,
    rng: Pcg64Mcg,
    history: Option<ObservationHistory>,
    recorded_step: u32,
    batch: RelationBatch,
}

impl NetworkPolicy {
    /// The policy of these flat weights; `deterministic` takes the most likely action, otherwise it samples.
    pub fn new(weights: &[f32], deterministic: bool) -> Result<Self, crate::model::LayoutMismatch> {
        let device = Device::flex();
        let model = RelationalNet::new(&device).with_flat(weights)?;
        Ok(Self {
            model,
            weights: RelationWeights::from_flat(weights),
            scratch: Default::default(),
            device,
            deterministic,
            rng: Pcg64Mcg::seed_from_u64(0),
            history: None,
            recorded_step: 0,
            batch: RelationBatch::new(),
        })
    }
}

impl NetworkPolicy {
    /// The action for sensor `controlled` from entity vectors as an observation holds them (the sensors' first,
    /// `sensor_count` of them, then the visible objects'), with the action probabilities; drawn from this
    /// policy's generator unless deterministic.
    pub fn act_on_entities(
        &mut self,
        entities: &[EntityVector],
        sensor_count: usize,
        controlled: usize,
    ) -> (Action, [f32; Action::COUNT]) {
        assert!(controlled < sensor_count, "controlled sensor {controlled} of {sensor_count}");
        self.batch.clear();
        self.batch.push_entities(entities, sensor_count, [controlled]);
        let probabilities =
            action_probabilities(&self.model, &self.weights, &self.batch, &mut self.scratch, &self.device).0;
        let p: [f32; Action::COUNT] = probabilities[..Action::COUNT].try_into().expect("5 probabilities");
        let action = Action::from_index(choose(&p, self.deterministic, &mut self.rng)).expect("5 actions");
        (action, p)
    }

    /// Seeds the generator of stochastic actions.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
    }
}

impl Policy for NetworkPolicy {
    fn begin_episode(&mut self, episode: &Episode, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
        match &mut self.history {
            Some(history) => history.reset(episode),
            None => self.history = Some(ObservationHistory::new(episode)),
        }
        self.recorded_step = episode.agent_step();
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        let history = self.history.as_mut().expect("begin_episode comes first");
        if episode.agent_step() > self.recorded_step {
            history.record(episode);
            self.recorded_step = episode.agent_step();
        }
        self.batch.clear();
        self.batch.push_environment(episode, history, 0..episode.sensors().len());
        let probabilities =
            action_probabilities(&self.model, &self.weights, &self.batch, &mut self.scratch, &self.device).0;
        for (s, action) in actions.iter_mut().enumerate() {
            let p = &probabilities[s * Action::COUNT..(s + 1) * Action::COUNT];
            *action = Action::from_index(choose(p, self.deterministic, &mut self.rng)).expect("5 actions");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Span;

    fn small_scenario() -> ScenarioConfig {
        let mut scenario = ScenarioConfig::default();
        scenario.sensors.count = Span::new(1, 3);
        scenario.objects.count = Span::new(1, 8);
        scenario.episode.agent_steps = Span::new(5, 12);
        scenario
    }

    #[test]
    fn rollout_gives_a_finite_gradient_of_the_model_size() {
        let training = TrainingConfig { envs_per_actor: 3, t_max: 6, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(small_scenario(), training, 5);
        let result = worker.rollout();
        assert_eq!(result.gradient.len(), crate::model::PARAMETER_COUNT);
        assert!(result.gradient.iter().all(|g| g.is_finite()));
        assert!(result.gradient.iter().any(|&g| g != 0.0));
        assert_eq!(result.stats.agent_steps, 18);
        assert!(result.stats.entropy > 1.0 && result.stats.entropy <= (5f64).ln() + 1e-6, "{:?}", result.stats);
        assert!(result.stats.live_g_fraction > 0.0);
    }

    #[test]
    fn acting_on_an_observations_entities_is_acting_on_the_episode() {
        let weights = crate::model::RelationalNet::new(&Device::flex()).to_flat();
        let mut on_episode = NetworkPolicy::new(&weights, true).unwrap();
        let mut on_entities = NetworkPolicy::new(&weights, true).unwrap();
        let mut episode = Episode::new(&small_scenario(), 4);
        let mut history = ObservationHistory::new(&episode);
        on_episode.begin_episode(&episode, 0);
        let mut actions = vec![Action::Stay; episode.sensors().len()];
        for _ in 0..4 {
            on_episode.act(&episode, &mut actions);
            let sensors = episode.sensors().len();
            let entities: Vec<EntityVector> = (0..sensors)
                .map(|i| *history.sensor(i))
                .chain(episode.visible_objects().map(|o| *history.object(o.id)))
                .collect();
            for (s, action) in actions.iter().enumerate() {
                assert_eq!(on_entities.act_on_entities(&entities, sensors, s).0, *action, "sensor {s}");
            }
            episode.step(&actions);
            history.record(&episode);
        }
    }

    #[test]
    fn returns_discount_within_episodes_only() {
        let training = TrainingConfig { envs_per_actor: 1, t_max: 3, gamma: 0.5, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(small_scenario(), training, 1);
        worker.rollout.clear();
        // One trajectory: rewards 1, 2 (episode ends), then 4 in the next episode of the same slot.
        for (reward, done) in [(1.0, false), (2.0, true), (4.0, false)] {
            worker.rollout.rewards.push(reward);
            worker.rollout.dones.push(done);
            worker.rollout.keys.push(0);
            worker.rollout.actions.push(0);
        }
        let returns = worker.returns();
        // The last transition bootstraps from V of the current state; the first two do not see it.
        assert_eq!(returns[1], 2.0);
        assert_eq!(returns[0], 1.0 + 0.5 * 2.0);
        let bootstrap = worker.bootstrap_values()[0];
        assert!((returns[2] - (4.0 + 0.5 * bootstrap)).abs() < 1e-6, "{returns:?} with V = {bootstrap}");
    }
}

#[cfg(test)]
mod update_tests {
    use super::*;
    use crate::config::Span;
    use crate::model::RelationInput;

    impl A3cWorker {
        /// g run again on the stored rows under autodiff: the segment sums of every stored transition.
        fn rerun_sums(&self) -> Tensor<2> {
            let sums = self
                .rollout
                .steps
                .iter()
                .map(|step| {
                    let input = RelationInput::new(&step.features, &step.row_segments, step.segments, &self.device);
                    self.model.relation_sums(&input, None).1
                })
                .collect();
            Tensor::cat(sums, 0)
        }

        /// The update as it was before activations were kept: g run again on the stored rows under autodiff.
        fn gradient_by_rerun(&mut self, returns: &[f32]) -> Vec<f32> {
            let (logits, values) = self.model.heads(self.rerun_sums());
            let (loss, _, _) = self.loss(logits, values, returns);
            self.model.flat_gradients(&loss.backward())
        }

        /// The mean negative log-likelihood of the greedy rule's actions under the current weights, on the stored
        /// rows.
        fn imitation_nll(&self) -> f32 {
            let (logits, _) = self.model.heads(self.rerun_sums());
            let n = self.rollout.len();
            let labels = Tensor::<1, Int>::from_data(TensorData::new(self.rollout.labels.clone(), [n]), &self.device);
            let chosen = log_softmax(logits, 1).gather(1, labels.unsqueeze_dim::<2>(1));
            chosen.mean().neg().into_scalar::<f32>()
        }
    }

    #[test]
    fn the_update_from_kept_activations_equals_a_rerun_under_autodiff() {
        let mut scenario = ScenarioConfig::default();
        scenario.sensors.count = Span::new(1, 4);
        scenario.objects.count = Span::new(0, 10);
        scenario.episode.agent_steps = Span::new(4, 9);
        for (train_all_sensors, imitating) in [(false, false), (true, false), (false, true)] {
            let training =
                TrainingConfig { envs_per_actor: 4, t_max: 6, train_all_sensors, ..TrainingConfig::default() };
            let mut worker = A3cWorker::new(scenario.clone(), training, 17);
            let mut stats = RolloutStats::default();
            worker.act(&mut stats, imitating);
            let returns = worker.returns();
            // Dropout off in both: its generator is shared by every thread of the test binary, so seeding it
            // would not give both the same mask.
            let model = std::mem::replace(&mut worker.model, RelationalNet::new(&worker.device));
            worker.model = model.without_dropout();
            let got = worker.gradient(&returns, &mut stats);
            let expected = worker.gradient_by_rerun(&returns);
            let scale = expected.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            assert!(scale > 0.0);
            let worst = expected.iter().zip(&got).map(|(e, g)| (e - g).abs()).fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-5 * scale,
                "train_all_sensors {train_all_sensors}, imitating {imitating}: largest difference {worst} against \
                 largest gradient {scale}"
            );
        }
    }

    #[test]
    fn imitation_trains_towards_the_greedy_rule_until_its_last_update() {
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        // The policy term alone, so that a small step along the gradient must make the labels likelier.
        let training = TrainingConfig {
            envs_per_actor: 4,
            t_max: 8,
            imitation_updates: 10,
            entropy_beta: 0.0,
            value_coef: 0.0,
            loss_dropout: 0.0,
            ..TrainingConfig::default()
        };
        let mut worker = A3cWorker::new(scenario, training, 23);
        let gradient = worker.rollout_for(9).gradient;
        assert!(worker.rollout.imitating);
        assert_eq!(worker.rollout.labels.len(), worker.rollout.len());
        assert!(worker.rollout.labels.iter().all(|l| (0..Action::COUNT as i32).contains(l)));
        // The policy acts, so its sampled actions are not the labels.
        assert!(worker.rollout.labels.iter().zip(&worker.rollout.actions).any(|(l, a)| l != a));
        let before = worker.imitation_nll();
        let norm = gradient.iter().map(|g| g * g).sum::<f32>().sqrt();
        assert!(norm > 0.0);
        let stepped: Vec<f32> = worker.weights().iter().zip(&gradient).map(|(w, g)| w - 0.01 * g / norm).collect();
        let model = std::mem::replace(&mut worker.model, RelationalNet::new(&worker.device));
        worker.model = model.with_flat(&stepped).unwrap();
        let after = worker.imitation_nll();
        assert!(after < before, "the greedy rule's actions got no likelier: {before} → {after}");

        worker.rollout_for(10);
        assert!(!worker.rollout.imitating, "version 10 is past the 10 imitation updates");
        assert!(worker.rollout.labels.is_empty());
    }
}

#[cfg(test)]
mod weight_tests {
    use super::*;

    #[test]
    fn gradients_flow_to_every_layer_after_weights_are_loaded() {
        let training = TrainingConfig { envs_per_actor: 4, t_max: 10, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(ScenarioConfig::default(), training, 3);
        let weights = worker.weights();
        worker.set_weights(&weights).unwrap();
        let gradient = worker.rollout().gradient;
        let mut offset = 0;
        for (name, shape) in crate::model::parameter_layout() {
            let n: usize = shape.iter().product();
            let nonzero = gradient[offset..offset + n].iter().filter(|g| **g != 0.0).count();
            assert!(nonzero > 0, "{name} got no gradient after set_weights");
            offset += n;
        }
    }
}

//! The A3C worker of the paper's section 4.2: several environments, every sensor controlled by the same policy,
//! and one main agent per environment whose transitions are trained on.
//!
//! One call of [`A3cWorker::rollout`] runs `t_max` agent steps in every environment, with one batched inference
//! pass per step over all sensors of all environments. Then it re-runs the stored relation rows of the trained
//! transitions through the autodiff model in one batch and returns the flat gradient of
//! `−log π(a|s)·A − β·H(π) + c_v·(R − V)²`, averaged over the transitions, where `R` is the n-step return
//! bootstrapped from `V` at the end of the rollout (never past the end of an episode) and `A = R − V`.
//!
//! The main agent, drawn per episode and fixed for it, is credited with the team reward (all captures). With
//! `train_all_sensors` every sensor's transitions are trained on instead, an option beyond the paper.

use burn::module::Module;
use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::ScenarioConfig;
use crate::model::{RELATION_FEATURES, RelationInput, RelationalNet};
use crate::observe::{ObservationHistory, RelationBatch};
use crate::policy::Policy;
use crate::sim::{Action, Episode};
use crate::training::{Credit, TrainingConfig};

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

/// Stored transitions of one rollout, step-major.
#[derive(Default)]
struct Rollout {
    features: Vec<f32>,
    row_segments: Vec<u32>,
    actions: Vec<i32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// `env * max_sensors + sensor`, the trajectory each transition belongs to.
    keys: Vec<usize>,
}

impl Rollout {
    fn clear(&mut self) {
        self.features.clear();
        self.row_segments.clear();
        self.actions.clear();
        self.rewards.clear();
        self.dones.clear();
        self.keys.clear();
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

/// Runs the inference model over a batch and returns the action probabilities, 5 per segment.
fn action_probabilities(model: &RelationalNet, batch: &RelationBatch, device: &Device) -> Vec<f32> {
    let output = model.forward(&RelationInput::from_batch(batch, device));
    softmax(output.logits, 1).try_into_vec_as::<f32>().expect("probabilities read back")
}

/// Several environments, a local copy of the network, and the A3C loss.
pub struct A3cWorker {
    scenario: ScenarioConfig,
    training: TrainingConfig,
    device: Device,
    inference_device: Device,
    model: RelationalNet,
    inference: RelationalNet,
    envs: Vec<EnvSlot>,
    max_sensors: usize,
    rng: Pcg64Mcg,
    batch: RelationBatch,
    rollout: Rollout,
    actions: Vec<Action>,
    pending: RolloutStats,
}

impl A3cWorker {
    /// A worker with `training.envs_per_actor` environments; `seed` drives its episodes, its action draws and
    /// dropout. The weights are random until [`A3cWorker::set_weights`].
    pub fn new(scenario: ScenarioConfig, training: TrainingConfig, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        let inference_device = Device::flex();
        let model = RelationalNet::new(&device);
        let inference = model.valid();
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
            envs,
            max_sensors,
            rng,
            batch: RelationBatch::new(),
            rollout: Rollout::default(),
            actions: Vec::new(),
            pending: RolloutStats::default(),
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
        Ok(())
    }

    /// The local weights, flat.
    pub fn weights(&self) -> Vec<f32> {
        self.model.to_flat()
    }

    /// Runs `t_max` steps in every environment and returns the gradient of the A3C loss on the trained
    /// transitions.
    pub fn rollout(&mut self) -> RolloutGradient {
        self.rollout.clear();
        let mut stats = std::mem::take(&mut self.pending);
        let mut first_segments = Vec::with_capacity(self.envs.len());
        for _ in 0..self.training.t_max {
            self.batch.clear();
            first_segments.clear();
            for env in &self.envs {
                let sensors = env.episode.sensors().len();
                first_segments.push(self.batch.push_environment(&env.episode, &env.history, 0..sensors));
            }
            let probabilities = action_probabilities(&self.inference, &self.batch, &self.inference_device);
            for (e, env) in self.envs.iter_mut().enumerate() {
                let first = first_segments[e];
                let sensors = env.episode.sensors().len();
                self.actions.clear();
                for s in 0..sensors {
                    let p = &probabilities[(first + s) * Action::COUNT..(first + s + 1) * Action::COUNT];
                    let index = choose(p, false, &mut self.rng);
                    self.actions.push(Action::from_index(index).expect("5 actions"));
                }
                let trained: &mut dyn Iterator<Item = usize> =
                    if self.training.train_all_sensors { &mut (0..sensors) } else { &mut std::iter::once(env.main) };
                let step_start = self.rollout.len();
                for s in trained {
                    let transition = u32::try_from(self.rollout.len()).expect("fewer than 2^32 transitions");
                    let rows = self.batch.segment_rows(first + s);
                    self.rollout.features.extend_from_slice(
                        &self.batch.features()
                            [rows.start * crate::observe::RELATION_DIM..rows.end * crate::observe::RELATION_DIM],
                    );
                    self.rollout.row_segments.extend(std::iter::repeat_n(transition, rows.len()));
                    self.rollout.actions.push(self.actions[s].index() as i32);
                    self.rollout.keys.push(e * self.max_sensors + s);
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
        let returns = self.returns();
        let gradient = self.gradient(&returns, &mut stats);
        RolloutGradient { gradient, stats }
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
        let output = self.inference.forward(&RelationInput::from_batch(&self.batch, &self.inference_device));
        let values = output.values.try_into_vec_as::<f32>().expect("values read back");
        let mut running = vec![0.0f32; self.envs.len() * self.max_sensors];
        for (e, env) in self.envs.iter().enumerate() {
            for s in 0..env.episode.sensors().len() {
                running[e * self.max_sensors + s] = values[firsts[e] + s];
            }
        }
        running
    }

    fn gradient(&mut self, returns: &[f32], stats: &mut RolloutStats) -> Vec<f32> {
        let n = self.rollout.len();
        let input = RelationInput::new(&self.rollout.features, &self.rollout.row_segments, n, &self.device);
        let output = self.model.forward(&input);
        let log_probs = log_softmax(output.logits, 1);
        let probs = log_probs.clone().exp();
        let actions = Tensor::<1, Int>::from_data(TensorData::new(self.rollout.actions.clone(), [n]), &self.device);
        let chosen = log_probs.clone().gather(1, actions.unsqueeze_dim::<2>(1)).squeeze_dim::<1>(1);
        let entropy = (probs * log_probs).sum_dim(1).squeeze_dim::<1>(1).neg();
        let returns = Tensor::<1>::from_data(TensorData::new(returns.to_vec(), [n]), &self.device);
        let advantage = (returns.clone() - output.values.clone()).detach();
        let value_error = (returns - output.values).powf_scalar(2.0).mean();
        let policy_loss = (chosen * advantage).mean().neg();
        let entropy_mean = entropy.mean();
        let loss = policy_loss - entropy_mean.clone().mul_scalar(self.training.entropy_beta)
            + value_error.clone().mul_scalar(self.training.value_coef);
        let gradients = loss.backward();
        let flat = self.model.flat_gradients(&gradients);

        stats.entropy = f64::from(entropy_mean.inner().into_scalar::<f32>());
        stats.value_loss = f64::from(value_error.inner().into_scalar::<f32>());
        let relations = output.relations.inner();
        stats.live_g_fraction = if relations.dims()[0] == 0 {
            0.0
        } else {
            let live = relations.max_dim(0).greater_elem(0.0).int().sum().into_scalar::<i64>();
            live as f64 / RELATION_FEATURES as f64
        };
        let norms = output.summed.inner().powf_scalar(2.0).sum_dim(1).sqrt();
        stats.summed_feature_norm = f64::from(norms.mean().into_scalar::<f32>());
        flat
    }
}

/// The learned policy as a [`Policy`] for evaluation: every sensor acts on its own relations.
pub struct NetworkPolicy {
    model: RelationalNet,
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
            device,
            deterministic,
            rng: Pcg64Mcg::seed_from_u64(0),
            history: None,
            recorded_step: 0,
            batch: RelationBatch::new(),
        })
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
        let probabilities = action_probabilities(&self.model, &self.batch, &self.device);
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

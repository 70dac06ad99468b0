//! The learned policy as a [`Policy`] for evaluation: the relational network on flat weights, acting on every
//! sensor, its most likely action or a sampled one, tilted towards its prior rule's where it has one.

use burn::tensor::Device;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::kernel::{RelationActivations, RelationWeights};
use crate::model::RelationalNet;
use crate::observe::{EntityVector, ObservationHistory, RelationBatch};
use crate::policy::Policy;
use crate::sim::{Action, Episode};

use super::*;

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
    /// The prior rule and its tilt ([`PolicyPrior`]), with the rule's actions of the current step.
    prior: Option<(Box<dyn Policy>, f32)>,
    prior_actions: Vec<Action>,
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
            prior: None,
            prior_actions: Vec::new(),
        })
    }

    /// This policy tilted towards `prior`'s rule on episodes ([`Policy::act`]); [`Self::act_on_entities`], which
    /// has no episode for the rule to read, stays the network's own.
    pub fn with_prior(mut self, prior: PolicyPrior) -> Self {
        self.prior = prior.rule_policy().map(|rule| (rule, prior.weight));
        self
    }
}

impl NetworkPolicy {
    /// The action for sensor `controlled` from entity vectors as an observation holds them (the sensors' first,
    /// `sensor_count` of them, then the visible objects'), with the action probabilities; drawn from this
    /// policy's generator unless deterministic. The network's own distribution, without a prior.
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
        if let Some((rule, _)) = &mut self.prior {
            rule.begin_episode(episode, seed);
        }
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        let history = self.history.as_mut().expect("begin_episode comes first");
        if episode.agent_step() > self.recorded_step {
            history.record(episode);
            self.recorded_step = episode.agent_step();
        }
        self.batch.clear();
        self.batch.push_environment(episode, history, 0..episode.sensors().len());
        let mut probabilities =
            action_probabilities(&self.model, &self.weights, &self.batch, &mut self.scratch, &self.device).0;
        if let Some((rule, weight)) = &mut self.prior {
            self.prior_actions.clear();
            self.prior_actions.resize(actions.len(), Action::Stay);
            rule.act(episode, &mut self.prior_actions);
            for (p, &prior) in probabilities.chunks_exact_mut(Action::COUNT).zip(&self.prior_actions) {
                tilt(p, prior, *weight);
            }
        }
        for (s, action) in actions.iter_mut().enumerate() {
            let p = &probabilities[s * Action::COUNT..(s + 1) * Action::COUNT];
            *action = Action::from_index(choose(p, self.deterministic, &mut self.rng)).expect("5 actions");
        }
    }
}

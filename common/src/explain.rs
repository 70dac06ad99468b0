//! Relation contributions, the paper's section 5 and Fig. 4: for a state, the gradient of KL(uniform ‖ π) with
//! respect to a vector `s` that multiplies each relation vector (g's output for one row, before the segment sum),
//! evaluated at `s = 1`. A positive value means the relation pushes the action distribution away from uniform,
//! towards the action chosen; a negative one pulls it back.
//!
//! [`relation_contributions`] computes them with burn's autodiff (dropout off); [`kl_from_uniform`] evaluates the
//! KL at any `s`, which a test uses to check the gradient against finite differences. [`explain_episode`] plays an
//! episode with the learned policy on every sensor and explains one sensor's relations at chosen steps.

use std::ops::Range;

use burn::module::Module;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor, TensorData};
use serde::Serialize;

use crate::a3c::{NetworkPolicy, PolicyPrior};
use crate::config::ScenarioConfig;
use crate::model::{LayoutMismatch, RelationInput, RelationalNet};
use crate::observe::{ObservationHistory, RelationBatch, relation_pairs};
use crate::policy::Policy;
use crate::sim::{Action, Episode};

/// KL(uniform ‖ softmax(logits)) per row of `[segments, 5]` logits: −ln 5 − mean over actions of log π.
fn kl_per_segment(logits: Tensor<2>) -> Tensor<1> {
    let log_probs = log_softmax(logits, 1);
    log_probs.mean_dim(1).squeeze_dim::<1>(1).neg() - (Action::COUNT as f32).ln()
}

/// KL(uniform ‖ π) of every segment of `batch`, with row `r`'s relation vector scaled by `scale[r]`.
pub fn kl_from_uniform(params: &[f32], batch: &RelationBatch, scale: &[f32]) -> Result<Vec<f32>, LayoutMismatch> {
    assert_eq!(scale.len(), batch.rows(), "one scale value a row");
    let device = Device::flex();
    let model = RelationalNet::new(&device).with_flat(params)?;
    let input = RelationInput::from_batch(batch, &device);
    let scale =
        (!scale.is_empty()).then(|| Tensor::<1>::from_data(TensorData::new(scale.to_vec(), [scale.len()]), &device));
    let output = model.forward_scaled(&input, scale);
    Ok(kl_per_segment(output.logits).try_into_vec_as::<f32>().expect("KL reads back"))
}

/// The contribution of every row of `batch` to its own segment's action distribution: d KL(uniform ‖ π) / d s_row
/// at `s = 1`. Segments do not share rows, so one backward pass of the summed KL gives every row's own gradient.
pub fn relation_contributions(params: &[f32], batch: &RelationBatch) -> Result<Vec<f32>, LayoutMismatch> {
    let device = Device::flex().autodiff();
    Ok(contributions_with(&frozen_autodiff_model(params, &device)?, batch, &device))
}

/// The network on an autodiff device, frozen: no parameter gradients, and dropout off (it is on for autodiff
/// models otherwise).
fn frozen_autodiff_model(params: &[f32], device: &Device) -> Result<RelationalNet, LayoutMismatch> {
    Ok(RelationalNet::new(device).with_flat(params)?.freeze())
}

/// [`relation_contributions`] with a model from [`frozen_autodiff_model`] on `device`.
fn contributions_with(model: &RelationalNet, batch: &RelationBatch, device: &Device) -> Vec<f32> {
    if batch.rows() == 0 {
        return Vec::new();
    }
    let input = RelationInput::from_batch(batch, device);
    let scale = Tensor::<1>::ones([batch.rows()], device).require_grad();
    let output = model.forward_scaled(&input, Some(scale.clone()));
    let gradients = kl_per_segment(output.logits).sum().backward();
    let gradient = scale.grad(&gradients).expect("the scale takes part in the KL");
    gradient.try_into_vec_as::<f32>().expect("contributions read back")
}

/// An entity of the scene: a sensor by index, or an object by id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", content = "index", rename_all = "snake_case")]
pub enum EntityRef {
    /// Sensor `i` of the episode.
    Sensor(usize),
    /// Object with this id.
    Object(u32),
}

/// One relation of the explained sensor and its contribution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RelationContribution {
    /// The relation's first entity.
    pub from: EntityRef,
    /// Its second entity.
    pub to: EntityRef,
    /// Centre of the first entity's box, scene coordinates in [-1, 1].
    pub from_centre: (f64, f64),
    /// Centre of the second entity's box.
    pub to_centre: (f64, f64),
    /// d KL(uniform ‖ π) / d s for this relation at s = 1.
    pub contribution: f32,
}

/// The explanation of one agent step for one sensor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepExplanation {
    /// Agent step of the episode, from 0.
    pub step: u32,
    /// The explained sensor.
    pub sensor: usize,
    /// The policy's action probabilities for that sensor, in [`Action`] order.
    pub action_probabilities: Vec<f32>,
    /// The action taken.
    pub action: String,
    /// Every relation of the sensor's segment, in row order.
    pub relations: Vec<RelationContribution>,
    /// Every sensor's view, `[x0, y0, x1, y1]`, in sensor order.
    pub sensor_views: Vec<[f64; 4]>,
    /// Every visible (present, uncaptured) object's box, `[x0, y0, x1, y1]`.
    pub object_boxes: Vec<[f64; 4]>,
}

/// What can stop an explanation.
#[derive(Debug, thiserror::Error)]
pub enum ExplainError {
    /// The weights do not fit the model.
    #[error(transparent)]
    Layout(#[from] LayoutMismatch),
    /// The sensor index is not in the episode.
    #[error("sensor {sensor} asked for, but episode {seed} has {count} sensors")]
    NoSuchSensor {
        /// Asked for.
        sensor: usize,
        /// The episode seed.
        seed: u64,
        /// Sensors in the episode.
        count: usize,
    },
}

/// Plays episode `seed` of `config` with the learned policy on every sensor (tilted towards `prior`'s rule) and
/// explains `sensor`'s relations at every agent step in `steps` (steps past the episode's end are skipped): the
/// contributions and the probabilities are the network's own, the action the one the policy took.
pub fn explain_episode(
    params: &[f32],
    config: &ScenarioConfig,
    seed: u64,
    steps: Range<u32>,
    sensor: usize,
    (deterministic, prior): (bool, PolicyPrior),
) -> Result<Vec<StepExplanation>, ExplainError> {
    explain_played(params, Episode::new(config, seed), steps, sensor, (deterministic, prior))
}

/// [`explain_episode`] on a given episode (one of replayed tracks, say); its seed seeds the policy.
pub fn explain_played(
    params: &[f32],
    mut episode: Episode,
    steps: Range<u32>,
    sensor: usize,
    (deterministic, prior): (bool, PolicyPrior),
) -> Result<Vec<StepExplanation>, ExplainError> {
    let seed = episode.seed();
    let count = episode.sensors().len();
    if sensor >= count {
        return Err(ExplainError::NoSuchSensor { sensor, seed, count });
    }
    let mut policy = NetworkPolicy::new(params, deterministic)?.with_prior(prior);
    policy.begin_episode(&episode, seed);
    let mut history = ObservationHistory::new(&episode);
    let mut batch = RelationBatch::new();
    let mut actions = vec![Action::Stay; count];
    let device = Device::flex();
    let model = RelationalNet::new(&device).with_flat(params)?;
    let autodiff = Device::flex().autodiff();
    let differentiable = frozen_autodiff_model(params, &autodiff)?;
    let mut explained = Vec::new();
    while !episode.is_done() && episode.agent_step() < steps.end {
        policy.act(&episode, &mut actions);
        let step = episode.agent_step();
        if steps.contains(&step) {
            batch.clear();
            batch.push_environment(&episode, &history, [sensor]);
            let contributions = contributions_with(&differentiable, &batch, &autodiff);
            let centres: Vec<(EntityRef, (f64, f64))> = (0..count)
                .map(|i| (EntityRef::Sensor(i), episode.sensors()[i].view.centre()))
                .chain(episode.visible_objects().map(|o| (EntityRef::Object(o.id), o.bbox.centre())))
                .collect();
            let relations = relation_pairs(count, centres.len() - count)
                .zip(contributions)
                .map(|((i, j), contribution)| RelationContribution {
                    from: centres[i].0,
                    to: centres[j].0,
                    from_centre: centres[i].1,
                    to_centre: centres[j].1,
                    contribution,
                })
                .collect();
            let logits = model.forward(&RelationInput::from_batch(&batch, &device)).logits;
            let action_probabilities =
                burn::tensor::activation::softmax(logits, 1).try_into_vec_as::<f32>().expect("probabilities read back");
            explained.push(StepExplanation {
                step,
                sensor,
                action_probabilities,
                action: format!("{:?}", actions[sensor]).to_lowercase(),
                relations,
                sensor_views: episode.sensors().iter().map(|s| s.view.corners()).collect(),
                object_boxes: episode.visible_objects().map(|o| o.bbox.corners()).collect(),
            });
        }
        episode.step(&actions);
        history.record(&episode);
    }
    Ok(explained)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Span;

    fn scene() -> (Vec<f32>, RelationBatch) {
        let device = Device::flex();
        device.seed(7);
        let params = RelationalNet::new(&device).to_flat();
        let mut config = ScenarioConfig::default();
        config.sensors.count = Span::fixed(2);
        config.objects.count = Span::fixed(5);
        config.objects.initial_fraction = Span::fixed(1.0);
        let episode = Episode::new(&config, 3);
        let history = ObservationHistory::new(&episode);
        let mut batch = RelationBatch::new();
        batch.push_environment(&episode, &history, [0, 1]);
        (params, batch)
    }

    #[test]
    fn contributions_match_finite_differences_of_the_kl() {
        let (params, batch) = scene();
        let contributions = relation_contributions(&params, &batch).unwrap();
        assert_eq!(contributions.len(), batch.rows());
        let ones = vec![1.0f32; batch.rows()];
        let epsilon = 1e-2f32;
        let mut checked = 0;
        for segment in 0..batch.segments() {
            for row in batch.segment_rows(segment).step_by(3) {
                let mut up = ones.clone();
                up[row] += epsilon;
                let mut down = ones.clone();
                down[row] -= epsilon;
                let kl_up = kl_from_uniform(&params, &batch, &up).unwrap()[segment];
                let kl_down = kl_from_uniform(&params, &batch, &down).unwrap()[segment];
                let numeric = (kl_up - kl_down) / (2.0 * epsilon);
                let analytic = contributions[row];
                assert!(
                    (numeric - analytic).abs() <= 0.05 * analytic.abs() + 2e-5,
                    "row {row}: autodiff {analytic:e} against finite differences {numeric:e}"
                );
                checked += 1;
            }
        }
        assert!(checked >= 10, "{checked} rows checked");
        assert!(contributions.iter().any(|c| c.abs() > 1e-6), "contributions are not all zero");
    }

    #[test]
    fn a_row_changes_only_its_own_segment() {
        let (params, batch) = scene();
        let base = kl_from_uniform(&params, &batch, &vec![1.0; batch.rows()]).unwrap();
        let mut scale = vec![1.0; batch.rows()];
        scale[batch.segment_rows(0).start] = 3.0;
        let moved = kl_from_uniform(&params, &batch, &scale).unwrap();
        assert_ne!(moved[0], base[0]);
        assert_eq!(moved[1], base[1]);
    }
}

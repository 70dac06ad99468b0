//! Policies for Python: checkpoint weights, a baseline or checkpoint acting on a scene (`Controller`), and a
//! checkpoint acting on an observation (`NetworkActor`).

use std::sync::Arc;

use numpy::{PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use vsn_artifacts::checkpoint::{CheckpointError, load_weights, recorded_training};
use vsn_common::a3c::{NetworkPolicy, PolicyPrior};
use vsn_common::config::Prior;
use vsn_common::eval::policy_seed;
use vsn_common::observe::{ENTITY_DIM, EntityVector};
use vsn_common::policy::Policy;
use vsn_common::registry::{PolicyName, resolve_policies};
use vsn_common::sim::Action;

use crate::*;

/// Flat weights of a checkpoint.
#[pyclass(module = "vsn_rl._native", frozen)]
pub(crate) struct Weights {
    pub(crate) flat: Arc<Vec<f32>>,
    /// The prior rule the run was trained with (its config.toml's), which the policy acts with on scenes.
    pub(crate) prior: PolicyPrior,
}

#[pymethods]
impl Weights {
    /// The weights of a checkpoint file, or of the newest valid checkpoint of a run dir, with the prior rule
    /// its run was trained with (none where the checkpoint is not in a run dir).
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        let refused = |error: CheckpointError| PyValueError::new_err(format!("{error:#}"));
        let flat = load_weights(&path).map_err(refused)?;
        let prior = recorded_training(&path).map_err(refused)?.map_or(PolicyPrior::NONE, |t| PolicyPrior::of(&t));
        Ok(Self { flat: Arc::new(flat), prior })
    }

    /// The prior rule the policy acts with on scenes: `none`, `greedy` or `planner`.
    #[getter]
    fn prior(&self) -> &'static str {
        match self.prior.rule {
            Prior::None => "none",
            Prior::Greedy => "greedy",
            Prior::Planner => "planner",
        }
    }

    /// Parameters held.
    fn __len__(&self) -> usize {
        self.flat.len()
    }
}

/// A baseline or a checkpoint's policy controlling every sensor of a scene, as `learner eval` runs it.
#[pyclass(module = "vsn_rl._native", unsendable)]
pub(crate) struct Controller {
    pub(crate) policy: Box<dyn Policy>,
    /// The scene episode it last began (scene identity and episode count).
    pub(crate) begun: Option<(usize, u64)>,
    pub(crate) actions: Vec<Action>,
}

#[pymethods]
impl Controller {
    /// A baseline by name (`random`, `random-no-stay`, `lawn-mower`, `greedy`) or a learned policy
    /// (`rl-deterministic`, `rl-stochastic`, with `weights`).
    #[new]
    #[pyo3(signature = (name, weights=None))]
    fn new(name: &str, weights: Option<&Weights>) -> PyResult<Self> {
        let name: PolicyName = name.parse().map_err(|error| PyValueError::new_err(format!("{error}")))?;
        let prior = weights.map_or(PolicyPrior::NONE, |w| w.prior);
        let policy = resolve_policies(&[name], weights.map(|w| w.flat.clone()), prior)
            .map_err(|error| PyValueError::new_err(format!("{error:#}")))?
            .remove(0);
        Ok(Self { policy: (policy.factory)(), begun: None, actions: Vec::new() })
    }

    /// The actions of every sensor of `scene` now; a new episode of the scene begins the policy's episode first
    /// (its randomness seeded from the episode's seed, as in `learner eval`).
    fn act(&mut self, scene: &Scene) -> Vec<i64> {
        let key = (std::ptr::from_ref(scene) as usize, scene.state.episodes);
        if self.begun != Some(key) {
            self.policy.begin_episode(&scene.state.episode, policy_seed(scene.state.seed));
            self.begun = Some(key);
        }
        self.actions.clear();
        self.actions.resize(scene.state.episode.sensors().len(), Action::Stay);
        self.policy.act(&scene.state.episode, &mut self.actions);
        self.actions.iter().map(|a| a.index() as i64).collect()
    }
}

/// A checkpoint's policy acting on observations: the padded entity vectors, their mask and the controlled
/// sensor's index.
#[pyclass(module = "vsn_rl._native", unsendable)]
pub(crate) struct NetworkActor {
    pub(crate) policy: NetworkPolicy,
    pub(crate) entities: Vec<EntityVector>,
}

#[pymethods]
impl NetworkActor {
    /// The policy of `weights`: the most likely action when `deterministic`, else a draw seeded by `seed`.
    #[new]
    #[pyo3(signature = (weights, deterministic=true, seed=0))]
    fn new(weights: &Weights, deterministic: bool, seed: u64) -> PyResult<Self> {
        let mut policy =
            NetworkPolicy::new(&weights.flat, deterministic).map_err(|e| PyValueError::new_err(e.to_string()))?;
        policy.reseed(seed);
        Ok(Self { policy, entities: Vec::new() })
    }

    /// The action of sensor `sensor` and the five action probabilities. Sensors are the rows whose newest frame
    /// has the sensor type (1), and come first.
    fn act(
        &mut self,
        entities: PyReadonlyArray2<'_, f32>,
        mask: PyReadonlyArray1<'_, i8>,
        sensor: usize,
    ) -> PyResult<(i64, Vec<f32>)> {
        let (entities, mask) = (entities.as_array(), mask.as_array());
        if entities.ncols() != ENTITY_DIM || entities.nrows() != mask.len() {
            return Err(PyValueError::new_err(format!(
                "entities of shape {:?} and a mask of {} do not match [rows × {ENTITY_DIM}] and [rows]",
                entities.shape(),
                mask.len()
            )));
        }
        self.entities.clear();
        for (row, &present) in entities.rows().into_iter().zip(mask.iter()) {
            if present != 0 {
                let mut vector = [0.0; ENTITY_DIM];
                vector.iter_mut().zip(row.iter()).for_each(|(v, x)| *v = *x);
                self.entities.push(vector);
            }
        }
        let sensors = self.entities.iter().take_while(|e| e[ENTITY_DIM - 1] == 1.0).count();
        if sensor >= sensors {
            return Err(PyValueError::new_err(format!("sensor {sensor} of an observation of {sensors} sensors")));
        }
        let (action, probabilities) = self.policy.act_on_entities(&self.entities, sensors, sensor);
        Ok((action.index() as i64, probabilities.to_vec()))
    }
}

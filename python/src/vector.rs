//! Many scenes stepped together in Rust on every core without the GIL, and the Rust rate of that step.

use numpy::ndarray::Array2;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, ToPyArray};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rayon::prelude::*;
use vsn_common::eval::policy_seed;
use vsn_common::observe::ENTITY_DIM;
use vsn_common::sim::Action;

use crate::*;

/// Many scenes of a scenario, stepped together in Rust on every core without holding the GIL; each resets to
/// its next episode when one ends (scene `i` plays seeds `seed + i`, `seed + i + n`, …).
#[pyclass(module = "vsn_rl._native", unsendable)]
pub(crate) struct VectorScenes {
    pub(crate) scenes: Vec<SceneState>,
    pub(crate) seed: u64,
    /// Draws `sample_actions`.
    pub(crate) rng: rand_pcg::Pcg64Mcg,
}

/// What one vector step leaves per scene: the team reward, each sensor's share, whether the episode ended, and
/// its captured and appeared counts when it did.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StepResult {
    pub(crate) team: u32,
    pub(crate) done: bool,
    pub(crate) captured: u32,
    pub(crate) appeared: u32,
}

/// A vector step's arrays.
type VectorStep<'py> = (
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<i8>>,
    Bound<'py, PyArray2<i8>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray2<u32>>,
);

/// Where one vector step writes, scene by scene: the observation and reward arrays, `n` scenes long.
pub(crate) struct StepOut<'a> {
    pub(crate) entities: &'a mut [f32],
    pub(crate) mask: &'a mut [i8],
    pub(crate) sensors: &'a mut [i8],
    pub(crate) rewards: &'a mut [f32],
    pub(crate) results: &'a mut [StepResult],
}

impl StepOut<'_> {
    /// Steps every scene with its actions (when given) and writes what it observes now, in one parallel pass;
    /// every element of the arrays is written, so they may come uninitialised or from an earlier step.
    pub(crate) fn fill(self, scenes: &mut [SceneState], actions: Option<&[Action]>, seed: u64) {
        let n = scenes.len();
        let padding = scenes[0].padding;
        self.entities
            .par_chunks_mut(padding.entities * ENTITY_DIM)
            .zip(self.mask.par_chunks_mut(padding.entities))
            .zip(self.sensors.par_chunks_mut(padding.sensors))
            .zip(self.rewards.par_chunks_mut(padding.sensors))
            .zip(self.results.par_iter_mut())
            .zip(scenes.par_iter_mut())
            .enumerate()
            .for_each(|(i, (((((entities, mask), sensors), rewards), result), scene))| {
                *result = StepResult::default();
                rewards.fill(0.0);
                if let Some(actions) = actions {
                    let next_seed = seed + i as u64 + n as u64 * scene.episodes;
                    let own = &actions[i * padding.sensors..(i + 1) * padding.sensors];
                    *result = step_scene(scene, own, rewards, next_seed);
                }
                scene.write_observation(entities, mask);
                let active = scene.episode.sensors().len();
                sensors[..active].fill(1);
                sensors[active..].fill(0);
            });
    }
}

/// A vector step's arrays, made by numpy (its allocator, no capsule per array) and written in place.
pub(crate) struct StepArrays<'py> {
    pub(crate) entities: Bound<'py, PyArray3<f32>>,
    pub(crate) mask: Bound<'py, PyArray2<i8>>,
    pub(crate) sensors: Bound<'py, PyArray2<i8>>,
    pub(crate) rewards: Bound<'py, PyArray2<f32>>,
}

impl<'py> StepArrays<'py> {
    pub(crate) fn new(py: Python<'py>, n: usize, padding: Padding) -> Self {
        Self {
            entities: PyArray3::zeros(py, [n, padding.entities, ENTITY_DIM], false),
            mask: PyArray2::zeros(py, [n, padding.entities], false),
            sensors: PyArray2::zeros(py, [n, padding.sensors], false),
            rewards: PyArray2::zeros(py, [n, padding.sensors], false),
        }
    }

    /// Fills the arrays (see [`StepOut::fill`]) without holding the GIL, and returns them with the per-scene
    /// results.
    pub(crate) fn fill(
        self,
        py: Python<'py>,
        scenes: &mut [SceneState],
        actions: Option<&[Action]>,
        seed: u64,
    ) -> VectorStep<'py> {
        let n = scenes.len();
        let mut results = vec![StepResult::default(); n];
        {
            let (mut entities, mut mask) = (self.entities.readwrite(), self.mask.readwrite());
            let (mut sensors, mut rewards) = (self.sensors.readwrite(), self.rewards.readwrite());
            let out = StepOut {
                entities: entities.as_slice_mut().expect("a new array is contiguous"),
                mask: mask.as_slice_mut().expect("a new array is contiguous"),
                sensors: sensors.as_slice_mut().expect("a new array is contiguous"),
                rewards: rewards.as_slice_mut().expect("a new array is contiguous"),
                results: &mut results,
            };
            py.detach(|| out.fill(scenes, actions, seed));
        }
        let team = PyArray1::from_iter(py, results.iter().map(|r| r.team as f32));
        let done = PyArray1::from_iter(py, results.iter().map(|r| r.done));
        let counts: Vec<u32> = results.iter().flat_map(|r| [r.captured, r.appeared]).collect();
        let counts = Array2::from_shape_vec((n, 2), counts).expect("shape").to_pyarray(py);
        (self.entities, self.mask, self.sensors, self.rewards, team, done, counts)
    }
}

/// Steps `scene` with `actions` (one per padded sensor slot; slots beyond its sensors ignored), writes each
/// sensor's reward into `rewards` (zeroed by the caller), and resets to `next_seed` when the episode ends.
pub(crate) fn step_scene(
    scene: &mut SceneState,
    actions: &[Action],
    rewards: &mut [f32],
    next_seed: u64,
) -> StepResult {
    let sensors = scene.episode.sensors().len();
    scene.actions.clear();
    scene.actions.extend_from_slice(&actions[..sensors]);
    let team = scene.step();
    for (reward, &own) in rewards.iter_mut().zip(scene.episode.sensor_rewards()) {
        *reward = own as f32;
    }
    let mut result = StepResult { team, ..StepResult::default() };
    if scene.episode.is_done() {
        result =
            StepResult { done: true, captured: scene.episode.captured(), appeared: scene.episode.appeared(), ..result };
        scene.reset(next_seed);
    }
    result
}

#[pymethods]
impl VectorScenes {
    /// `n` scenes of `config` (TOML text; the calibrated defaults when `None`).
    #[new]
    #[pyo3(signature = (n, config=None, seed=1))]
    fn new(n: usize, config: Option<&str>, seed: u64) -> PyResult<Self> {
        if !(1..=4096).contains(&n) {
            return Err(PyValueError::new_err(format!("{n} scenes: give 1 to 4096")));
        }
        let config = scenario(config)?;
        let scenes = (0..n as u64).map(|i| SceneState::new(config.clone(), seed + i)).collect();
        let rng = rand::SeedableRng::seed_from_u64(policy_seed(seed));
        Ok(Self { scenes, seed, rng })
    }

    /// Scenes.
    fn __len__(&self) -> usize {
        self.scenes.len()
    }

    /// The most sensors, entities (rows of an observation) of the scenario.
    #[getter]
    fn shape(&self) -> (usize, usize) {
        let padding = self.scenes[0].padding;
        (padding.sensors, padding.entities)
    }

    /// Uniform random actions `[n × max_sensors]`, drawn in Rust from the scenes' own generator (seeded from
    /// their seed): what `action_space.sample()` is to a Gymnasium env, without numpy's per-call cost.
    fn sample_actions<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        use rand::RngExt;
        let (n, sensors) = (self.scenes.len(), self.scenes[0].padding.sensors);
        let actions = PyArray2::<i64>::zeros(py, [n, sensors], false);
        {
            let mut view = actions.readwrite();
            for action in view.as_slice_mut().expect("a new array is contiguous") {
                *action = self.rng.random_range(0..Action::COUNT as i64);
            }
        }
        actions
    }

    /// The observation arrays now, as `step` returns them with no rewards.
    fn observe<'py>(&mut self, py: Python<'py>) -> VectorStep<'py> {
        let (n, padding) = (self.scenes.len(), self.scenes[0].padding);
        StepArrays::new(py, n, padding).fill(py, &mut self.scenes, None, self.seed)
    }

    /// One agent step of every scene with `actions` `[n × max_sensors]` (slots beyond a scene's sensors are
    /// ignored). Returns `(entities [n × max_entities × 20], mask [n × max_entities], sensor_mask
    /// [n × max_sensors], sensor_rewards [n × max_sensors], team_rewards [n], done [n], counts [n × 2])`;
    /// `counts` holds the captured and appeared objects of an episode that ended (then the scene has reset).
    fn step<'py>(&mut self, py: Python<'py>, actions: PyReadonlyArray2<'_, i64>) -> PyResult<VectorStep<'py>> {
        let n = self.scenes.len();
        let padding = self.scenes[0].padding;
        let view = actions.as_array();
        if view.shape() != [n, padding.sensors] {
            return Err(PyValueError::new_err(format!(
                "actions of shape {:?}, expected [{n}, {}]",
                view.shape(),
                padding.sensors
            )));
        }
        let mut parsed = Vec::with_capacity(n * padding.sensors);
        for (index, &value) in view.iter().enumerate() {
            let at = (index / padding.sensors, index % padding.sensors);
            parsed.push(parse_action(value, format_args!("at {at:?}"))?);
        }
        Ok(StepArrays::new(py, n, padding).fill(py, &mut self.scenes, Some(&parsed), self.seed))
    }
}

/// The Rust rate of the vector step's work (random actions drawn in Rust, stepping, observations written) over
/// `steps` steps of `n` scenes: `(env steps, seconds)`. What `VectorScenes.step` adds to it is the Python cost.
#[pyfunction]
#[pyo3(signature = (n, steps, config=None, seed=1))]
pub(crate) fn rust_step_rate(
    py: Python<'_>,
    n: usize,
    steps: u64,
    config: Option<&str>,
    seed: u64,
) -> PyResult<(u64, f64)> {
    if !(1..=4096).contains(&n) {
        return Err(PyValueError::new_err(format!("{n} scenes: give 1 to 4096")));
    }
    let config = scenario(config)?;
    Ok(py.detach(move || {
        use rand::{RngExt, SeedableRng};
        let mut scenes: Vec<SceneState> = (0..n as u64).map(|i| SceneState::new(config.clone(), seed + i)).collect();
        let padding = scenes[0].padding;
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let mut entities = vec![0.0; n * padding.entities * ENTITY_DIM];
        let (mut mask, mut sensors) = (vec![0; n * padding.entities], vec![0; n * padding.sensors]);
        let (mut rewards, mut results) = (vec![0.0; n * padding.sensors], vec![StepResult::default(); n]);
        let started = std::time::Instant::now();
        for _ in 0..steps {
            let actions: Vec<Action> =
                (0..n * padding.sensors).map(|_| Action::ALL[rng.random_range(0..Action::COUNT)]).collect();
            let out = StepOut {
                entities: &mut entities,
                mask: &mut mask,
                sensors: &mut sensors,
                rewards: &mut rewards,
                results: &mut results,
            };
            out.fill(&mut scenes, Some(&actions), seed);
        }
        (steps * n as u64, started.elapsed().as_secs_f64())
    }))
}

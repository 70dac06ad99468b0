//! `vsn_rl._native`: the simulator, the observation encoding, the baselines and trained policies of `vsn-common`
//! for Python, with numpy arrays. The Python package (`pysrc/vsn_rl`) builds the PettingZoo and Gymnasium
//! environments on these classes; nothing here is Python-specific beyond the conversions.
//!
//! - [`Scene`]: one episode at a time, stepped with one action per sensor, observed as padded entity vectors
//!   (and, on request, the relation rows the network takes).
//! - [`Controller`]: a baseline or a checkpoint's policy acting on a scene, as `learner eval` runs them.
//! - [`NetworkActor`]: a checkpoint's policy acting on an observation.
//! - [`VectorScenes`]: many scenes stepped in Rust, on every core, without the GIL.
//! - [`evaluate`]: `learner eval`'s summary of policies on seeds.

use std::sync::Arc;

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, ToPyArray};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;
use vsn_artifacts::checkpoint::load_weights;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::NetworkPolicy;
use vsn_common::config::RunConfig;
use vsn_common::eval::policy_seed;
use vsn_common::observe::{ENTITY_DIM, EntityVector, ObservationHistory, RELATION_DIM, RelationBatch, relation_count};
use vsn_common::policy::Policy;
use vsn_common::registry::{PolicyName, evaluate_on_pool, resolve_policies};
use vsn_common::sim::{Action, Episode};

/// A scenario from TOML text: a scenario's keys, or a run config's `[scenario]` table; the calibrated defaults
/// when `None`.
fn scenario(config: Option<&str>) -> PyResult<ScenarioConfig> {
    let Some(text) = config else { return Ok(ScenarioConfig::default()) };
    match ScenarioConfig::from_toml_str(text) {
        Ok(scenario) => Ok(scenario),
        Err(error) => match RunConfig::from_toml_str(text) {
            Ok(run) if text.contains("[scenario") => Ok(run.scenario),
            _ => Err(PyValueError::new_err(format!("invalid scenario config: {error}"))),
        },
    }
}

/// The action of index `value`, or the error naming it and where it was (`of sensor 2`, `at (0, 1)`).
fn parse_action(value: i64, at: impl std::fmt::Display) -> PyResult<Action> {
    usize::try_from(value)
        .ok()
        .and_then(Action::from_index)
        .ok_or_else(|| PyValueError::new_err(format!("action {value} {at} is not one of 0..{}", Action::COUNT)))
}

/// The actions of `values`, one per sensor of `episode`, or the error naming the bad one.
fn actions_of(values: impl IntoIterator<Item = i64>, episode: &Episode, out: &mut Vec<Action>) -> PyResult<()> {
    out.clear();
    for (sensor, value) in values.into_iter().enumerate() {
        out.push(parse_action(value, format_args!("of sensor {sensor}"))?);
    }
    if out.len() != episode.sensors().len() {
        return Err(PyValueError::new_err(format!(
            "{} actions for an episode of {} sensors",
            out.len(),
            episode.sensors().len()
        )));
    }
    Ok(())
}

/// The sizes every observation of a scenario is padded to.
#[derive(Debug, Clone, Copy)]
struct Padding {
    sensors: usize,
    entities: usize,
    relations: usize,
}

impl Padding {
    fn of(config: &ScenarioConfig) -> Self {
        let sensors = config.sensors.count.max as usize;
        let objects = config.objects.count.max as usize;
        Self { sensors, entities: sensors + objects, relations: relation_count(sensors, objects) }
    }
}

/// Padded rows and their mask (1 for a real row).
type Masked<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<i8>>);

/// One episode of a scenario and its observation history.
struct SceneState {
    config: ScenarioConfig,
    padding: Padding,
    episode: Episode,
    history: ObservationHistory,
    seed: u64,
    /// Episodes begun, so that controllers know when a new one starts.
    episodes: u64,
    actions: Vec<Action>,
}

impl SceneState {
    fn new(config: ScenarioConfig, seed: u64) -> Self {
        let episode = Episode::new(&config, seed);
        let history = ObservationHistory::new(&episode);
        Self { padding: Padding::of(&config), config, episode, history, seed, episodes: 1, actions: Vec::new() }
    }

    fn reset(&mut self, seed: u64) {
        self.episode = Episode::new(&self.config, seed);
        self.history.reset(&self.episode);
        self.seed = seed;
        self.episodes += 1;
    }

    /// Steps with `self.actions`; the team reward.
    fn step(&mut self) -> u32 {
        let reward = self.episode.step(&self.actions);
        self.history.record(&self.episode);
        reward
    }

    /// The entity vectors, sensors first, then the visible objects (the network's order).
    fn entities(&self) -> impl Iterator<Item = &EntityVector> + '_ {
        let sensors = (0..self.episode.sensors().len()).map(|i| self.history.sensor(i));
        sensors.chain(self.episode.visible_objects().map(|o| self.history.object(o.id)))
    }

    /// Writes the padded entity vectors and their mask into `entities` and `mask`.
    fn write_observation(&self, entities: &mut [f32], mask: &mut [i8]) {
        entities.fill(0.0);
        mask.fill(0);
        for (row, vector) in self.entities().take(self.padding.entities).enumerate() {
            entities[row * ENTITY_DIM..(row + 1) * ENTITY_DIM].copy_from_slice(vector);
            mask[row] = 1;
        }
    }
}

/// One episode at a time of a scenario: reset with a seed, step with one action per sensor (0 stay, 1 up,
/// 2 down, 3 left, 4 right), observe.
#[pyclass(module = "vsn_rl._native", unsendable)]
struct Scene {
    state: SceneState,
    batch: RelationBatch,
}

#[pymethods]
impl Scene {
    /// A scene of `config` (TOML text; the calibrated defaults when `None`), at the episode of seed 1.
    #[new]
    #[pyo3(signature = (config=None))]
    fn new(config: Option<&str>) -> PyResult<Self> {
        Ok(Self { state: SceneState::new(scenario(config)?, 1), batch: RelationBatch::new() })
    }

    /// Starts the episode of `seed`.
    fn reset(&mut self, seed: u64) {
        self.state.reset(seed);
    }

    /// One agent step: returns the team reward (first captures) and each sensor's own share of it.
    fn step(&mut self, actions: Vec<i64>) -> PyResult<(u32, Vec<u32>)> {
        if self.state.episode.is_done() {
            return Err(PyRuntimeError::new_err("the episode is over: reset first"));
        }
        let mut parsed = std::mem::take(&mut self.state.actions);
        let checked = actions_of(actions, &self.state.episode, &mut parsed);
        self.state.actions = parsed;
        checked?;
        let team = self.state.step();
        Ok((team, self.state.episode.sensor_rewards().to_vec()))
    }

    /// The padded entity vectors `[max_entities × 20]` (sensors first, then visible objects, each its last 4
    /// frames) and their mask `[max_entities]` (1 for a real entity).
    fn observation<'py>(&self, py: Python<'py>) -> Masked<'py> {
        let padding = self.state.padding;
        let mut entities = vec![0.0; padding.entities * ENTITY_DIM];
        let mut mask = vec![0; padding.entities];
        self.state.write_observation(&mut entities, &mut mask);
        let entities = Array2::from_shape_vec((padding.entities, ENTITY_DIM), entities).expect("padded shape");
        (entities.into_pyarray(py), Array1::from_vec(mask).into_pyarray(py))
    }

    /// The relation rows of sensor `sensor` exactly as the network takes them, padded: `[max_relations × 60]`
    /// and the mask `[max_relations]`.
    fn relations<'py>(&mut self, py: Python<'py>, sensor: usize) -> PyResult<Masked<'py>> {
        let sensors = self.state.episode.sensors().len();
        if sensor >= sensors {
            return Err(PyValueError::new_err(format!("sensor {sensor} of an episode of {sensors}")));
        }
        self.batch.clear();
        self.batch.push_environment(&self.state.episode, &self.state.history, [sensor]);
        let rows = self.batch.rows();
        let padded = self.state.padding.relations.max(rows);
        let mut features = self.batch.features().to_vec();
        features.resize(padded * RELATION_DIM, 0.0);
        let mut mask = vec![1i8; rows];
        mask.resize(padded, 0);
        let features = Array2::from_shape_vec((padded, RELATION_DIM), features).expect("padded shape");
        Ok((features.into_pyarray(py), Array1::from_vec(mask).into_pyarray(py)))
    }

    /// The scene drawn as `learner render` draws it: `[height × width × 3]` RGB bytes.
    #[pyo3(signature = (size=400))]
    fn render<'py>(&self, py: Python<'py>, size: u32) -> PyResult<Bound<'py, PyArray3<u8>>> {
        if !(16..=4096).contains(&size) {
            return Err(PyValueError::new_err(format!("size {size} is not within 16..=4096")));
        }
        let mut canvas = vsn_artifacts::draw::Canvas::new(size);
        canvas.draw_scene(&self.state.episode);
        let (width, height) = canvas.dimensions();
        let pixels = Array3::from_shape_vec((height as usize, width as usize, 3), canvas.rgb()).expect("RGB frame");
        Ok(pixels.into_pyarray(py))
    }

    /// Sensors of this episode.
    #[getter]
    fn sensors(&self) -> usize {
        self.state.episode.sensors().len()
    }

    /// The most sensors an episode of the scenario has.
    #[getter]
    fn max_sensors(&self) -> usize {
        self.state.padding.sensors
    }

    /// The rows of an observation: the most sensors and objects together.
    #[getter]
    fn max_entities(&self) -> usize {
        self.state.padding.entities
    }

    /// The rows of a relation observation.
    #[getter]
    fn max_relations(&self) -> usize {
        self.state.padding.relations
    }

    /// Whether the episode has ended (its length is hidden from the sensors).
    #[getter]
    fn done(&self) -> bool {
        self.state.episode.is_done()
    }

    /// Objects captured so far.
    #[getter]
    fn captured(&self) -> u32 {
        self.state.episode.captured()
    }

    /// Objects that appeared so far.
    #[getter]
    fn appeared(&self) -> u32 {
        self.state.episode.appeared()
    }

    /// Agent steps taken.
    #[getter]
    fn agent_step(&self) -> u32 {
        self.state.episode.agent_step()
    }

    /// The episode's seed.
    #[getter]
    fn seed(&self) -> u64 {
        self.state.seed
    }

    /// Episodes begun on this scene (grows with every reset).
    #[getter]
    fn episodes(&self) -> u64 {
        self.state.episodes
    }
}

/// Flat weights of a checkpoint.
#[pyclass(module = "vsn_rl._native", frozen)]
struct Weights {
    flat: Arc<Vec<f32>>,
}

#[pymethods]
impl Weights {
    /// The weights of a checkpoint file, or of the newest valid checkpoint of a run dir.
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        let flat = load_weights(&path).map_err(|error| PyValueError::new_err(format!("{error:#}")))?;
        Ok(Self { flat: Arc::new(flat) })
    }

    /// Parameters held.
    fn __len__(&self) -> usize {
        self.flat.len()
    }
}

/// A baseline or a checkpoint's policy controlling every sensor of a scene, as `learner eval` runs it.
#[pyclass(module = "vsn_rl._native", unsendable)]
struct Controller {
    policy: Box<dyn Policy>,
    /// The scene episode it last began (scene identity and episode count).
    begun: Option<(usize, u64)>,
    actions: Vec<Action>,
}

#[pymethods]
impl Controller {
    /// A baseline by name (`random`, `random-no-stay`, `lawn-mower`, `greedy`) or a learned policy
    /// (`rl-deterministic`, `rl-stochastic`, with `weights`).
    #[new]
    #[pyo3(signature = (name, weights=None))]
    fn new(name: &str, weights: Option<&Weights>) -> PyResult<Self> {
        let name: PolicyName = name.parse().map_err(|error| PyValueError::new_err(format!("{error}")))?;
        let policy = resolve_policies(&[name], weights.map(|w| w.flat.clone()))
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
struct NetworkActor {
    policy: NetworkPolicy,
    entities: Vec<EntityVector>,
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

/// Many scenes of a scenario, stepped together in Rust on every core without holding the GIL; each resets to
/// its next episode when one ends (scene `i` plays seeds `seed + i`, `seed + i + n`, …).
#[pyclass(module = "vsn_rl._native", unsendable)]
struct VectorScenes {
    scenes: Vec<SceneState>,
    seed: u64,
    /// Draws `sample_actions`.
    rng: rand_pcg::Pcg64Mcg,
}

/// What one vector step leaves per scene: the team reward, each sensor's share, whether the episode ended, and
/// its captured and appeared counts when it did.
#[derive(Debug, Clone, Copy, Default)]
struct StepResult {
    team: u32,
    done: bool,
    captured: u32,
    appeared: u32,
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
struct StepOut<'a> {
    entities: &'a mut [f32],
    mask: &'a mut [i8],
    sensors: &'a mut [i8],
    rewards: &'a mut [f32],
    results: &'a mut [StepResult],
}

impl StepOut<'_> {
    /// Steps every scene with its actions (when given) and writes what it observes now, in one parallel pass;
    /// every element of the arrays is written, so they may come uninitialised or from an earlier step.
    fn fill(self, scenes: &mut [SceneState], actions: Option<&[Action]>, seed: u64) {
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
struct StepArrays<'py> {
    entities: Bound<'py, PyArray3<f32>>,
    mask: Bound<'py, PyArray2<i8>>,
    sensors: Bound<'py, PyArray2<i8>>,
    rewards: Bound<'py, PyArray2<f32>>,
}

impl<'py> StepArrays<'py> {
    fn new(py: Python<'py>, n: usize, padding: Padding) -> Self {
        Self {
            entities: PyArray3::zeros(py, [n, padding.entities, ENTITY_DIM], false),
            mask: PyArray2::zeros(py, [n, padding.entities], false),
            sensors: PyArray2::zeros(py, [n, padding.sensors], false),
            rewards: PyArray2::zeros(py, [n, padding.sensors], false),
        }
    }

    /// Fills the arrays (see [`StepOut::fill`]) without holding the GIL, and returns them with the per-scene
    /// results.
    fn fill(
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
fn step_scene(scene: &mut SceneState, actions: &[Action], rewards: &mut [f32], next_seed: u64) -> StepResult {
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
fn rust_step_rate(py: Python<'_>, n: usize, steps: u64, config: Option<&str>, seed: u64) -> PyResult<(u64, f64)> {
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

/// `learner eval --json`'s summaries of the policies `names` (with `weights` for the learned ones) on `seeds`,
/// as JSON text.
#[pyfunction]
#[pyo3(signature = (names, seeds, weights=None, config=None))]
fn evaluate(
    py: Python<'_>,
    names: Vec<String>,
    seeds: Vec<u64>,
    weights: Option<&Weights>,
    config: Option<&str>,
) -> PyResult<String> {
    let config = scenario(config)?;
    let names = names
        .iter()
        .map(|name| name.parse::<PolicyName>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|error| PyValueError::new_err(format!("{error}")))?;
    let policies = resolve_policies(&names, weights.map(|w| w.flat.clone()))
        .map_err(|error| PyValueError::new_err(format!("{error:#}")))?;
    let summaries = py
        .detach(|| evaluate_on_pool(&config, &policies, &seeds, None, None))
        .map_err(|error| PyRuntimeError::new_err(format!("{error:#}")))?;
    serde_json::to_string(&summaries).map_err(|error| PyRuntimeError::new_err(error.to_string()))
}

/// The module.
#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<Scene>()?;
    module.add_class::<Weights>()?;
    module.add_class::<Controller>()?;
    module.add_class::<NetworkActor>()?;
    module.add_class::<VectorScenes>()?;
    module.add_function(wrap_pyfunction!(rust_step_rate, module)?)?;
    module.add_function(wrap_pyfunction!(evaluate, module)?)?;
    module.add("ENTITY_DIM", ENTITY_DIM)?;
    module.add("RELATION_DIM", RELATION_DIM)?;
    module.add("ACTIONS", Action::COUNT)?;
    // The baselines as the Rust registry names them, in Table 1's order, so that Python lists none of its own.
    let baselines: Vec<&str> = vsn_common::policy::Baseline::ALL.iter().map(|b| b.name()).collect();
    module.add("BASELINES", baselines)?;
    Ok(())
}

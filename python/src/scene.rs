//! One scene for Python: an episode, its observation history, and the padded entity and relation arrays.

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use vsn_common::ScenarioConfig;
use vsn_common::observe::{ENTITY_DIM, EntityVector, ObservationHistory, RELATION_DIM, RelationBatch, relation_count};
use vsn_common::sim::{Action, Episode};

use crate::*;

/// The sizes every observation of a scenario is padded to.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Padding {
    pub(crate) sensors: usize,
    pub(crate) entities: usize,
    pub(crate) relations: usize,
}

impl Padding {
    pub(crate) fn of(config: &ScenarioConfig) -> Self {
        let sensors = config.sensors.count.max as usize;
        let objects = config.objects.count.max as usize;
        Self { sensors, entities: sensors + objects, relations: relation_count(sensors, objects) }
    }
}

/// Padded rows and their mask (1 for a real row).
type Masked<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<i8>>);

/// One episode of a scenario and its observation history.
pub(crate) struct SceneState {
    pub(crate) config: ScenarioConfig,
    pub(crate) padding: Padding,
    pub(crate) episode: Episode,
    pub(crate) history: ObservationHistory,
    pub(crate) seed: u64,
    /// Episodes begun, so that controllers know when a new one starts.
    pub(crate) episodes: u64,
    pub(crate) actions: Vec<Action>,
}

impl SceneState {
    pub(crate) fn new(config: ScenarioConfig, seed: u64) -> Self {
        let episode = Episode::new(&config, seed);
        let history = ObservationHistory::new(&episode);
        Self { padding: Padding::of(&config), config, episode, history, seed, episodes: 1, actions: Vec::new() }
    }

    pub(crate) fn reset(&mut self, seed: u64) {
        self.episode = Episode::new(&self.config, seed);
        self.history.reset(&self.episode);
        self.seed = seed;
        self.episodes += 1;
    }

    /// Steps with `self.actions`; the team reward.
    pub(crate) fn step(&mut self) -> u32 {
        let reward = self.episode.step(&self.actions);
        self.history.record(&self.episode);
        reward
    }

    /// The entity vectors, sensors first, then the visible objects (the network's order).
    pub(crate) fn entities(&self) -> impl Iterator<Item = &EntityVector> + '_ {
        let sensors = (0..self.episode.sensors().len()).map(|i| self.history.sensor(i));
        sensors.chain(self.episode.visible_objects().map(|o| self.history.object(o.id)))
    }

    /// Writes the padded entity vectors and their mask into `entities` and `mask`.
    pub(crate) fn write_observation(&self, entities: &mut [f32], mask: &mut [i8]) {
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
pub(crate) struct Scene {
    pub(crate) state: SceneState,
    pub(crate) batch: RelationBatch,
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
    /// Each sensor's difference reward for the last step: the captures the team would not have made without its
    /// view (a capture two views made counts for neither).
    #[getter]
    fn difference_rewards(&self) -> Vec<u32> {
        self.state.episode.difference_rewards().to_vec()
    }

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

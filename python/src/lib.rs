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

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::PolicyPrior;
use vsn_common::config::RunConfig;
use vsn_common::observe::{ENTITY_DIM, RELATION_DIM};
use vsn_common::registry::{PolicyName, evaluate_on_pool, resolve_policies};
use vsn_common::sim::{Action, Episode};

mod policies;
mod scene;
mod vector;

use policies::{Controller, NetworkActor, Weights};
use scene::Scene;
pub(crate) use scene::{Padding, SceneState};
use vector::{VectorScenes, rust_step_rate};

/// A scenario from TOML text: a scenario's keys, or a run config's `[scenario]` table; the calibrated defaults
/// when `None`.
pub(crate) fn scenario(config: Option<&str>) -> PyResult<ScenarioConfig> {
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
pub(crate) fn parse_action(value: i64, at: impl std::fmt::Display) -> PyResult<Action> {
    usize::try_from(value)
        .ok()
        .and_then(Action::from_index)
        .ok_or_else(|| PyValueError::new_err(format!("action {value} {at} is not one of 0..{}", Action::COUNT)))
}

/// The actions of `values`, one per sensor of `episode`, or the error naming the bad one.
pub(crate) fn actions_of(
    values: impl IntoIterator<Item = i64>,
    episode: &Episode,
    out: &mut Vec<Action>,
) -> PyResult<()> {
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
    let prior = weights.map_or(PolicyPrior::NONE, |w| w.prior);
    let policies = resolve_policies(&names, weights.map(|w| w.flat.clone()), prior)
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

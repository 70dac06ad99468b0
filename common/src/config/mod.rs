//! Configuration, read from TOML and validated: the scenario the simulator randomises, the A3C training
//! settings, and the run config that joins them. One error type names the file and the field at fault.
//!
//! - [`scenario`]: every randomised range of the scene, with calibrated defaults.
//! - [`traffic`]: the scenario's traffic options (entry zones, platoons, lights, smooth motion, exits).
//! - [`training`]: the A3C settings (rollouts, losses, optimizer choice, learning-rate schedule).
//! - [`run`]: scenario and training together, as a run dir records them and the learner hands them to actors.
//!
//! Every loader refuses unknown keys and keeps defaults for keys left out.

pub mod run;
pub mod scenario;
pub mod traffic;
pub mod training;

use std::path::Path;

use serde::de::DeserializeOwned;
use thiserror::Error;

pub use run::RunConfig;
pub use scenario::{CaptureConfig, EpisodeConfig, ObjectConfig, ScenarioConfig, SensorConfig, Span};
pub use traffic::{LightConfig, TrafficConfig, ZoneConfig};
pub use training::{
    Baseline, BatchLrScaling, BatchStep, Credit, DEFAULT_PRIOR_WEIGHT, KickstartWeighting, LossPhase,
    MAX_ENVS_PER_ACTOR, MomentHorizon, OptimizerKind, Prior, Teacher, TrainingConfig, adascale_gain,
};

/// Why a config was refused. Each variant names the file or the field at fault by its TOML path.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The TOML did not parse, or named an unknown key, or had a value of the wrong type.
    #[error("invalid config {origin}: {message}")]
    Parse {
        /// The file, or "<string>".
        origin: String,
        /// The parser's message, which names the key and line.
        message: String,
    },
    /// A file whose contents parsed but failed validation; the source says which field.
    #[error("invalid config {origin}")]
    Invalid {
        /// The file, or what else the values came from.
        origin: String,
        /// The field at fault.
        #[source]
        source: Box<ConfigError>,
    },
    /// A range whose minimum lies above its maximum.
    #[error("{field}: min {min} is above max {max}")]
    InvertedRange {
        /// The TOML path of the field.
        field: String,
        /// The minimum given.
        min: String,
        /// The maximum given.
        max: String,
    },
    /// A value outside what the field allows.
    #[error("{field}: {value} is out of range: {expected}")]
    OutOfRange {
        /// The TOML path of the field.
        field: String,
        /// The offending value.
        value: String,
        /// What the field allows.
        expected: &'static str,
    },
}

impl ConfigError {
    /// The same error with the fields' paths under `section`, e.g. `sensors.count` → `scenario.sensors.count`.
    pub fn within(self, section: &str) -> Self {
        match self {
            ConfigError::InvertedRange { field, min, max } => {
                ConfigError::InvertedRange { field: format!("{section}.{field}"), min, max }
            }
            ConfigError::OutOfRange { field, value, expected } => {
                ConfigError::OutOfRange { field: format!("{section}.{field}"), value, expected }
            }
            ConfigError::Invalid { origin, source } => {
                ConfigError::Invalid { origin, source: Box::new(source.within(section)) }
            }
            other => other,
        }
    }

    /// A validation error of values that came from `origin` (a file, "the command line").
    pub fn invalid(origin: impl Into<String>, source: ConfigError) -> Self {
        ConfigError::Invalid { origin: origin.into(), source: Box::new(source) }
    }
}

/// The text of a config file.
fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.display().to_string(), source })
}

/// Parses TOML into `T` and validates it. With a `file`, validation errors name it; a string's do not.
fn load<T: DeserializeOwned>(
    text: &str,
    file: Option<&Path>,
    validate: impl FnOnce(&T) -> Result<(), ConfigError>,
) -> Result<T, ConfigError> {
    let origin = file.map_or_else(|| "<string>".to_owned(), |path| path.display().to_string());
    let config: T = toml::from_str(text).map_err(|error| ConfigError::Parse {
        origin: origin.clone(),
        message: error.to_string().trim_end().to_owned(),
    })?;
    match (validate(&config), file) {
        (Ok(()), _) => Ok(config),
        (Err(error), Some(_)) => Err(ConfigError::invalid(origin, error)),
        (Err(error), None) => Err(error),
    }
}

//! The run config: the scenario the actors simulate and the A3C settings, as one TOML file.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{ConfigError, ScenarioConfig, TrainingConfig, load, read};

/// Everything a training run is configured by: the scenario the actors simulate and the A3C settings. A run dir
/// records it as `config.toml`; the learner hands it to every actor that registers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// What the actors simulate, under `[scenario]`.
    pub scenario: ScenarioConfig,
    /// How they compute gradients and how the learner applies them, under `[training]`.
    pub training: TrainingConfig,
}

impl RunConfig {
    /// Parses and validates TOML with `[scenario]` and `[training]` tables.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        load(text, None, Self::validate)
    }

    /// Reads and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        load(&read(path)?, Some(path), Self::validate)
    }

    /// Checks both parts; a scenario field is named under `scenario.`, a training one under `training.`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.scenario.validate().map_err(|error| error.within("scenario"))?;
        self.training.validate()
    }

    /// The config as TOML.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a run config always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_errors_name_the_part() {
        let config = RunConfig::default();
        assert_eq!(RunConfig::from_toml_str(&config.to_toml_string()).unwrap(), config);
        let message = RunConfig::from_toml_str("[scenario.sensors]\ncount = [3, 1]\n").unwrap_err().to_string();
        assert!(message.contains("scenario.sensors.count: min 3 is above max 1"), "{message}");
        let message = RunConfig::from_toml_str("[training]\nlr = -1.0\n").unwrap_err().to_string();
        assert!(message.contains("training.lr: -1"), "{message}");
    }
}

//! The scenario: every randomised range of the simulator, read from TOML, with calibrated defaults.
//!
//! Lengths are fractions of the scene's side (the scene spans 2 units, from -1 to 1, on each axis), so a view
//! width of 0.25 covers a quarter of the scene's width. Sensor speeds are in scene-side fractions per agent step;
//! object speeds in scene-side fractions per simulation tick, so the observation time scale (`ticks_per_step`)
//! sets how far objects move between two decisions.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::traffic::TrafficConfig;
use super::{ConfigError, load, read};

/// An inclusive `[min, max]` range, written in TOML as a two-element array.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[T; 2]", into = "[T; 2]")]
pub struct Span<T: Copy> {
    /// Smallest value drawn.
    pub min: T,
    /// Largest value drawn.
    pub max: T,
}

impl<T: Copy> Span<T> {
    /// A range from `min` to `max`, both included.
    pub const fn new(min: T, max: T) -> Self {
        Self { min, max }
    }

    /// A range holding one value.
    pub const fn fixed(value: T) -> Self {
        Self { min: value, max: value }
    }
}

impl<T: Copy> From<[T; 2]> for Span<T> {
    fn from([min, max]: [T; 2]) -> Self {
        Self { min, max }
    }
}

impl<T: Copy> From<Span<T>> for [T; 2] {
    fn from(span: Span<T>) -> Self {
        [span.min, span.max]
    }
}

/// Everything that is randomised per episode, and the fixed rules of the scene.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// The narrow-view cameras.
    pub sensors: SensorConfig,
    /// The vehicles.
    pub objects: ObjectConfig,
    /// Episode length and observation time scale.
    pub episode: EpisodeConfig,
    /// When an object counts as captured at high resolution.
    pub capture: CaptureConfig,
    /// Traffic as real sites have it (entry zones, platoons, lights, smooth motion, exits); left out, the paper's
    /// scene, unchanged (and not written, so a default scenario's TOML is what it was before the options).
    #[serde(skip_serializing_if = "TrafficConfig::is_default")]
    pub traffic: TrafficConfig,
}

/// Sensor ranges, drawn per episode (count) and per sensor (view size, speed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Number of sensors, drawn uniformly per episode.
    pub count: Span<u32>,
    /// View width as a fraction of the scene's width.
    pub view_width: Span<f64>,
    /// View height as a fraction of the scene's height.
    pub view_height: Span<f64>,
    /// Distance moved per agent step, as a fraction of the scene's side.
    pub speed: Span<f64>,
}

/// Object ranges, drawn per episode (count, share present at the start) and per object (size, speed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectConfig {
    /// Objects that appear during the episode, in all, drawn uniformly per episode.
    pub count: Span<u32>,
    /// Share of those objects present at the start; the rest enter from the borders at uniform random ticks.
    /// At least one object is always present at the start.
    pub initial_fraction: Span<f64>,
    /// Box width as a fraction of the scene's width.
    pub width: Span<f64>,
    /// Box height as a fraction of the scene's height.
    pub height: Span<f64>,
    /// Distance moved per tick while moving, as a fraction of the scene's side.
    pub speed: Span<f64>,
    /// Chance per tick that a moving object stops.
    pub stop_probability: f64,
    /// Chance per tick that a stationary object starts moving.
    pub start_probability: f64,
    /// Chance per tick that a moving object reverses its heading.
    pub reverse_probability: f64,
    /// Largest turn rate, in radians per tick.
    pub max_turn_rate: f64,
    /// Largest change of the turn rate per tick, in radians per tick; the turn rate is a clamped random walk,
    /// which makes turns smooth.
    pub turn_rate_jitter: f64,
}

/// Episode length and time scale, drawn per episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    /// Agent steps until the episode ends; drawn per episode and never shown to the agent.
    pub agent_steps: Span<u32>,
    /// Simulation ticks per agent step: the observation time scale.
    pub ticks_per_step: Span<u32>,
}

/// The capture rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureConfig {
    /// Fraction of an object's box area that must lie inside one sensor view; 1.0 means the whole box.
    pub required_fraction: f64,
}

// The defaults below are the calibrated scenario: with them the paper's baselines land near its Table 1 on 100
// episodes (see README "Calibration").
impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            count: Span::new(1, 5),
            view_width: Span::new(0.1, 0.2),
            view_height: Span::new(0.1, 0.2),
            speed: Span::new(0.04, 0.08),
        }
    }
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            count: Span::new(1, 50),
            initial_fraction: Span::new(0.5, 1.0),
            width: Span::new(0.02, 0.05),
            height: Span::new(0.02, 0.05),
            speed: Span::new(0.002, 0.01),
            stop_probability: 0.1,
            start_probability: 0.04,
            reverse_probability: 0.002,
            max_turn_rate: 0.05,
            turn_rate_jitter: 0.01,
        }
    }
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self { agent_steps: Span::new(100, 200), ticks_per_step: Span::new(1, 3) }
    }
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self { required_fraction: 1.0 }
    }
}

impl ScenarioConfig {
    /// Parses a TOML string and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        load(text, None, Self::validate)
    }

    /// Reads a TOML file and validates it.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        load(&read(path)?, Some(path), Self::validate)
    }

    /// The config as TOML, as a run dir records it.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a scenario config always serialises")
    }

    /// Checks every range and value; the error names the first field at fault.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let s = &self.sensors;
        count_span("sensors.count", s.count)?;
        fraction_span("sensors.view_width", s.view_width)?;
        fraction_span("sensors.view_height", s.view_height)?;
        fraction_span("sensors.speed", s.speed)?;

        let o = &self.objects;
        count_span("objects.count", o.count)?;
        unit_span("objects.initial_fraction", o.initial_fraction)?;
        fraction_span("objects.width", o.width)?;
        fraction_span("objects.height", o.height)?;
        fraction_span("objects.speed", o.speed)?;
        probability("objects.stop_probability", o.stop_probability)?;
        probability("objects.start_probability", o.start_probability)?;
        probability("objects.reverse_probability", o.reverse_probability)?;
        non_negative("objects.max_turn_rate", o.max_turn_rate)?;
        non_negative("objects.turn_rate_jitter", o.turn_rate_jitter)?;

        let e = &self.episode;
        count_span("episode.agent_steps", e.agent_steps)?;
        count_span("episode.ticks_per_step", e.ticks_per_step)?;

        let fraction = self.capture.required_fraction;
        if !(fraction > 0.0 && fraction <= 1.0) {
            return Err(ConfigError::OutOfRange {
                field: "capture.required_fraction".into(),
                value: fraction.to_string(),
                expected: "above 0 and at most 1",
            });
        }
        self.traffic.validate()
    }
}

pub(super) fn ordered<T: Copy + PartialOrd + ToString>(field: &str, span: Span<T>) -> Result<(), ConfigError> {
    if span.min > span.max {
        return Err(ConfigError::InvertedRange {
            field: field.into(),
            min: span.min.to_string(),
            max: span.max.to_string(),
        });
    }
    Ok(())
}

/// A count: at least 1.
pub(super) fn count_span(field: &str, span: Span<u32>) -> Result<(), ConfigError> {
    if span.min < 1 {
        return Err(ConfigError::OutOfRange {
            field: field.into(),
            value: span.min.to_string(),
            expected: "at least 1",
        });
    }
    ordered(field, span)
}

/// A size or a distance: above 0 and at most the scene's side, so a view or box always fits in the scene and no
/// move jumps across it.
pub(super) fn fraction_span(field: &str, span: Span<f64>) -> Result<(), ConfigError> {
    for value in [span.min, span.max] {
        if !(value > 0.0 && value <= 1.0) {
            return Err(ConfigError::OutOfRange {
                field: field.into(),
                value: value.to_string(),
                expected: "above 0 and at most 1 (the scene's side)",
            });
        }
    }
    ordered(field, span)
}

pub(super) fn unit_span(field: &str, span: Span<f64>) -> Result<(), ConfigError> {
    for value in [span.min, span.max] {
        if !(0.0..=1.0).contains(&value) {
            return Err(ConfigError::OutOfRange {
                field: field.into(),
                value: value.to_string(),
                expected: "between 0 and 1",
            });
        }
    }
    ordered(field, span)
}

pub(super) fn probability(field: &str, value: f64) -> Result<(), ConfigError> {
    if !(0.0..=1.0).contains(&value) {
        return Err(ConfigError::OutOfRange {
            field: field.into(),
            value: value.to_string(),
            expected: "a probability between 0 and 1",
        });
    }
    Ok(())
}

pub(super) fn non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    if !(value >= 0.0 && value.is_finite()) {
        return Err(ConfigError::OutOfRange {
            field: field.into(),
            value: value.to_string(),
            expected: "a finite value of at least 0",
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let config = ScenarioConfig::default();
        config.validate().unwrap();
        let text = config.to_toml_string();
        assert_eq!(ScenarioConfig::from_toml_str(&text).unwrap(), config);
        assert!(!text.contains("traffic"), "the paper's scene writes no traffic options: {text}");
    }

    #[test]
    fn shipped_default_file_is_the_built_in_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/default.toml");
        assert_eq!(ScenarioConfig::from_file(&path).unwrap(), ScenarioConfig::default());
    }

    #[test]
    fn shipped_randomised_file_widens_only_object_sizes_and_episode_lengths() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/randomised.toml");
        let randomised = ScenarioConfig::from_file(&path).unwrap();
        let mut expected = ScenarioConfig::default();
        expected.objects.width = Span::new(0.02, 0.1);
        expected.objects.height = Span::new(0.02, 0.1);
        expected.episode.agent_steps = Span::new(25, 200);
        assert_eq!(randomised, expected);
        // Every object still fits the smallest view, so none is uncapturable by its size alone.
        assert!(randomised.objects.width.max <= randomised.sensors.view_width.min);
        assert!(randomised.objects.height.max <= randomised.sensors.view_height.min);
    }

    #[test]
    fn partial_file_keeps_other_defaults() {
        let config = ScenarioConfig::from_toml_str("[sensors]\ncount = [2, 2]\n").unwrap();
        assert_eq!(config.sensors.count, Span::fixed(2));
        assert_eq!(config.objects, ObjectConfig::default());
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            ("[sensors]\ncount = [5, 1]\n", "sensors.count: min 5 is above max 1"),
            ("[sensors]\nview_width = [0.5, 1.5]\n", "sensors.view_width: 1.5"),
            ("[objects]\nwidth = [0.0, 0.1]\n", "objects.width: 0"),
            ("[objects]\ncount = [0, 3]\n", "objects.count: 0"),
            ("[capture]\nrequired_fraction = 1.5\n", "capture.required_fraction"),
            ("[episode]\nticks_per_step = [3, 2]\n", "episode.ticks_per_step"),
            ("[sensors]\ncolour = 3\n", "colour"),
            ("[cameras]\ncount = [1, 2]\n", "cameras"),
        ];
        for (text, expected) in cases {
            let message = ScenarioConfig::from_toml_str(text).unwrap_err().to_string();
            assert!(message.contains(expected), "{text:?} gave {message:?}, expected {expected:?}");
        }
    }
}

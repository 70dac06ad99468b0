//! A3C settings and the optimizers that apply gradients to the flat global parameters.
//!
//! The optimizers work on flat `f32` slices in the model's fixed parameter order rather than on burn modules:
//! the learner holds the global parameters as one vector (that is what crosses the wire), and A3C's RMSProp with
//! shared statistics is `g ← α·g + (1−α)·Δ²; θ ← θ − lr·Δ/√(g + ε)`, with ε inside the root and no momentum, which
//! is not what burn's `RmsProp` computes (momentum 0.9 by default, ε added outside the root).

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Which optimizer the learner applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    /// A3C's RMSProp with statistics shared by all actors.
    Rmsprop,
    /// Adam with bias correction.
    Adam,
}

/// Who is credited with a capture in the trained transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Credit {
    /// The paper's rule: every trained sensor gets the team reward, all captures.
    Team,
    /// Each sensor gets the captures its own view made (beyond the paper).
    Sensor,
}

/// The A3C settings: rollouts, losses and the optimizer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// Learning rate at the start.
    pub lr: f64,
    /// Learning rate reached at `lr_anneal_updates`, linearly, and kept after; equal to `lr` for no annealing.
    /// By default a tenth of `lr`, reached at 30,000 updates: at a constant 7e-4 a 30-minute run on machine C
    /// (20 updates/s) learned to 87% and then diverged after 27,000 updates (the summed relation features grew
    /// from 11 to thousands, entropy to 0); annealed, the same run did not (BENCHMARKS.md).
    pub lr_final: f64,
    /// Updates over which the learning rate anneals; 0 for none.
    pub lr_anneal_updates: u64,
    /// Entropy regularisation weight β.
    pub entropy_beta: f64,
    /// Reward discount γ; 0.95 by default (with sensor credit), the paper tuned it per run.
    pub gamma: f64,
    /// Agent steps per rollout.
    pub t_max: u32,
    /// Weight of the value loss c_v.
    pub value_coef: f64,
    /// Global-norm clip applied to each gradient before it is applied; 0 for none.
    pub max_grad_norm: f64,
    /// The optimizer.
    pub optimizer: OptimizerKind,
    /// RMSProp decay α.
    pub rmsprop_alpha: f64,
    /// RMSProp ε, inside the square root. Small: the loss is a mean over transitions, so gradient entries are
    /// small, and an ε of 0.1 (a common A3C value for summed losses) turned RMSProp into plain SGD with a tiny
    /// step (measured: no learning at all in 90 s on the one-sensor scene; 1e-5 learned it in 60 s).
    pub rmsprop_eps: f64,
    /// Adam β₁.
    pub adam_beta1: f64,
    /// Adam β₂.
    pub adam_beta2: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// Train on the transitions of every sensor instead of the paper's one main agent per environment.
    pub train_all_sensors: bool,
    /// Reward credit of the trained transitions. The default is `sensor` (beyond the paper): with it, 25 minutes
    /// of `learner train` reached 87% deterministic against the paper's `team` rule's 40% (BENCHMARKS.md).
    pub credit: Credit,
    /// Environments simulated by each actor.
    pub envs_per_actor: u32,
}

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            lr: 7e-4,
            lr_final: 7e-5,
            lr_anneal_updates: 30_000,
            entropy_beta: 0.01,
            gamma: 0.95,
            t_max: 20,
            value_coef: 0.5,
            max_grad_norm: 40.0,
            optimizer: OptimizerKind::Rmsprop,
            rmsprop_alpha: 0.99,
            rmsprop_eps: 1e-5,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            train_all_sensors: false,
            credit: Credit::Sensor,
            envs_per_actor: 8,
        }
    }
}

/// A training setting out of range.
#[derive(Debug, Error)]
#[error("training.{field}: {value} is out of range: {expected}")]
pub struct TrainingConfigError {
    /// The field.
    pub field: &'static str,
    /// Its value.
    pub value: String,
    /// What it allows.
    pub expected: &'static str,
}

impl TrainingConfig {
    /// Checks every value; the error names the first field at fault.
    pub fn validate(&self) -> Result<(), TrainingConfigError> {
        let err = |field, value: f64, expected| TrainingConfigError { field, value: value.to_string(), expected };
        let positive = [("lr", self.lr), ("rmsprop_eps", self.rmsprop_eps), ("adam_eps", self.adam_eps)];
        for (field, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(err(field, value, "a finite value above 0"));
            }
        }
        let non_negative = [
            ("lr_final", self.lr_final),
            ("entropy_beta", self.entropy_beta),
            ("value_coef", self.value_coef),
            ("max_grad_norm", self.max_grad_norm),
        ];
        for (field, value) in non_negative {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(err(field, value, "a finite value of at least 0"));
            }
        }
        let unit = [
            ("gamma", self.gamma),
            ("rmsprop_alpha", self.rmsprop_alpha),
            ("adam_beta1", self.adam_beta1),
            ("adam_beta2", self.adam_beta2),
        ];
        for (field, value) in unit {
            // γ may be 1 (no discount); the decay rates must stay below 1.
            let allowed = (0.0..1.0).contains(&value) || (field == "gamma" && value == 1.0);
            if !allowed {
                return Err(err(field, value, "between 0 and 1"));
            }
        }
        if self.t_max == 0 {
            return Err(err("t_max", 0.0, "at least 1"));
        }
        if self.envs_per_actor == 0 {
            return Err(err("envs_per_actor", 0.0, "at least 1"));
        }
        Ok(())
    }

    /// The learning rate for the update that follows `updates` applied ones.
    pub fn lr_at(&self, updates: u64) -> f64 {
        if self.lr_anneal_updates == 0 {
            return self.lr;
        }
        let progress = (updates as f64 / self.lr_anneal_updates as f64).min(1.0);
        self.lr + (self.lr_final - self.lr) * progress
    }
}

/// Everything a training run is configured by: the scenario the actors simulate and the A3C settings. A run dir
/// records it as `config.toml`; the learner hands it to every actor that registers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The scenario.
    pub scenario: crate::config::ScenarioConfig,
    /// The A3C settings.
    pub training: TrainingConfig,
}

/// A run config that could not be read.
#[derive(Debug, Error)]
pub enum RunConfigError {
    /// Unreadable file.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// Bad TOML or unknown key.
    #[error("invalid run config {origin}: {message}")]
    Parse {
        /// The file.
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// A bad scenario value.
    #[error("invalid run config {origin}: scenario.{source}")]
    Scenario {
        /// The file.
        origin: String,
        /// The field at fault.
        source: crate::config::ConfigError,
    },
    /// A bad training value.
    #[error("invalid run config {origin}: {source}")]
    Training {
        /// The file.
        origin: String,
        /// The field at fault.
        source: TrainingConfigError,
    },
}

impl RunConfig {
    /// Parses and validates TOML; `origin` names the text in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, RunConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| RunConfigError::Parse {
            origin: origin.to_owned(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads and validates a TOML file.
    pub fn from_file(path: &std::path::Path) -> Result<Self, RunConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| RunConfigError::Read { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks both parts.
    pub fn validate(&self, origin: &str) -> Result<(), RunConfigError> {
        self.scenario.validate().map_err(|source| RunConfigError::Scenario { origin: origin.to_owned(), source })?;
        self.training.validate().map_err(|source| RunConfigError::Training { origin: origin.to_owned(), source })
    }

    /// The config as TOML.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a run config always serialises")
    }
}

/// The optimizer state for the flat global parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum OptimizerState {
    /// Running mean of squared gradients.
    Rmsprop {
        /// g, one per parameter.
        square_avg: Vec<f32>,
    },
    /// Adam moments.
    Adam {
        /// First moment.
        m: Vec<f32>,
        /// Second moment.
        v: Vec<f32>,
        /// Steps taken, for bias correction.
        steps: u64,
    },
}

impl OptimizerState {
    /// A zero state for `len` parameters.
    pub fn new(kind: OptimizerKind, len: usize) -> Self {
        match kind {
            OptimizerKind::Rmsprop => OptimizerState::Rmsprop { square_avg: vec![0.0; len] },
            OptimizerKind::Adam => OptimizerState::Adam { m: vec![0.0; len], v: vec![0.0; len], steps: 0 },
        }
    }

    /// The kind of this state.
    pub fn kind(&self) -> OptimizerKind {
        match self {
            OptimizerState::Rmsprop { .. } => OptimizerKind::Rmsprop,
            OptimizerState::Adam { .. } => OptimizerKind::Adam,
        }
    }

    /// Applies one gradient in place.
    pub fn apply(&mut self, config: &TrainingConfig, lr: f64, params: &mut [f32], gradient: &[f32]) {
        assert_eq!(params.len(), gradient.len(), "gradient length");
        let lr = lr as f32;
        match self {
            OptimizerState::Rmsprop { square_avg } => {
                let alpha = config.rmsprop_alpha as f32;
                let eps = config.rmsprop_eps as f32;
                for ((p, &d), g) in params.iter_mut().zip(gradient).zip(square_avg.iter_mut()) {
                    *g = alpha * *g + (1.0 - alpha) * d * d;
                    *p -= lr * d / (*g + eps).sqrt();
                }
            }
            OptimizerState::Adam { m, v, steps } => {
                *steps += 1;
                let (b1, b2) = (config.adam_beta1 as f32, config.adam_beta2 as f32);
                let eps = config.adam_eps as f32;
                let c1 = 1.0 - b1.powi(i32::try_from(*steps).unwrap_or(i32::MAX));
                let c2 = 1.0 - b2.powi(i32::try_from(*steps).unwrap_or(i32::MAX));
                for (((p, &d), m), v) in params.iter_mut().zip(gradient).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = b1 * *m + (1.0 - b1) * d;
                    *v = b2 * *v + (1.0 - b2) * d * d;
                    *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
                }
            }
        }
    }
}

/// The L2 norm of a flat vector, accumulated in f64.
pub fn global_norm(values: &[f32]) -> f64 {
    // Eight independent partial sums: a single running sum is a serial dependency chain the compiler may not
    // reorder, and the learner takes this norm of every gradient.
    let mut lanes = [0.0f64; 8];
    let chunks = values.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f64::from(v) * f64::from(v);
        }
    }
    (lanes.iter().sum::<f64>() + tail).sqrt()
}

/// Scales `gradient` in place so that its global norm is at most `max_norm` (0 disables); returns the norm before.
pub fn clip_global_norm(gradient: &mut [f32], max_norm: f64) -> f64 {
    let norm = global_norm(gradient);
    clip_to_norm(gradient, norm, max_norm);
    norm
}

/// [`clip_global_norm`] for a gradient whose global norm `norm` is already known.
pub fn clip_to_norm(gradient: &mut [f32], norm: f64, max_norm: f64) {
    if max_norm > 0.0 && norm > max_norm {
        let scale = (max_norm / norm) as f32;
        gradient.iter_mut().for_each(|g| *g *= scale);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmsprop_matches_the_a3c_formula() {
        let config = TrainingConfig { rmsprop_eps: 0.1, ..TrainingConfig::default() };
        let mut state = OptimizerState::new(OptimizerKind::Rmsprop, 2);
        let mut params = vec![1.0f32, -1.0];
        state.apply(&config, 0.1, &mut params, &[2.0, 0.0]);
        // g = 0.01 · 4 = 0.04; step = 0.1 · 2 / √(0.04 + 0.1).
        let expected = 1.0 - 0.1 * 2.0 / (0.04f32 + 0.1).sqrt();
        assert!((params[0] - expected).abs() < 1e-6, "{params:?}");
        assert_eq!(params[1], -1.0);
    }

    #[test]
    fn adam_first_step_moves_by_lr() {
        let mut config = TrainingConfig { optimizer: OptimizerKind::Adam, ..TrainingConfig::default() };
        config.adam_eps = 1e-12;
        let mut state = OptimizerState::new(OptimizerKind::Adam, 1);
        let mut params = vec![0.0f32];
        state.apply(&config, 0.01, &mut params, &[5.0]);
        assert!((params[0] + 0.01).abs() < 1e-6, "{params:?}");
    }

    #[test]
    fn clip_scales_to_the_bound() {
        let mut g = vec![3.0f32, 4.0];
        assert_eq!(clip_global_norm(&mut g, 1.0), 5.0);
        assert!((global_norm(&g) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn lr_anneals_linearly() {
        let config = TrainingConfig { lr: 1.0, lr_final: 0.0, lr_anneal_updates: 10, ..TrainingConfig::default() };
        assert_eq!(config.lr_at(0), 1.0);
        assert!((config.lr_at(5) - 0.5).abs() < 1e-12);
        assert_eq!(config.lr_at(20), 0.0);
    }
}

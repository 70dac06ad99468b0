//! The optimizers that apply gradients to the flat global parameters, and the global norm and its clip.
//!
//! They work on flat `f32` slices in the model's fixed parameter order rather than on burn modules: the learner
//! holds the global parameters as one vector (that is what crosses the wire), and A3C's RMSProp with shared
//! statistics is `g ← α·g + (1−α)·Δ²; θ ← θ − lr·Δ/√(g + ε)`, with ε inside the root and no momentum, which is
//! not what burn's `RmsProp` computes (momentum 0.9 by default, ε added outside the root).

use crate::config::{MomentHorizon, OptimizerKind, TrainingConfig};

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

    /// Whether every running statistic is a finite number (a step with a gradient too large for `f32` squares
    /// turns them infinite, after which every later step of those parameters is 0).
    pub fn is_finite(&self) -> bool {
        match self {
            OptimizerState::Rmsprop { square_avg } => square_avg.iter().all(|g| g.is_finite()),
            OptimizerState::Adam { m, v, .. } => m.iter().chain(v).all(|x| x.is_finite()),
        }
    }

    /// Applies one gradient in place.
    pub fn apply(&mut self, config: &TrainingConfig, lr: f64, params: &mut [f32], gradient: &[f32]) {
        self.apply_mean(config, lr, params, gradient, None, 1);
    }

    /// Applies the mean of `gradients` gradients in place as one step. The running means decay once per gradient
    /// averaged (RMSProp's α and Adam's β₁, β₂ to the power `gradients`, Adam's step count by `gradients`), so
    /// that their horizon is the same number of gradients whatever the batch, up to the step batch
    /// (`TrainingConfig::step_batch`: a larger batch decays them as that many); with `moment_horizon = "updates"`
    /// once per update (the power and the count 1), so that it is the same number of updates. The squared
    /// statistics take `mean_square` (the gradients' mean square, element by element: the scale of single
    /// gradients) when given, else the square of the mean. The learning rate is the caller's (`TrainingConfig::lr_for_batch`). One
    /// gradient is `apply`.
    pub fn apply_mean(
        &mut self,
        config: &TrainingConfig,
        lr: f64,
        params: &mut [f32],
        gradient: &[f32],
        mean_square: Option<&[f32]>,
        gradients: u64,
    ) {
        assert_eq!(params.len(), gradient.len(), "gradient length");
        if let Some(squares) = mean_square {
            assert_eq!(squares.len(), gradient.len(), "mean square length");
        }
        let square = |i: usize, d: f32| mean_square.map_or(d * d, |squares| squares[i]);
        let lr = lr as f32;
        let decays = match config.moment_horizon {
            MomentHorizon::Gradients => config.step_batch(gradients),
            MomentHorizon::Updates => 1,
        };
        let power = i32::try_from(decays).unwrap_or(i32::MAX);
        match self {
            OptimizerState::Rmsprop { square_avg } => {
                let alpha = (config.rmsprop_alpha as f32).powi(power);
                let eps = config.rmsprop_eps as f32;
                for (i, ((p, &d), g)) in params.iter_mut().zip(gradient).zip(square_avg.iter_mut()).enumerate() {
                    *g = alpha * *g + (1.0 - alpha) * square(i, d);
                    *p -= lr * d / (*g + eps).sqrt();
                }
            }
            OptimizerState::Adam { m, v, steps } => {
                *steps += decays;
                let (b1, b2) = ((config.adam_beta1 as f32).powi(power), (config.adam_beta2 as f32).powi(power));
                let eps = config.adam_eps as f32;
                let total = i32::try_from(*steps).unwrap_or(i32::MAX);
                let c1 = 1.0 - (config.adam_beta1 as f32).powi(total);
                let c2 = 1.0 - (config.adam_beta2 as f32).powi(total);
                let moments = m.iter_mut().zip(v.iter_mut());
                for (i, ((p, &d), (m, v))) in params.iter_mut().zip(gradient).zip(moments).enumerate() {
                    *m = b1 * *m + (1.0 - b1) * d;
                    *v = b2 * *v + (1.0 - b2) * square(i, d);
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

/// The global norm that a gradient of norm `norm` has after [`clip_to_norm`] with `max_norm` (0 disables it).
pub fn clipped_norm(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm { max_norm } else { norm }
}

/// [`clip_global_norm`] for a gradient whose global norm `norm` is already known.
pub fn clip_to_norm(gradient: &mut [f32], norm: f64, max_norm: f64) {
    if clipped_norm(norm, max_norm) < norm {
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
    fn the_running_means_decay_once_per_gradient_a_step_averages() {
        // At α = 0.5 one gradient already replaces half the statistics, so the derived step batch is 1; set here.
        let config = TrainingConfig {
            rmsprop_alpha: 0.5,
            rmsprop_eps: 1e-12,
            max_step_batch: Some(64),
            ..TrainingConfig::default()
        };
        let mut batched = OptimizerState::new(OptimizerKind::Rmsprop, 1);
        let mut params = vec![0.0f32];
        batched.apply_mean(&config, 0.1, &mut params, &[2.0], None, 4);
        // g = (1 − 0.5⁴) · 4 = 3.75, as after four steps of the same gradient.
        let OptimizerState::Rmsprop { square_avg } = &batched else { unreachable!() };
        assert!((square_avg[0] - 3.75).abs() < 1e-6, "{square_avg:?}");
        let mut single = OptimizerState::new(OptimizerKind::Rmsprop, 1);
        let mut other = vec![0.0f32];
        for _ in 0..4 {
            single.apply(&config, 0.1, &mut other, &[2.0]);
        }
        assert_eq!(single, batched, "the same statistics as four steps of one gradient each");
        let adam = TrainingConfig { optimizer: OptimizerKind::Adam, ..TrainingConfig::default() };
        let mut state = OptimizerState::new(OptimizerKind::Adam, 1);
        state.apply_mean(&adam, 0.01, &mut params, &[1.0], None, 16);
        assert!(matches!(state, OptimizerState::Adam { steps: 16, .. }), "{state:?}");
    }

    #[test]
    fn with_an_update_horizon_the_running_means_decay_once_per_update_whatever_its_batch() {
        let config = TrainingConfig {
            rmsprop_alpha: 0.5,
            rmsprop_eps: 1e-12,
            moment_horizon: MomentHorizon::Updates,
            ..TrainingConfig::default()
        };
        let mut state = OptimizerState::new(OptimizerKind::Rmsprop, 1);
        let mut params = vec![0.0f32];
        state.apply_mean(&config, 0.1, &mut params, &[2.0], None, 4);
        // g = (1 − 0.5) · 4 = 2: one decay for the update of 4, not four.
        let OptimizerState::Rmsprop { square_avg } = &state else { unreachable!() };
        assert!((square_avg[0] - 2.0).abs() < 1e-6, "{square_avg:?}");
        let adam = TrainingConfig { optimizer: OptimizerKind::Adam, ..config };
        let mut state = OptimizerState::new(OptimizerKind::Adam, 1);
        state.apply_mean(&adam, 0.01, &mut params, &[1.0], None, 16);
        assert!(matches!(state, OptimizerState::Adam { steps: 1, .. }), "one update, one step: {state:?}");
    }

    #[test]
    fn a_batch_of_noise_and_one_of_agreement_step_as_their_single_gradients_would() {
        // Two gradients that cancel: their mean is 0, their mean square that of one; the statistics see single
        // gradients' scale and the step is 0.
        let config = TrainingConfig {
            rmsprop_alpha: 0.5,
            rmsprop_eps: 1e-12,
            max_step_batch: Some(64),
            ..TrainingConfig::default()
        };
        let mut state = OptimizerState::new(OptimizerKind::Rmsprop, 1);
        let mut params = vec![1.0f32];
        state.apply_mean(&config, 0.1, &mut params, &[0.0], Some(&[4.0]), 2);
        let OptimizerState::Rmsprop { square_avg } = &state else { unreachable!() };
        assert_eq!((params[0], square_avg[0]), (1.0, 3.0), "(1 − 0.5²) · 4");
        // Two that agree, at the rate times 2 (`BatchLrScaling::Sum`): the step of one, normalised the same.
        let mut fresh = OptimizerState::new(OptimizerKind::Rmsprop, 1);
        let mut moved = vec![0.0f32];
        fresh.apply_mean(&config, 0.2, &mut moved, &[2.0], Some(&[4.0]), 2);
        let expected = 0.2 * 2.0 / 3.0f32.sqrt();
        assert!((moved[0] + expected).abs() < 1e-6, "{moved:?} vs −{expected}");
    }

    /// The most one parameter can move in an update of the default rule after its warm-up, at schedule position
    /// `schedule`, whatever the batch: the step batch B*'s rate over the root of the share of the statistics it
    /// replaces, lr·√B*/√(1 − α^B*) (the mean's own square is at most what the statistics hold of it).
    fn largest_move(config: &TrainingConfig, schedule: f64) -> f64 {
        let cap = config.step_batch_cap() as f64;
        config.lr_at(schedule) * cap.sqrt() / (1.0 - config.rmsprop_alpha.powf(cap)).sqrt()
    }

    /// One update of `batch` gradients of mean `mean` from statistics `square`: how far the parameter moves.
    fn moved(config: &TrainingConfig, schedule: f64, batch: usize, square: f32, mean: f32) -> f64 {
        let mut state = OptimizerState::Rmsprop { square_avg: vec![square] };
        let mut params = vec![0.0f32];
        let lr = config.batch_step(schedule, batch, batch as f64, None).lr;
        state.apply_mean(config, lr, &mut params, &[mean], None, batch as u64);
        f64::from(params[0]).abs()
    }

    proptest::proptest! {
        /// The bound of the batch rule at any batch, 1 to 4,096 gradients: no update moves a parameter further
        /// than the step batch's, from any statistics and any mean (the default RMSProp, after the warm-up).
        #[test]
        fn no_batch_moves_a_parameter_further_than_the_step_batch_allows(
            batch in 1usize..=4096,
            square in 0.0f32..1e2,
            mean in -1e3f32..1e3,
        ) {
            let config = TrainingConfig::default();
            let schedule = 2.0 * config.batch_lr_warmup as f64;
            let bound = largest_move(&config, schedule);
            let step = moved(&config, schedule, batch, square, mean);
            proptest::prop_assert!(step <= bound * (1.0 + 1e-5), "batch {batch}: moved {step}, bound {bound}");
        }
    }

    #[test]
    fn the_step_batch_is_sixteen_at_the_default_decay_and_a_larger_batch_steps_as_sixteen() {
        let config = TrainingConfig::default();
        assert_eq!(config.step_batch_cap(), 16);
        assert!(0.99f64.powi(16) >= 0.85 && 0.99f64.powi(17) < 0.85, "the largest B with α^B ≥ 0.85");
        let adam = TrainingConfig { optimizer: OptimizerKind::Adam, ..TrainingConfig::default() };
        assert_eq!(adam.step_batch_cap(), 162, "β₂ = 0.999");
        assert_eq!(TrainingConfig { max_step_batch: Some(40), ..config.clone() }.step_batch_cap(), 40);
        assert_eq!(TrainingConfig { rmsprop_alpha: 0.9, ..config.clone() }.step_batch_cap(), 1);
        // Up to 16 the rule is what it was (every run of 32 machines or fewer, the main job's 2 actors); past it
        // the rate and the statistics' decay are those of 16, from the same mean.
        let schedule = 2.0 * config.batch_lr_warmup as f64;
        for batch in [1, 2, 8, 16] {
            let lr = config.batch_step(schedule, batch, batch as f64, None).lr;
            assert!((lr - config.lr_at(schedule) * (batch as f64).sqrt()).abs() < 1e-15, "{batch}");
        }
        let at_16 = moved(&config, schedule, 16, 1e-4, 0.01);
        for batch in [17, 116, 1024] {
            assert_eq!(moved(&config, schedule, batch, 1e-4, 0.01), at_16, "{batch}");
        }
    }

    #[test]
    fn the_rule_without_a_step_batch_makes_sign_steps_past_the_bound_at_two_hundred_and_fifty_six_machines() {
        // The rule before the step batch: the rate √B and the statistics decayed B times whatever B. 256 machines
        // made batches of about 116 (α^116 = 0.31): an update moves a parameter whose statistics are quiet by
        // lr·√116/√0.69 ≈ 13·lr whatever the size of its mean gradient, 1.25 times the bound, and at 1,024 machines
        // (B ≈ 512) 2.2 times; with the step batch, no more than the bound.
        let config = TrainingConfig::default();
        let before = TrainingConfig { max_step_batch: Some(u64::MAX), ..config.clone() };
        let schedule = 2.0 * config.batch_lr_warmup as f64;
        let bound = largest_move(&config, schedule);
        let lr = config.lr_at(schedule);
        for mean in [0.1f32, 1.0] {
            let sign_step = moved(&before, schedule, 116, 0.0, mean);
            let expected = lr * 116f64.sqrt() / (1.0 - 0.99f64.powi(116)).sqrt();
            assert!((sign_step / expected - 1.0).abs() < 0.01, "{sign_step} against {expected}");
            assert!(sign_step > 1.2 * bound, "{sign_step} against {bound}");
            assert!(moved(&before, schedule, 512, 0.0, mean) > 2.15 * bound);
            assert!(moved(&config, schedule, 116, 0.0, mean) <= bound * (1.0 + 1e-5));
        }
    }

    #[test]
    fn clip_scales_to_the_bound() {
        let mut g = vec![3.0f32, 4.0];
        assert_eq!(clip_global_norm(&mut g, 1.0), 5.0);
        assert!((global_norm(&g) - 1.0).abs() < 1e-6);
    }
}

//! What an emulated cluster's time is made of: the cost of a rollout on a machine of a stated speed (with a
//! seeded straggler jitter), the link between a machine and the learner (or its host's relay, and the relay's to
//! the learner), a relay's cost per gradient, and the learner's own cost per push, per relayed gradient and per
//! update. Only time is modelled; every gradient is computed for real.

use std::time::Duration;

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A cluster model's setting out of range.
#[derive(Debug, Error, PartialEq)]
#[error("emulated cluster: {what} must be {expected}, not {value}")]
pub struct ModelError {
    /// The setting, in words ("the machine speed").
    pub what: &'static str,
    /// The range it must be in, in words.
    pub expected: &'static str,
    /// The value given.
    pub value: f64,
}

/// The time costs of an emulated cluster.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClusterModel {
    /// Seconds a rollout takes for each relation row it runs through g while acting, on a machine of speed 1 (one
    /// core of the machine it was calibrated on), the rest of the rollout and its gradient included: a scene's
    /// rows, and with them a rollout's time, fall as its objects are captured and leave the observation.
    pub row_s: f64,
    /// Each machine's speed against the calibration machine's core (0.5: a core shared by two actors).
    pub machine_speed: f64,
    /// The spread of a rollout's time: it is multiplied by exp(σ·z) for a standard normal z drawn from the
    /// machine's own seeded generator.
    pub jitter_sigma: f64,
    /// One-way latency of the link between a machine and the learner.
    pub link_latency_s: f64,
    /// The link's bandwidth, bytes a second, each way.
    pub link_bytes_per_s: f64,
    /// The learner's time to take one push (receive, decode, check, norm), pushes taken one at a time.
    pub learner_push_s: f64,
    /// The learner's time to apply one update (the optimizer step, the snapshot of the new weights).
    pub learner_update_s: f64,
    /// The learner's time for each gradient a relay's sum names, beyond the sum's own `learner_push_s` (its
    /// member checks, counts and replies' bookkeeping).
    #[serde(default)]
    pub learner_member_s: f64,
    /// A relay's time to take one actor's push (receive, decode, check, clip, add to its sum), pushes taken one at
    /// a time on the relay's core.
    #[serde(default)]
    pub relay_push_s: f64,
    /// One-way latency between a machine and its host's relay.
    #[serde(default)]
    pub host_latency_s: f64,
    /// The bandwidth between a machine and its host's relay, bytes a second each way.
    #[serde(default = "default_host_bytes_per_s")]
    pub host_bytes_per_s: f64,
}

/// 40 Gbit/s: a relay on its host's loopback.
fn default_host_bytes_per_s() -> f64 {
    5e9
}

impl ClusterModel {
    /// Checks every setting: times finite and not negative, speed and bandwidth positive.
    pub fn check(&self) -> Result<(), ModelError> {
        let positive = [
            ("the time a relation row", self.row_s),
            ("the machine speed", self.machine_speed),
            ("the link bandwidth", self.link_bytes_per_s),
            ("the host's bandwidth to its relay", self.host_bytes_per_s),
        ];
        for (what, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(ModelError { what, expected: "positive and finite", value });
            }
        }
        for (what, value) in [
            ("the jitter σ", self.jitter_sigma),
            ("the link latency", self.link_latency_s),
            ("the learner's time a push", self.learner_push_s),
            ("the learner's time an update", self.learner_update_s),
            ("the learner's time a relayed gradient", self.learner_member_s),
            ("the relay's time a push", self.relay_push_s),
            ("the latency to the host's relay", self.host_latency_s),
        ] {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(ModelError { what, expected: "zero or more, and finite", value });
            }
        }
        Ok(())
    }

    /// The virtual time a rollout of `rows` relation rows takes on a machine whose jitter draws come from `rng`.
    pub fn rollout(&self, rows: u64, rng: &mut Pcg64Mcg) -> Duration {
        let z: f64 = StandardNormal.sample(rng);
        let jitter = if self.jitter_sigma > 0.0 { (self.jitter_sigma * z).exp() } else { 1.0 };
        Duration::from_secs_f64(rows as f64 * self.row_s / self.machine_speed * jitter)
    }

    /// The time `bytes` take over the link, latency included.
    pub fn transfer(&self, bytes: usize) -> Duration {
        Duration::from_secs_f64(self.link_latency_s + bytes as f64 / self.link_bytes_per_s)
    }

    /// The time `bytes` take between a machine and its host's relay, latency included.
    pub fn host_transfer(&self, bytes: usize) -> Duration {
        Duration::from_secs_f64(self.host_latency_s + bytes as f64 / self.host_bytes_per_s)
    }

    /// The learner's time to take a push that names `relayed` gradients (0: an actor's own; more: a relay's sum).
    pub fn learner_take(&self, relayed: usize) -> Duration {
        Duration::from_secs_f64(self.learner_push_s + relayed as f64 * self.learner_member_s)
    }
}

/// A machine's jitter generator, from the run's seed and the machine's index.
pub fn machine_rng(seed: u64, machine: usize) -> Pcg64Mcg {
    use rand::SeedableRng;
    let mut seeder = Pcg64Mcg::seed_from_u64(seed ^ 0x6a09_e667_f3bc_c908);
    let offset: u64 = seeder.random();
    Pcg64Mcg::seed_from_u64(offset.wrapping_add(machine as u64))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> ClusterModel {
        ClusterModel {
            row_s: 1e-4,
            machine_speed: 1.0,
            jitter_sigma: 0.0,
            link_latency_s: 0.001,
            link_bytes_per_s: 1.25e9,
            learner_push_s: 0.0008,
            learner_update_s: 0.001,
            learner_member_s: 0.00005,
            relay_push_s: 0.0004,
            host_latency_s: 0.00005,
            host_bytes_per_s: 5e9,
        }
    }

    #[test]
    fn a_rollout_costs_its_rows_at_the_machines_speed_and_the_link_its_latency_and_bytes() {
        let mut rng = machine_rng(1, 0);
        assert_eq!(model().rollout(160, &mut rng), Duration::from_secs_f64(0.016));
        let half = ClusterModel { machine_speed: 0.5, ..model() };
        assert_eq!(half.rollout(160, &mut rng), Duration::from_secs_f64(0.032));
        let transfer = model().transfer(1_250_000).as_secs_f64();
        assert!((transfer - 0.002).abs() < 1e-12, "1 ms and 1 ms of bytes: {transfer}");
        let host = model().host_transfer(5_000_000).as_secs_f64();
        assert!((host - 0.00105).abs() < 1e-12, "50 µs and 1 ms of bytes: {host}");
        assert_eq!(model().learner_take(0), Duration::from_secs_f64(0.0008), "a push of its own");
        let sum = model().learner_take(16).as_secs_f64();
        assert!((sum - 0.0016).abs() < 1e-12, "a sum of 16: the push and 16 members: {sum}");
    }

    #[test]
    fn jitter_is_seeded_and_spreads_about_the_mean() {
        let jittery = ClusterModel { jitter_sigma: 0.2, ..model() };
        let draw = |seed, machine| {
            let mut rng = machine_rng(seed, machine);
            (0..2000).map(|_| jittery.rollout(100, &mut rng).as_secs_f64()).collect::<Vec<_>>()
        };
        assert_eq!(draw(3, 5), draw(3, 5), "the same seed and machine, the same times");
        assert_ne!(draw(3, 5), draw(3, 6), "machines have their own draws");
        let times = draw(3, 5);
        let log_mean = times.iter().map(|t| (t / 0.01).ln()).sum::<f64>() / times.len() as f64;
        let log_sd = (times.iter().map(|t| ((t / 0.01).ln() - log_mean).powi(2)).sum::<f64>() / 2000.0).sqrt();
        assert!(log_mean.abs() < 0.02 && (log_sd - 0.2).abs() < 0.02, "{log_mean} {log_sd}");
    }

    #[test]
    fn settings_out_of_range_are_named() {
        let error = ClusterModel { machine_speed: 0.0, ..model() }.check().unwrap_err();
        assert_eq!(error.to_string(), "emulated cluster: the machine speed must be positive and finite, not 0");
        let error = ClusterModel { link_latency_s: -1.0, ..model() }.check().unwrap_err();
        assert!(error.to_string().contains("the link latency must be zero or more"), "{error}");
        let error = ClusterModel { relay_push_s: f64::NAN, ..model() }.check().unwrap_err();
        assert!(error.to_string().contains("the relay's time a push must be zero or more"), "{error}");
        let error = ClusterModel { host_bytes_per_s: 0.0, ..model() }.check().unwrap_err();
        assert!(error.to_string().contains("the host's bandwidth to its relay must be positive"), "{error}");
        assert!(model().check().is_ok());
    }
}

//! One line of `metrics.jsonl`, the learner's record of a run every 2 s: its counters ([`MetricsRecord`]), the
//! latest update's vital signs ([`Vitals`], flattened into the line) and the live evaluations since the line
//! before ([`EvalPoint`]). Lines of earlier builds read back: every field added since has a default.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Vital signs of the latest update: its pushes' means, its size and rate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vitals {
    /// Mean policy entropy.
    pub entropy: f64,
    /// Pre-clip gradient norm, the mean over the update's pushes.
    pub grad_norm: f64,
    /// Fraction of live g units.
    pub live_g_fraction: f64,
    /// Norm of the summed relation features.
    pub summed_feature_norm: f64,
    /// Value loss.
    pub value_loss: f64,
    /// The share of the returns' variance the value estimates account for, `1 − Var(R − V) / Var(R)`.
    #[serde(default)]
    pub explained_variance: f64,
    /// Staleness of the update's gradients, in versions, their mean.
    pub staleness: f64,
    /// The learning rate it was applied with.
    #[serde(default)]
    pub learning_rate: f64,
    /// Gradients the update averaged (a relay's sum counts its members).
    #[serde(default)]
    pub batch_size: u64,
    /// The gradient noise scale B_noise in pushes, averaged over recent updates (the learner's `server::noise`); absent until
    /// estimated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_scale: Option<f64>,
}

/// The captures and appearances at the previous record, for the capture ratio since then.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CaptureMark {
    /// Captures counted then.
    pub captured: u64,
    /// Appearances counted then.
    pub appeared: u64,
}

/// One line of `metrics.jsonl`: the counters at `elapsed_s` and the latest vital signs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Seconds since the learner started serving; in an emulated cluster's run (`learner emulate`), virtual
    /// seconds of the emulated machines' clocks.
    pub elapsed_s: f64,
    /// In an emulated run, the wall seconds the emulation had taken (absent from a real run's records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_s: Option<f64>,
    /// Weight version.
    pub version: u64,
    /// Updates (optimizer steps) taken in this start.
    pub updates: u64,
    /// Gradients used in this start: pushes whose gradient went into an update.
    #[serde(default)]
    pub pushes_applied: u64,
    /// Pushes that reached the apply thread in this start, used or not.
    #[serde(default)]
    pub pushes_received: u64,
    /// Gradients used with less than full weight for their staleness.
    #[serde(default)]
    pub downweighted: u64,
    /// Gradients dropped for staleness.
    pub stale_dropped: u64,
    /// Gradients not used, by reason label (`stale`, `out_of_step`, `after_end`, `over_share`); reasons never met
    /// are left out.
    #[serde(default)]
    pub dropped_by_reason: BTreeMap<String, u64>,
    /// Agent steps the actors computed for the pushes received, used or not.
    #[serde(default)]
    pub agent_steps_computed: u64,
    /// Messages refused.
    pub rejected: u64,
    /// Messages refused, by reason label (`rate`, `not_finite`, …); reasons never met are left out.
    #[serde(default)]
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Presence streams open: the actors registered (observers' full streams are not counted).
    pub actors_connected: usize,
    /// The staleness of every gradient used in this start, summed, in versions (over `pushes_applied`: the mean;
    /// absent from the records of earlier builds).
    #[serde(default)]
    pub staleness_total: u64,
    /// Actors whose pushes keep arriving, which the batch size and the shares follow (absent from the records
    /// of earlier builds).
    #[serde(default)]
    pub actors_pushing: usize,
    /// Weight messages sent so far, by every path.
    #[serde(default)]
    pub weight_messages_sent: u64,
    /// Parameter bytes in those messages.
    #[serde(default)]
    pub weight_bytes_sent: u64,
    /// Checkpoint writes that failed so far.
    #[serde(default)]
    pub checkpoint_failures: u64,
    /// Checkpoint intervals postponed so far because the writer was still busy with an earlier one.
    #[serde(default)]
    pub checkpoints_postponed: u64,
    /// Lines of this file that could not be written so far (counted in the next line that could).
    #[serde(default)]
    pub metrics_write_failures: u64,
    /// Duplicate pushes answered without applying them.
    #[serde(default)]
    pub duplicates: u64,
    /// Pushes of a reproducible run out of step with its order, not applied.
    #[serde(default)]
    pub out_of_step: u64,
    /// Agent steps of the gradients used (learned from).
    pub agent_steps: u64,
    /// Agent steps since the run began, across resumes (this start's and those `metrics.jsonl` recorded before).
    #[serde(default)]
    pub total_agent_steps: u64,
    /// Episodes reported.
    pub episodes: u64,
    /// Captures reported.
    pub captured: u64,
    /// Appearances reported.
    pub appeared: u64,
    /// Captures per appearance since the previous record, in percent; `None` when nothing appeared since.
    pub recent_capture_pct: Option<f64>,
    /// The latest vital signs, flattened into the line.
    #[serde(flatten)]
    pub vitals: Vitals,
    /// The live evaluations that finished since the previous record (mostly none, at most a few).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub evals: Vec<EvalPoint>,
}

/// One evaluation of the weights during training (`--eval-every`): `rl-deterministic` on held-out seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// The weight version evaluated.
    pub version: u64,
    /// Episodes run.
    pub episodes: u64,
    /// Mean capture %, as `learner eval` gives it.
    pub capture_pct: f64,
    /// Half-width of its 95% interval, in points.
    pub ci95_pct: f64,
    /// Seconds the evaluation took (at low priority, beside training).
    pub seconds: f64,
}

/// The agent steps since the run began that the last whole line of `metrics.jsonl` at `path` recorded (a line
/// torn by a crash is passed over); 0 without one.
pub fn recorded_agent_steps(path: &std::path::Path) -> u64 {
    let Ok(text) = std::fs::read_to_string(path) else { return 0 };
    let last = text.lines().rev().find_map(|line| serde_json::from_str::<serde_json::Value>(line).ok());
    // Lines from before `total_agent_steps` existed hold only their start's steps.
    last.and_then(|line| line["total_agent_steps"].as_u64().or_else(|| line["agent_steps"].as_u64())).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recorded_agent_steps_are_the_last_lines_total_or_its_steps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        assert_eq!(recorded_agent_steps(&path), 0, "no file");
        std::fs::write(&path, "{\"agent_steps\": 5}\n{\"agent_steps\": 9}\n\n").unwrap();
        assert_eq!(recorded_agent_steps(&path), 9, "a line from before the total existed");
        std::fs::write(&path, "{\"agent_steps\": 9, \"total_agent_steps\": 30}\n").unwrap();
        assert_eq!(recorded_agent_steps(&path), 30);
        std::fs::write(&path, "{\"agent_steps\": 9}\n{\"agent_ste").unwrap();
        assert_eq!(recorded_agent_steps(&path), 9, "a torn last line is passed over");
    }
}

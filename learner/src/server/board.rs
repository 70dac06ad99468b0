//! The run's TensorBoard curves: the run config as text when the learner starts, each metrics record as scalars
//! (tags grouped as CleanRL's are: `charts/`, `losses/`, `vitals/`, `system/`), and the live evaluations as
//! scalars and episode images, in an event file of this start under `RUN_DIR/tensorboard`.
//!
//! The step axis is the weight version: updates applied since the run began, across resumes (`version` in
//! `metrics.jsonl`). A resumed run writes a new file that goes on from its checkpoint's version.

use std::path::Path;

use vsn_artifacts::metrics::{EvalPoint, MetricsRecord};
use vsn_artifacts::tensorboard::{EventWriter, Png};
use vsn_common::eval::{PolicySummary, format_table};

/// The folder of a run dir that holds its event files.
pub const TENSORBOARD_DIR: &str = "tensorboard";

/// What the live evaluation found at one weight version: the current policy's figure on the held-out seeds
/// when an evaluation was due, and one of its episodes drawn as a strip of frames when an image was due.
#[derive(Debug, Clone)]
pub struct EvalReport {
    /// The weight version evaluated.
    pub version: u64,
    /// The point `metrics.jsonl` records.
    pub point: Option<EvalPoint>,
    /// Frames of one episode.
    pub frames: Option<Png>,
}

/// The TensorBoard event file of one learner start, which the metrics writer adds each record to.
#[derive(Debug)]
pub(super) struct StartEvents {
    writer: EventWriter,
    /// The newest step written: a record at it or before is not written again (the first record of a resumed
    /// start is at the version the previous start wrote last).
    last_step: u64,
    /// The previous record written, for the rates in between.
    previous: Option<RatePoint>,
}

/// Where the counters behind a record's rates stood when it was written.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct RatePoint {
    /// Seconds since the learner started.
    pub(super) elapsed_s: f64,
    /// Gradients used.
    pub(super) updates: u64,
    /// Agent steps of the gradients used.
    pub(super) agent_steps: u64,
}

impl StartEvents {
    /// A new event file in `run_dir/tensorboard`, with the run config (TOML) as text at `start_version`.
    pub(super) fn create(run_dir: &Path, start_version: u64, config_toml: &str) -> std::io::Result<Self> {
        let mut writer = EventWriter::create(&run_dir.join(TENSORBOARD_DIR))?;
        writer.text("config/run", start_version, &format!("```toml\n{config_toml}```"))?;
        Ok(Self { writer, last_step: start_version, previous: None })
    }

    /// The file being written.
    pub(super) fn path(&self) -> &Path {
        self.writer.path()
    }

    /// Writes `record` as scalars at its version, when the version moved on since the last one written.
    pub(super) fn record(&mut self, record: &MetricsRecord) -> std::io::Result<()> {
        let now = RatePoint { elapsed_s: record.elapsed_s, updates: record.updates, agent_steps: record.agent_steps };
        if record.version <= self.last_step {
            return Ok(());
        }
        let scalars = scalars(record, self.previous);
        self.writer.scalars(record.version, &scalars)?;
        self.last_step = record.version;
        self.previous = Some(now);
        Ok(())
    }

    /// Writes a live evaluation at the version it evaluated: `eval/capture_pct` and its interval, and the frames.
    pub(super) fn evaluation(&mut self, report: &EvalReport) -> std::io::Result<()> {
        if let Some(point) = &report.point {
            let scalars = [
                ("eval/capture_pct".to_owned(), point.capture_pct),
                ("eval/ci95_pct".to_owned(), point.ci95_pct),
                ("eval/seconds".to_owned(), point.seconds),
            ];
            self.writer.scalars(point.version, &scalars)?;
        }
        if let Some(frames) = &report.frames {
            self.writer.image("episode/rl-deterministic", report.version, frames)?;
        }
        Ok(())
    }
}

/// Writes `learner train`'s final evaluation at the final `version`, in an event file of its own beside the
/// learner's (whose writer ended with the learner): the table as text, each policy's figure as a scalar
/// (`final/POLICY`).
pub fn write_final_evaluation(run_dir: &Path, version: u64, summaries: &[PolicySummary]) -> std::io::Result<()> {
    let mut writer = EventWriter::create(&run_dir.join(TENSORBOARD_DIR))?;
    let table = format_table(summaries);
    writer.text("eval/table_1", version, &format!("```\n{table}```"))?;
    let scalars: Vec<(String, f64)> =
        summaries.iter().map(|s| (format!("final/{}", s.policy), s.mean_capture_pct)).collect();
    writer.scalars(version, &scalars)
}

/// The scalars of `record`; rates over the time since `previous`, or since the start.
pub(super) fn scalars(record: &MetricsRecord, previous: Option<RatePoint>) -> Vec<(String, f64)> {
    let RatePoint { elapsed_s: since_s, updates: since_updates, agent_steps: since_steps } =
        previous.unwrap_or_default();
    let span = (record.elapsed_s - since_s).max(1e-9);
    let vitals = &record.vitals;
    let mut scalars = vec![
        ("charts/env_steps".to_owned(), record.total_agent_steps as f64),
        ("charts/episodes".to_owned(), record.episodes as f64),
        ("charts/learning_rate".to_owned(), vitals.learning_rate),
        ("losses/entropy".to_owned(), vitals.entropy),
        ("losses/value_loss".to_owned(), vitals.value_loss),
        ("losses/explained_variance".to_owned(), vitals.explained_variance),
        ("losses/grad_norm".to_owned(), vitals.grad_norm),
        ("vitals/live_g_fraction".to_owned(), vitals.live_g_fraction),
        ("vitals/summed_feature_norm".to_owned(), vitals.summed_feature_norm),
        ("vitals/staleness".to_owned(), vitals.staleness),
        ("vitals/batch_size".to_owned(), vitals.batch_size as f64),
        ("system/updates_per_s".to_owned(), record.updates.saturating_sub(since_updates) as f64 / span),
        ("system/env_steps_per_s".to_owned(), record.agent_steps.saturating_sub(since_steps) as f64 / span),
        ("system/actors_connected".to_owned(), record.actors_connected as f64),
        ("system/actors_pushing".to_owned(), record.actors_pushing as f64),
        ("system/stale_dropped".to_owned(), record.stale_dropped as f64),
        ("system/pushes_received".to_owned(), record.pushes_received as f64),
        ("system/pushes_applied".to_owned(), record.pushes_applied as f64),
        ("system/downweighted".to_owned(), record.downweighted as f64),
        ("system/env_steps_computed".to_owned(), record.agent_steps_computed as f64),
        ("system/rejected".to_owned(), record.rejected as f64),
        ("system/duplicates".to_owned(), record.duplicates as f64),
        ("system/checkpoint_failures".to_owned(), record.checkpoint_failures as f64),
    ];
    if let Some(noise) = vitals.noise_scale {
        scalars.push(("vitals/gradient_noise_scale".to_owned(), noise));
        let efficiency = super::noise::batch_efficiency(noise, vitals.batch_size as usize);
        scalars.push(("vitals/batch_efficiency".to_owned(), efficiency));
    }
    if let Some(pct) = record.recent_capture_pct {
        scalars.push(("charts/capture_pct".to_owned(), pct));
    }
    for (reason, count) in &record.rejected_by_reason {
        scalars.push((format!("system/rejected/{reason}"), *count as f64));
    }
    for (reason, count) in &record.dropped_by_reason {
        scalars.push((format!("system/dropped/{reason}"), *count as f64));
    }
    scalars
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::counters::{CaptureMark, Counters, Vitals};
    use crate::server::validate::Reason;
    use vsn_common::a3c::RolloutStats;

    #[test]
    fn a_record_becomes_grouped_scalars_with_rates_over_the_interval() {
        let counters = Counters::default();
        counters.agent_steps_before.store(1_000, std::sync::atomic::Ordering::Relaxed);
        let stats = RolloutStats { agent_steps: 40, captured: 1, appeared: 2, episodes: 1, ..RolloutStats::default() };
        counters.updated(7, 1, &stats, Vitals { entropy: 1.25, learning_rate: 1e-4, ..Vitals::default() });
        counters.reject(Reason::Rate);
        let record = counters.record(4.0, &mut CaptureMark::default());
        let scalars: std::collections::BTreeMap<String, f64> =
            scalars(&record, Some(RatePoint { elapsed_s: 2.0, updates: 0, agent_steps: 20 })).into_iter().collect();
        assert_eq!(scalars["losses/entropy"], 1.25);
        assert_eq!(scalars["charts/learning_rate"], 1e-4);
        assert_eq!(scalars["charts/capture_pct"], 50.0);
        assert_eq!(scalars["charts/env_steps"], 1_040.0, "across resumes");
        assert_eq!(scalars["system/updates_per_s"], 0.5, "1 update in the 2 s since the previous record");
        assert_eq!(scalars["system/env_steps_per_s"], 10.0);
        assert_eq!(scalars["system/rejected/rate"], 1.0);
        let quiet = counters.record(6.0, &mut CaptureMark { captured: 1, appeared: 2 });
        assert!(!scalars_of(&quiet).contains_key("charts/capture_pct"), "nothing appeared since: no capture figure");
    }

    fn scalars_of(record: &MetricsRecord) -> std::collections::BTreeMap<String, f64> {
        scalars(record, None).into_iter().collect()
    }

    #[test]
    fn a_version_is_written_once_and_a_resumed_start_goes_on_after_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let counters = Counters::default();
        let mut board = StartEvents::create(dir.path(), 10, "[training]\n").unwrap();
        let before = std::fs::metadata(board.path()).unwrap().len();
        counters.version.store(10, std::sync::atomic::Ordering::Relaxed);
        board.record(&counters.record(2.0, &mut CaptureMark::default())).unwrap();
        assert_eq!(std::fs::metadata(board.path()).unwrap().len(), before, "the checkpoint's version: not again");
        counters.version.store(11, std::sync::atomic::Ordering::Relaxed);
        let record = counters.record(4.0, &mut CaptureMark::default());
        board.record(&record).unwrap();
        let after = std::fs::metadata(board.path()).unwrap().len();
        assert!(after > before);
        board.record(&record).unwrap();
        assert_eq!(std::fs::metadata(board.path()).unwrap().len(), after, "the same version: once");
    }
}

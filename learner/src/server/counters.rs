//! What a running learner counts, as typed values: the counters shared with the service and the train command's
//! progress display, and the Prometheus export of each update. The record they make, [`MetricsRecord`], is
//! `vsn_artifacts::metrics`'; `metrics_task` writes it.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

use vsn_common::a3c::RolloutStats;

pub use vsn_artifacts::metrics::{CaptureMark, EvalPoint, MetricsRecord, Vitals};

use super::validate::Reason;

/// The counters of a running learner, shared with the train command's progress display.
#[derive(Debug, Default)]
pub struct Counters {
    /// Current weight version.
    pub version: AtomicU64,
    /// Updates (optimizer steps) taken; each averaged one or more pushes.
    pub updates_applied: AtomicU64,
    /// Gradients used: pushes whose gradient went into an update.
    pub pushes_applied: AtomicU64,
    /// Pushes that reached the apply thread (they passed validation), used or not.
    pub pushes_received: AtomicU64,
    /// Agent steps the actors computed for those pushes, used or not.
    pub agent_steps_computed: AtomicU64,
    /// Gradients used with less than full weight because they were older than the staleness tolerance.
    pub downweighted: AtomicU64,
    /// Gradients dropped for staleness.
    pub stale_dropped: AtomicU64,
    /// Gradients not used because the run's gradient budget was reached (the reproducible mode's `--updates`).
    pub after_end: AtomicU64,
    /// Gradients not used because their actor already had as many waiting for later updates as it may.
    pub over_share: AtomicU64,
    /// Messages refused, all reasons.
    pub rejected: AtomicU64,
    /// Presence streams open: the actors registered with the learner (each holds one while it runs). Informative
    /// only: the batch size and the shares follow the actors that push (`actors_pushing`).
    pub presence_streams: AtomicUsize,
    /// Full weight streams open (observers following training).
    pub full_streams: AtomicUsize,
    /// Actors (client, actor id) whose pushes keep arriving (`pushers`), as the apply thread last counted them.
    pub actors_pushing: AtomicUsize,
    /// The pushes an update aims at now, from `actors_pushing` (the reproducible mode's rounds aside).
    pub batch_target: AtomicUsize,
    /// Batches applied at their deadline, before they held their target.
    pub batches_at_deadline: AtomicU64,
    /// The staleness of every gradient used, summed, in versions.
    pub staleness_total: AtomicU64,
    /// Agent steps of the gradients used (learned from).
    pub agent_steps: AtomicU64,
    /// Agent steps of the run's earlier starts (a resumed run's), so that `total_agent_steps` goes on.
    pub agent_steps_before: AtomicU64,
    /// Episodes reported by actors.
    pub episodes: AtomicU64,
    /// Captures reported by actors.
    pub captured: AtomicU64,
    /// Appearances reported by actors.
    pub appeared: AtomicU64,
    /// Refusals by reason.
    pub rejected_by_reason: Mutex<BTreeMap<Reason, u64>>,
    /// Weight messages sent, by every path (push replies, `GetWeights`, streams).
    pub weight_messages_sent: AtomicU64,
    /// Parameter bytes in those messages.
    pub weight_bytes_sent: AtomicU64,
    /// Checkpoint writes that failed (training went on; the next interval tried again).
    pub checkpoint_failures: AtomicU64,
    /// Checkpoint intervals met while the writer was still busy with an earlier one (a slow or hung disk): their
    /// state is written, the newest at that time, once the writer is free.
    pub checkpoints_postponed: AtomicU64,
    /// Lines that could not be written to `metrics.jsonl` (training went on; later lines are tried again).
    pub metrics_write_failures: AtomicU64,
    /// Pushes the handlers handed to the apply thread; those beyond `pushes_received` wait in its queue.
    pub pushes_queued: AtomicU64,
    /// Pushes the apply thread took from its queue (a relay's sum is one, however many gradients it holds).
    pub pushes_taken: AtomicU64,
    /// Gradient bytes of the pushes the handlers validated (a relay's sum once): what a learner's card takes in.
    pub gradient_bytes_received: AtomicU64,
    /// Pushes sent again after their first outcome, answered with it and not applied (for a relay's sum, each
    /// member the learner had seen before).
    pub duplicates: AtomicU64,
    /// Pushes of a reproducible run computed from other weights than the order implies, not applied.
    pub out_of_step: AtomicU64,
    /// The latest vital signs.
    pub vitals: Mutex<Vitals>,
    /// A reproducible run's slots its current round has waited for past the stall limit, and for how many
    /// seconds; empty while the round moves.
    pub missing_slots: Mutex<(Vec<u32>, f64)>,
}

/// Why a gradient that passed validation was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropped {
    /// More than `max_staleness` versions old.
    Stale,
    /// A reproducible run's push computed from other weights than its order implies.
    OutOfStep,
    /// After the run's gradient budget (or in a reproducible round cut short by the stop).
    AfterEnd,
    /// Its actor already had the most pushes waiting for later updates that one actor may have.
    OverShare,
}

impl Dropped {
    /// The label in metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Dropped::Stale => "stale",
            Dropped::OutOfStep => "out_of_step",
            Dropped::AfterEnd => "after_end",
            Dropped::OverShare => "over_share",
        }
    }
}

impl Counters {
    /// Counts one refusal, in total, by reason, and in Prometheus.
    pub fn reject(&self, reason: Reason) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
        *self.rejected_by_reason.lock().expect("counters lock").entry(reason).or_default() += 1;
        metrics::counter!("vsn_learner_rejected_total", "reason" => reason.as_str()).increment(1);
    }

    /// Counts one failed checkpoint write.
    pub fn checkpoint_failed(&self) {
        self.checkpoint_failures.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_checkpoint_failures_total").increment(1);
    }

    /// Counts one checkpoint interval postponed because the writer was busy.
    pub fn checkpoint_postponed(&self) {
        self.checkpoints_postponed.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_checkpoints_postponed_total").increment(1);
    }

    /// Counts one line that could not be written to `metrics.jsonl`.
    pub fn metrics_write_failed(&self) {
        self.metrics_write_failures.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_metrics_write_failures_total").increment(1);
    }

    /// Pushes handed to the apply thread that it has not taken yet (each push it took is counted received or
    /// duplicate).
    pub fn pushes_waiting(&self) -> u64 {
        let queued = self.pushes_queued.load(Ordering::SeqCst);
        queued.saturating_sub(self.pushes_taken())
    }

    /// Pushes the apply thread took from its queue: each is counted received (one a gradient), or a copy of a
    /// push it had (a duplicate), or a relay's sum sent back to be summed again.
    pub fn pushes_taken(&self) -> u64 {
        self.pushes_taken.load(Ordering::SeqCst)
    }

    /// Counts one push taken from the queue by the apply thread.
    pub fn taken(&self) {
        self.pushes_taken.fetch_add(1, Ordering::SeqCst);
    }

    /// Counts the gradient bytes of one validated push (a relay's sum once, whatever it holds).
    pub fn gradient_bytes(&self, bytes: usize) {
        self.gradient_bytes_received.fetch_add(bytes as u64, Ordering::Relaxed);
        metrics::counter!("vsn_learner_gradient_bytes_received_total").increment(bytes as u64);
    }

    /// Counts one push sent again after its first copy: answered with that copy's outcome, never applied.
    pub fn duplicate(&self) {
        self.duplicates.fetch_add(1, Ordering::SeqCst);
        metrics::counter!("vsn_learner_duplicate_pushes_total").increment(1);
    }

    /// Counts one weight message of `bytes` parameter bytes sent to an actor.
    pub fn weights_sent(&self, bytes: usize) {
        self.weight_messages_sent.fetch_add(1, Ordering::Relaxed);
        self.weight_bytes_sent.fetch_add(bytes as u64, Ordering::Relaxed);
        metrics::counter!("vsn_learner_weight_messages_sent_total").increment(1);
        metrics::counter!("vsn_learner_weight_bytes_sent_total").increment(bytes as u64);
    }

    /// Counts one push that reached the apply thread (not a copy of one it had), with the agent steps its actor
    /// computed.
    pub fn received(&self, stats: &RolloutStats) {
        self.pushes_received.fetch_add(1, Ordering::SeqCst);
        self.agent_steps_computed.fetch_add(stats.agent_steps, Ordering::Relaxed);
        metrics::counter!("vsn_learner_pushes_received_total").increment(1);
        metrics::counter!("vsn_learner_env_steps_computed_total").increment(stats.agent_steps);
    }

    /// Counts one gradient not used, for `why`.
    pub fn dropped(&self, why: Dropped) {
        let counter = match why {
            Dropped::Stale => &self.stale_dropped,
            Dropped::OutOfStep => &self.out_of_step,
            Dropped::AfterEnd => &self.after_end,
            Dropped::OverShare => &self.over_share,
        };
        counter.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_gradients_dropped_total", "reason" => why.as_str()).increment(1);
        if why == Dropped::Stale {
            metrics::counter!("vsn_learner_stale_dropped_total").increment(1);
        }
        if why == Dropped::OutOfStep {
            metrics::counter!("vsn_learner_out_of_step_total").increment(1);
        }
    }

    /// Counts one gradient used with less than full weight.
    pub fn downweighted(&self) {
        self.downweighted.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_gradients_downweighted_total").increment(1);
    }

    /// Counts one update at `version` that averaged `pushes` gradients, with their statistics summed and the
    /// update's vital signs.
    pub fn updated(&self, version: u64, pushes: u64, stats: &RolloutStats, vitals: Vitals) {
        self.version.store(version, Ordering::Relaxed);
        self.updates_applied.fetch_add(1, Ordering::Relaxed);
        self.pushes_applied.fetch_add(pushes, Ordering::Relaxed);
        self.agent_steps.fetch_add(stats.agent_steps, Ordering::Relaxed);
        self.episodes.fetch_add(stats.episodes, Ordering::Relaxed);
        let captured = self.captured.fetch_add(stats.captured, Ordering::Relaxed) + stats.captured;
        let appeared = self.appeared.fetch_add(stats.appeared, Ordering::Relaxed) + stats.appeared;
        self.staleness_total.fetch_add((vitals.staleness * pushes as f64).round() as u64, Ordering::Relaxed);
        *self.vitals.lock().expect("vitals lock") = vitals;
        export_update(stats, &vitals, pushes, version, captured, appeared);
    }

    /// The record of now, `elapsed_s` after the start; `mark` holds the counts of the previous record and is
    /// moved on to these.
    pub fn record(&self, elapsed_s: f64, mark: &mut CaptureMark) -> MetricsRecord {
        let captured = self.captured.load(Ordering::Relaxed);
        let appeared = self.appeared.load(Ordering::Relaxed);
        let recent_capture_pct = (appeared > mark.appeared)
            .then(|| 100.0 * (captured - mark.captured) as f64 / (appeared - mark.appeared) as f64);
        *mark = CaptureMark { captured, appeared };
        let agent_steps = self.agent_steps.load(Ordering::Relaxed);
        MetricsRecord {
            elapsed_s,
            wall_s: None,
            version: self.version.load(Ordering::Relaxed),
            updates: self.updates_applied.load(Ordering::Relaxed),
            pushes_applied: self.pushes_applied.load(Ordering::Relaxed),
            pushes_received: self.pushes_received.load(Ordering::Relaxed),
            downweighted: self.downweighted.load(Ordering::Relaxed),
            stale_dropped: self.stale_dropped.load(Ordering::Relaxed),
            dropped_by_reason: self.dropped_by_reason(),
            agent_steps_computed: self.agent_steps_computed.load(Ordering::Relaxed),
            rejected: self.rejected.load(Ordering::Relaxed),
            rejected_by_reason: self
                .rejected_by_reason
                .lock()
                .expect("counters lock")
                .iter()
                .map(|(reason, count)| (reason.as_str().to_owned(), *count))
                .collect(),
            actors_connected: self.presence_streams.load(Ordering::Relaxed),
            actors_pushing: self.actors_pushing.load(Ordering::Relaxed),
            staleness_total: self.staleness_total.load(Ordering::Relaxed),
            weight_messages_sent: self.weight_messages_sent.load(Ordering::Relaxed),
            weight_bytes_sent: self.weight_bytes_sent.load(Ordering::Relaxed),
            checkpoint_failures: self.checkpoint_failures.load(Ordering::Relaxed),
            checkpoints_postponed: self.checkpoints_postponed.load(Ordering::Relaxed),
            metrics_write_failures: self.metrics_write_failures.load(Ordering::Relaxed),
            duplicates: self.duplicates.load(Ordering::Relaxed),
            out_of_step: self.out_of_step.load(Ordering::Relaxed),
            agent_steps,
            total_agent_steps: self.agent_steps_before.load(Ordering::Relaxed) + agent_steps,
            episodes: self.episodes.load(Ordering::Relaxed),
            captured,
            appeared,
            recent_capture_pct,
            vitals: *self.vitals.lock().expect("vitals lock"),
            evals: Vec::new(),
        }
    }
}

impl Counters {
    /// Notes the batch rule's inputs and target: the actors pushing and the pushes an update aims at. Exported
    /// when they change.
    pub fn batch_rule(&self, pushing: usize, target: usize) {
        if self.actors_pushing.swap(pushing, Ordering::Relaxed) != pushing {
            metrics::gauge!("vsn_learner_actors_pushing").set(pushing as f64);
        }
        if self.batch_target.swap(target, Ordering::Relaxed) != target {
            metrics::gauge!("vsn_learner_batch_target").set(target as f64);
        }
    }

    /// Notes a batch applied at its deadline rather than at its target.
    pub fn batch_at_deadline(&self) {
        self.batches_at_deadline.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_batches_at_deadline_total").increment(1);
    }

    /// The staleness of the gradients used so far, summed, in versions.
    pub fn staleness_sum(&self) -> f64 {
        self.staleness_total.load(Ordering::Relaxed) as f64
    }

    /// Gradients not used so far, by reason label; reasons never met are left out.
    pub fn dropped_by_reason(&self) -> BTreeMap<String, u64> {
        [
            (Dropped::Stale, &self.stale_dropped),
            (Dropped::OutOfStep, &self.out_of_step),
            (Dropped::AfterEnd, &self.after_end),
            (Dropped::OverShare, &self.over_share),
        ]
        .into_iter()
        .map(|(why, counter)| (why.as_str().to_owned(), counter.load(Ordering::Relaxed)))
        .filter(|&(_, count)| count > 0)
        .collect()
    }

    /// Gradients not used so far, all reasons.
    pub fn gradients_dropped(&self) -> u64 {
        self.dropped_by_reason().values().sum()
    }
}

/// Exports one update to Prometheus.
fn export_update(stats: &RolloutStats, vitals: &Vitals, pushes: u64, version: u64, captured: u64, appeared: u64) {
    metrics::counter!("vsn_learner_updates_applied_total").increment(1);
    metrics::counter!("vsn_learner_gradients_used_total").increment(pushes);
    metrics::histogram!("vsn_learner_batch_size").record(pushes as f64);
    metrics::gauge!("vsn_learner_weight_version").set(version as f64);
    metrics::counter!("vsn_learner_env_steps_total").increment(stats.agent_steps);
    metrics::counter!("vsn_learner_episodes_total").increment(stats.episodes);
    metrics::counter!("vsn_learner_captured_total").increment(stats.captured);
    metrics::counter!("vsn_learner_appeared_total").increment(stats.appeared);
    if appeared > 0 {
        metrics::gauge!("vsn_learner_capture_ratio").set(captured as f64 / appeared as f64);
    }
    metrics::histogram!("vsn_learner_grad_norm").record(vitals.grad_norm);
    if let Some(noise) = vitals.noise_scale {
        metrics::gauge!("vsn_learner_gradient_noise_scale").set(noise);
        let efficiency = super::noise::batch_efficiency(noise, pushes as usize);
        metrics::gauge!("vsn_learner_batch_efficiency").set(efficiency);
    }
    // The batch's means are in the vitals; the summed stats hold counts only.
    metrics::gauge!("vsn_learner_policy_entropy").set(vitals.entropy);
    metrics::gauge!("vsn_learner_live_g_fraction").set(vitals.live_g_fraction);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_carry_the_recent_capture_ratio_and_the_vitals() {
        let counters = Counters::default();
        let mut mark = CaptureMark::default();
        assert_eq!(counters.record(0.0, &mut mark).recent_capture_pct, None, "nothing appeared yet");
        let stats = RolloutStats { agent_steps: 20, captured: 1, appeared: 4, ..RolloutStats::default() };
        let vitals = Vitals { entropy: 1.5, staleness: 2.0, ..Vitals::default() };
        counters.updated(1, 1, &stats, vitals);
        let record = counters.record(2.0, &mut mark);
        assert_eq!((record.version, record.updates, record.agent_steps), (1, 1, 20));
        assert_eq!((record.recent_capture_pct, record.vitals), (Some(25.0), vitals));
        counters.updated(2, 1, &RolloutStats { captured: 3, appeared: 4, ..RolloutStats::default() }, vitals);
        assert_eq!(counters.record(4.0, &mut mark).recent_capture_pct, Some(75.0), "since the last record only");
        counters.reject(Reason::Rate);
        counters.reject(Reason::Rate);
        counters.reject(Reason::Norm);
        let by_reason = counters.record(5.0, &mut mark).rejected_by_reason;
        assert_eq!(by_reason, BTreeMap::from([("norm".to_owned(), 1), ("rate".to_owned(), 2)]));
        // The line's keys are flat, as metrics.jsonl has always had them.
        let line = serde_json::to_value(counters.record(6.0, &mut mark)).unwrap();
        assert_eq!((line["entropy"].as_f64(), line["staleness"].as_f64()), (Some(1.5), Some(2.0)));
        assert!(line["recent_capture_pct"].is_null());
    }

    #[test]
    fn records_count_every_push_received_used_and_dropped_apart_from_updates() {
        let counters = Counters::default();
        let mut mark = CaptureMark::default();
        let rollout = RolloutStats { agent_steps: 160, ..RolloutStats::default() };
        for _ in 0..5 {
            counters.received(&rollout);
        }
        counters.dropped(Dropped::Stale);
        counters.dropped(Dropped::OverShare);
        counters.downweighted();
        let used = RolloutStats { agent_steps: 3 * 160, ..RolloutStats::default() };
        counters.updated(1, 3, &used, Vitals { batch_size: 3, ..Vitals::default() });
        let record = counters.record(1.0, &mut mark);
        assert_eq!((record.updates, record.pushes_applied, record.pushes_received), (1, 3, 5));
        assert_eq!((record.agent_steps_computed, record.agent_steps), (800, 480), "dropped pushes' steps count too");
        assert_eq!((record.stale_dropped, record.downweighted, record.vitals.batch_size), (1, 1, 3));
        let reasons = BTreeMap::from([("over_share".to_owned(), 1), ("stale".to_owned(), 1)]);
        assert_eq!(record.dropped_by_reason, reasons);
        assert_eq!(counters.gradients_dropped(), 2);
        // Every push received is used, dropped, or still waiting: here none waits.
        assert_eq!(record.pushes_received, record.pushes_applied + counters.gradients_dropped());
    }
}

//! The apply thread: the one owner of the global parameters and the optimizer. It takes accepted gradients in
//! order of arrival, drops those more than `max_staleness` versions old, clips, applies, bumps the version,
//! publishes the new weights and checkpoints every `checkpoint_every` updates and once more at the end.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use tokio::sync::{mpsc, oneshot, watch};
use vsn_common::config::TrainingConfig;
use vsn_common::optim::clip_to_norm;
use vsn_proto::v1::PushReply;

use super::counters::{Counters, Vitals};
use super::dedup::{Settled, SettledPushes};
use super::validate::Accepted;
use super::weights::WeightSnapshot;
use crate::checkpoint::{self, Checkpoint, CheckpointError};

/// What the apply thread receives: gradients, then one stop.
pub(super) enum ApplyMessage {
    /// An accepted push and where its outcome goes.
    Gradient(Accepted, oneshot::Sender<Outcome>),
    /// Everything queued before this is applied; then the final checkpoint.
    Stop,
    /// Panics the apply thread: how tests make it die.
    #[cfg(test)]
    Panic,
}

/// What became of one gradient: the reply (applied or dropped, and the version after it) and the weights of that
/// version, for a push that asked for them.
pub(super) struct Outcome {
    /// The reply, without weights.
    pub(super) reply: PushReply,
    /// The newest weights when the gradient was done with.
    pub(super) snapshot: Arc<WeightSnapshot>,
}

/// What the apply thread needs besides its queue.
pub(super) struct ApplySettings {
    /// The A3C settings: the clip and the learning-rate schedule.
    pub(super) training: TrainingConfig,
    /// Gradients more than this many versions old are dropped.
    pub(super) max_staleness: u64,
    /// Where checkpoints go.
    pub(super) checkpoint_dir: PathBuf,
    /// Updates between checkpoints (0: only the final one).
    pub(super) checkpoint_every: u64,
    /// Checkpoints kept.
    pub(super) keep_checkpoints: usize,
    /// This learner start's lineage, carried by every snapshot.
    pub(super) lineage: bytes::Bytes,
}

/// Applies gradients one at a time until `Stop`; then writes the final checkpoint and returns the state.
pub(super) fn apply_loop(
    mut state: Checkpoint,
    settings: ApplySettings,
    requests: &mut mpsc::Receiver<ApplyMessage>,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
) -> Result<Checkpoint, CheckpointError> {
    let dir = &settings.checkpoint_dir;
    let mut last_saved = state.version;
    let mut last_tried = state.version;
    // Outcomes of recent pushes by identity: in this thread, so that checking and applying are one step.
    let mut settled = SettledPushes::default();
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    while let Some(message) = requests.blocking_recv() {
        let (mut push, reply) = match message {
            ApplyMessage::Gradient(push, reply) => (push, reply),
            ApplyMessage::Stop => break,
            #[cfg(test)]
            ApplyMessage::Panic => panic!("the apply thread was told to panic"),
        };
        if let Some(first) = push.id.as_ref().and_then(|id| settled.find(id)) {
            // Sent again after its reply was lost: answer with what happened the first time, apply nothing.
            counters.duplicates.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("vsn_learner_duplicate_pushes_total").increment(1);
            let sequence = push.id.as_ref().map_or(0, |id| id.sequence);
            tracing::info!(actor = %push.actor_id, sequence, applied = first.applied, version = first.version, "duplicate push answered with its first outcome");
            let snapshot = publish.borrow().clone();
            let reply_to = PushReply { applied: first.applied, version: first.version, weights: None, duplicate: true };
            let _ = reply.send(Outcome { reply: reply_to, snapshot });
            continue;
        }
        let staleness = state.version - push.base_version.min(state.version);
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        if staleness > settings.max_staleness {
            counters.stale_dropped.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("vsn_learner_stale_dropped_total").increment(1);
            let base = push.base_version;
            tracing::info!(actor = %push.actor_id, staleness, base, max = settings.max_staleness, "stale gradient dropped");
            if let Some(id) = push.id.take() {
                settled.record(id, Settled { applied: false, version: state.version });
            }
            let snapshot = publish.borrow().clone();
            let reply_to = PushReply { applied: false, version: state.version, ..PushReply::default() };
            let _ = reply.send(Outcome { reply: reply_to, snapshot });
            continue;
        }
        clip_to_norm(&mut push.gradient, push.norm, settings.training.max_grad_norm);
        let lr = settings.training.lr_at(state.updates);
        state.optimizer.apply(&settings.training, lr, &mut state.params, &push.gradient);
        state.version += 1;
        state.updates += 1;
        let snapshot = Arc::new(WeightSnapshot::new(state.version, &state.params, settings.lineage.clone()));
        publish.send_replace(snapshot.clone());

        let stats = push.stats;
        let vitals = Vitals {
            entropy: stats.entropy,
            grad_norm: push.norm,
            live_g_fraction: stats.live_g_fraction,
            summed_feature_norm: stats.summed_feature_norm,
            value_loss: stats.value_loss,
            staleness,
        };
        counters.applied(state.version, &stats, vitals);
        if let Some(id) = push.id.take() {
            settled.record(id, Settled { applied: true, version: state.version });
        }
        let reply_to = PushReply { applied: true, version: state.version, ..PushReply::default() };
        let _ = reply.send(Outcome { reply: reply_to, snapshot });

        if settings.checkpoint_every > 0 && state.version - last_tried >= settings.checkpoint_every {
            last_tried = state.version;
            match checkpoint::save(dir, &state, settings.keep_checkpoints) {
                Ok(_) => last_saved = state.version,
                Err(error) => {
                    // A full disk or an I/O error must not stop training: say so now, count it, and try again
                    // at the next interval. The final checkpoint at shutdown is not optional.
                    counters.checkpoint_failed();
                    tracing::error!(
                        %error,
                        version = state.version,
                        last_saved,
                        "checkpoint write failed; training goes on and the next interval tries again"
                    );
                }
            }
        }
    }
    if state.version != last_saved || checkpoint::list(dir)?.is_empty() {
        let path = checkpoint::save(dir, &state, settings.keep_checkpoints)?;
        tracing::info!(path = %path.display(), version = state.version, "final checkpoint written");
    }
    Ok(state)
}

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
use super::validate::Accepted;
use super::weights::WeightSnapshot;
use crate::checkpoint::{self, Checkpoint, CheckpointError};

/// What the apply thread receives: gradients, then one stop.
pub(super) enum ApplyMessage {
    /// An accepted push and where its outcome goes.
    Gradient(Accepted, oneshot::Sender<Outcome>),
    /// Everything queued before this is applied; then the final checkpoint.
    Stop,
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
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    while let Some(ApplyMessage::Gradient(mut push, reply)) = requests.blocking_recv() {
        let staleness = state.version - push.base_version.min(state.version);
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        if staleness > settings.max_staleness {
            counters.stale_dropped.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("vsn_learner_stale_dropped_total").increment(1);
            let base = push.base_version;
            tracing::info!(actor = %push.actor_id, staleness, base, max = settings.max_staleness, "stale gradient dropped");
            let snapshot = publish.borrow().clone();
            let _ = reply
                .send(Outcome { reply: PushReply { applied: false, version: state.version, weights: None }, snapshot });
            continue;
        }
        clip_to_norm(&mut push.gradient, push.norm, settings.training.max_grad_norm);
        let lr = settings.training.lr_at(state.updates);
        state.optimizer.apply(&settings.training, lr, &mut state.params, &push.gradient);
        state.version += 1;
        state.updates += 1;
        let snapshot = Arc::new(WeightSnapshot::new(state.version, &state.params));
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
        let _ =
            reply.send(Outcome { reply: PushReply { applied: true, version: state.version, weights: None }, snapshot });

        if settings.checkpoint_every > 0 && state.version - last_saved >= settings.checkpoint_every {
            checkpoint::save(dir, &state, settings.keep_checkpoints)?;
            last_saved = state.version;
        }
    }
    if state.version != last_saved || checkpoint::list(dir)?.is_empty() {
        let path = checkpoint::save(dir, &state, settings.keep_checkpoints)?;
        tracing::info!(path = %path.display(), version = state.version, "final checkpoint written");
    }
    Ok(state)
}

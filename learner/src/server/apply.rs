//! The apply thread: the one owner of the global parameters and the optimizer. It takes accepted gradients in
//! order of arrival (or, in the reproducible mode, in the round-robin order of `order`), answers a push sent
//! again with its first outcome, drops those more than `max_staleness` versions old, clips, applies, bumps the
//! version, publishes the new weights and checkpoints every `checkpoint_every` updates and once more at the end.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use tokio::sync::{mpsc, oneshot, watch};
use tonic::Status;
use vsn_common::config::TrainingConfig;
use vsn_common::optim::clip_to_norm;
use vsn_proto::v1::PushReply;

use super::Reproducible;
use super::counters::{Counters, Vitals};
use super::dedup::{Settled, SettledPushes};
use super::order::TurnOrder;
use super::validate::Accepted;
use super::weights::WeightSnapshot;
use crate::checkpoint::{self, Checkpoint, CheckpointError};

/// Where the outcome of one push goes: the outcome, or a refusal the apply thread makes (a reproducible run's slot
/// with too many pushes waiting).
pub(super) type ReplyTo = oneshot::Sender<Result<Outcome, Status>>;

/// What the apply thread receives: gradients, then one stop.
pub(super) enum ApplyMessage {
    /// An accepted push and where its outcome goes.
    Gradient(Accepted, ReplyTo),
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
    /// The reproducible mode's slots and update budget; pushes in order of arrival when `None`.
    pub(super) reproducible: Option<Reproducible>,
}

/// Applies gradients one at a time until `Stop`; then writes the final checkpoint and returns the state.
pub(super) fn apply_loop(
    state: Checkpoint,
    settings: ApplySettings,
    requests: &mut mpsc::Receiver<ApplyMessage>,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
) -> Result<Checkpoint, CheckpointError> {
    let mut order = settings.reproducible.map(|run| InOrder {
        turns: TurnOrder::new(run.slots, state.version),
        end: run.updates.map(|updates| state.updates + updates),
        out_of_step: false,
    });
    let mut applier = Applier {
        last_saved: state.version,
        last_tried: state.version,
        state,
        settings,
        settled: SettledPushes::default(),
        publish,
        counters,
    };
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    while let Some(message) = requests.blocking_recv() {
        let (push, reply) = match message {
            ApplyMessage::Gradient(push, reply) => (push, reply),
            ApplyMessage::Stop => break,
            #[cfg(test)]
            ApplyMessage::Panic => panic!("the apply thread was told to panic"),
        };
        let Some(reply) = applier.answered_before(&push, reply) else { continue };
        match &mut order {
            Some(order) => order.arrive(&mut applier, push, reply),
            None => {
                let staleness = applier.staleness(&push);
                if staleness > applier.settings.max_staleness {
                    applier.counters.stale_dropped.fetch_add(1, Ordering::Relaxed);
                    metrics::counter!("vsn_learner_stale_dropped_total").increment(1);
                    let (base, max) = (push.base_version, applier.settings.max_staleness);
                    tracing::info!(actor = %push.actor_id, staleness, base, max, "stale gradient dropped");
                    applier.not_applied(push, reply);
                } else {
                    applier.apply(push, reply, staleness);
                }
            }
        }
    }
    applier.finish()
}

/// The reproducible mode's state in the apply thread.
struct InOrder {
    turns: TurnOrder<(Accepted, ReplyTo)>,
    /// The update count at which the run is complete: pushes after it are answered "not applied".
    end: Option<u64>,
    /// Whether a push out of step was seen (said once).
    out_of_step: bool,
}

impl InOrder {
    /// Queues `push` for its slot's turn and settles every push whose turn has come.
    fn arrive(&mut self, applier: &mut Applier, push: Accepted, reply: ReplyTo) {
        let slot = push.slot.expect("the service gives every push of a reproducible run its slot");
        if let Err(((_, reply), full)) = self.turns.wait(slot, (push, reply)) {
            let _ = reply.send(Err(Status::resource_exhausted(full.to_string())));
            return;
        }
        while let Some(turn) = self.turns.take_turn() {
            let (push, reply) = turn.item;
            // A push sent again while its first copy waited: the first copy's outcome, without taking a turn.
            let Some(reply) = applier.answered_before(&push, reply) else { continue };
            if self.end.is_some_and(|end| applier.state.updates >= end) {
                applier.not_applied(push, reply);
            } else if push.base_version != turn.expected_base {
                applier.counters.out_of_step.fetch_add(1, Ordering::Relaxed);
                metrics::counter!("vsn_learner_out_of_step_total").increment(1);
                if !self.out_of_step {
                    self.out_of_step = true;
                    tracing::warn!(
                        actor = %push.actor_id,
                        slot = turn.slot,
                        base = push.base_version,
                        expected = turn.expected_base,
                        "a push was computed from other weights than the reproducible order implies (an actor \
                         restarted or was refused); it is not applied, training goes on, and this run is no longer \
                         reproducible"
                    );
                }
                applier.not_applied(push, reply);
            } else {
                let staleness = applier.staleness(&push);
                applier.apply(push, reply, staleness);
            }
            self.turns.done(turn.slot, applier.state.version);
        }
    }
}

/// The global state and what applies to it.
struct Applier {
    state: Checkpoint,
    settings: ApplySettings,
    /// Outcomes of recent pushes by identity: in this thread, so that checking and applying are one step.
    settled: SettledPushes,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
    /// The version of the newest checkpoint written.
    last_saved: u64,
    /// The version at which a checkpoint was last tried.
    last_tried: u64,
}

impl Applier {
    /// Versions between `push`'s base and the current weights.
    fn staleness(&self, push: &Accepted) -> u64 {
        let staleness = self.state.version - push.base_version.min(self.state.version);
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        staleness
    }

    /// Answers `push` with its first outcome when it was settled before (sent again after its reply was lost);
    /// gives `reply` back when it was not.
    fn answered_before(&mut self, push: &Accepted, reply: ReplyTo) -> Option<ReplyTo> {
        let Some(first) = push.id.as_ref().and_then(|id| self.settled.find(id)) else { return Some(reply) };
        self.counters.duplicates.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_duplicate_pushes_total").increment(1);
        let sequence = push.id.as_ref().map_or(0, |id| id.sequence);
        tracing::info!(actor = %push.actor_id, sequence, applied = first.applied, version = first.version, "duplicate push answered with its first outcome");
        let answer = PushReply { applied: first.applied, version: first.version, weights: None, duplicate: true };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
        None
    }

    /// Settles `push` without applying it (stale, out of step, or after the run's last update): remembered by
    /// identity, answered with the current version and weights.
    fn not_applied(&mut self, mut push: Accepted, reply: ReplyTo) {
        let version = self.state.version;
        if let Some(id) = push.id.take() {
            self.settled.record(id, Settled { applied: false, version });
        }
        let answer = PushReply { applied: false, version, ..PushReply::default() };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
    }

    /// Clips and applies `push`, publishes the new version, answers, and checkpoints when one is due.
    fn apply(&mut self, mut push: Accepted, reply: ReplyTo, staleness: u64) {
        let training = &self.settings.training;
        let state = &mut self.state;
        clip_to_norm(&mut push.gradient, push.norm, training.max_grad_norm);
        let lr = training.lr_at(state.updates);
        state.optimizer.apply(training, lr, &mut state.params, &push.gradient);
        state.version += 1;
        state.updates += 1;
        let snapshot = Arc::new(WeightSnapshot::new(state.version, &state.params, self.settings.lineage.clone()));
        self.publish.send_replace(snapshot.clone());

        let stats = push.stats;
        let vitals = Vitals {
            entropy: stats.entropy,
            grad_norm: push.norm,
            live_g_fraction: stats.live_g_fraction,
            summed_feature_norm: stats.summed_feature_norm,
            value_loss: stats.value_loss,
            staleness,
            learning_rate: lr,
        };
        self.counters.applied(state.version, &stats, vitals);
        if let Some(id) = push.id.take() {
            self.settled.record(id, Settled { applied: true, version: state.version });
        }
        let answer = PushReply { applied: true, version: state.version, ..PushReply::default() };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot }));
        self.checkpoint_if_due();
    }

    /// Writes a checkpoint every `checkpoint_every` updates. A full disk or an I/O error must not stop training:
    /// it is said now, counted, and tried again at the next interval.
    fn checkpoint_if_due(&mut self) {
        let (every, version) = (self.settings.checkpoint_every, self.state.version);
        if every == 0 || version - self.last_tried < every {
            return;
        }
        self.last_tried = version;
        match checkpoint::save(&self.settings.checkpoint_dir, &self.state, self.settings.keep_checkpoints) {
            Ok(_) => self.last_saved = version,
            Err(error) => {
                self.counters.checkpoint_failed();
                tracing::error!(
                    %error,
                    version,
                    last_saved = self.last_saved,
                    "checkpoint write failed; training goes on and the next interval tries again"
                );
            }
        }
    }

    /// The final checkpoint (not optional: its failure is the thread's), and the state.
    fn finish(self) -> Result<Checkpoint, CheckpointError> {
        let dir = &self.settings.checkpoint_dir;
        if self.state.version != self.last_saved || checkpoint::list(dir)?.is_empty() {
            let path = checkpoint::save(dir, &self.state, self.settings.keep_checkpoints)?;
            tracing::info!(path = %path.display(), version = self.state.version, "final checkpoint written");
        } else {
            // The interval's checkpoint was of this very version: said too, so that a stop always says where the
            // final state is.
            tracing::info!(version = self.state.version, "final checkpoint written already, at the last interval");
        }
        Ok(self.state)
    }
}

//! The apply thread: the one owner of the global parameters and the optimizer. It takes accepted gradients in
//! order of arrival (or, in the reproducible mode, in the round-robin order of `order`), answers a push sent
//! again with its first outcome, gathers the others into batches by the rule of `aggregate` (dropping those more
//! than `max_staleness` versions old), and applies each batch's weighted mean as one optimizer step: it bumps the
//! version, publishes the new weights, answers every push of the batch, and checkpoints every `checkpoint_every`
//! versions and once more at the end. In the reproducible mode a batch is a round of one push per slot.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use tokio::sync::{mpsc, oneshot, watch};
use tonic::Status;
use vsn_common::a3c::RolloutStats;
use vsn_common::config::TrainingConfig;
use vsn_common::optim::clip_to_norm;
use vsn_proto::v1::PushReply;

use super::Reproducible;
use super::aggregate::{AggregationRule, Batch, BatchClock, Deferred, Member, Taken};
use super::counters::{Counters, Dropped, Vitals};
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
    /// How pushes are gathered into updates, weighted and dropped.
    pub(super) aggregation: AggregationRule,
    /// Where checkpoints go.
    pub(super) checkpoint_dir: PathBuf,
    /// Versions between checkpoints (0: only the final one).
    pub(super) checkpoint_every: u64,
    /// Checkpoints kept.
    pub(super) keep_checkpoints: usize,
    /// This learner start's lineage, carried by every snapshot.
    pub(super) lineage: bytes::Bytes,
    /// The reproducible mode's slots and gradient budget; pushes in order of arrival when `None`.
    pub(super) reproducible: Option<Reproducible>,
}

/// A push in the open batch: what its update needs besides the gradient (already in the batch's sum).
struct Joined {
    stats: RolloutStats,
    /// Its global norm before the clip.
    norm: f64,
    id: Option<super::dedup::PushId>,
    reply: ReplyTo,
}

/// Gathers and applies gradients until `Stop`; then applies what is gathered, writes the final checkpoint and
/// returns the state. `timer` is a current-thread runtime with a clock, for a batch's quorum wait.
pub(super) fn apply_loop(
    state: Checkpoint,
    settings: ApplySettings,
    requests: &mut mpsc::Receiver<ApplyMessage>,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
    timer: &tokio::runtime::Runtime,
) -> Result<Checkpoint, CheckpointError> {
    let mut order = settings.reproducible.map(|run| InOrder {
        turns: TurnOrder::new(run.slots, state.version),
        end: run.updates.map(|updates| state.updates + updates),
        out_of_step: false,
        unapplied: Vec::new(),
    });
    // Squares of each push only when the rule's statistics take them.
    let keep_squares = settings.training.batch_lr_scaling.single_gradient_statistics();
    let mut applier = Applier {
        last_saved: state.version,
        last_tried: state.version,
        state,
        settings,
        settled: SettledPushes::default(),
        publish,
        counters,
        batch: Batch::new(keep_squares),
        deferred: Deferred::default(),
    };
    let mut clock = BatchClock::default();
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    loop {
        let target = match order {
            Some(_) => usize::MAX,
            None => applier.settings.aggregation.batch_size(applier.counters.subscribers.load(Ordering::Relaxed)),
        };
        if applier.batch.len() >= target {
            applier.apply_batch();
            continue;
        }
        let message = match (applier.batch.opened(), &order) {
            // A batch waits for its quorum no longer than the deadline, so stragglers never hold an update.
            (Some(opened), None) => {
                let deadline = applier.settings.aggregation.deadline(&clock, opened, target);
                let deadline = tokio::time::Instant::from_std(deadline);
                // The timer is made inside the runtime, which owns the clock.
                match timer.block_on(async { tokio::time::timeout_at(deadline, requests.recv()).await }) {
                    Ok(message) => message,
                    Err(_elapsed) => {
                        applier.apply_batch();
                        continue;
                    }
                }
            }
            _ => requests.blocking_recv(),
        };
        let (push, reply) = match message {
            Some(ApplyMessage::Gradient(push, reply)) => (push, reply),
            Some(ApplyMessage::Stop) | None => break,
            #[cfg(test)]
            Some(ApplyMessage::Panic) => panic!("the apply thread was told to panic"),
        };
        clock.arrived(Instant::now());
        applier.counters.received(&push.stats);
        let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
        match &mut order {
            Some(order) => order.arrive(&mut applier, push, reply),
            None => applier.offer(push, reply),
        }
    }
    // A reproducible run's round cut short by the stop is not applied: which slots had their turn depends on
    // timing, and the final checkpoint must not.
    if order.is_some() {
        applier.abandon_batch();
    }
    // What is gathered, and every push still waiting for a later batch, is applied before the final checkpoint.
    while !applier.batch.is_empty() || !applier.deferred.is_empty() {
        if applier.batch.is_empty() {
            let waiting = applier.deferred.take_all();
            for (_, (push, reply)) in waiting {
                let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
                applier.offer(push, reply);
            }
        }
        applier.apply_batch();
    }
    applier.finish()
}

/// The reproducible mode's state in the apply thread.
struct InOrder {
    turns: TurnOrder<(Accepted, ReplyTo)>,
    /// The gradient count at which the run is complete: pushes after it are answered "not applied".
    end: Option<u64>,
    /// Whether a push out of step was seen (said once).
    out_of_step: bool,
    /// Pushes of this round that are out of step: answered "not applied" once the round is, with its weights, so
    /// that their next push is in step.
    unapplied: Vec<(Accepted, ReplyTo)>,
}

impl InOrder {
    /// Queues `push` for its slot's turn, settles every push whose turn has come, and applies each round (one push
    /// per slot, in slot order) as one update.
    fn arrive(&mut self, applier: &mut Applier, push: Accepted, reply: ReplyTo) {
        let slot = push.slot.expect("the service gives every push of a reproducible run its slot");
        if let Err(((_, reply), full)) = self.turns.wait(slot, (push, reply)) {
            let _ = reply.send(Err(Status::resource_exhausted(full.to_string())));
            return;
        }
        while let Some(turn) = self.turns.take_turn() {
            let (push, reply) = turn.item;
            // A push sent again while its first copy waited: the first copy's outcome, without taking a turn.
            let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
            if self.end.is_some_and(|end| applier.state.updates >= end) {
                applier.not_applied(push, reply, Dropped::AfterEnd);
            } else if push.base_version != turn.expected_base {
                applier.counters.dropped(Dropped::OutOfStep);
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
                self.unapplied.push((push, reply));
            } else {
                let staleness = applier.staleness(&push);
                applier.join(push, reply, staleness);
            }
            if self.turns.done() {
                applier.apply_batch();
                for (push, reply) in self.unapplied.drain(..) {
                    applier.settle_unapplied(push, reply);
                }
                self.turns.round_applied(applier.state.version);
            }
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
    /// The pushes gathered for the next update.
    batch: Batch<Joined>,
    /// Pushes whose actor has one in the open batch, waiting for a later one.
    deferred: Deferred<(Accepted, ReplyTo)>,
}

impl Applier {
    /// Versions between `push`'s base and the current weights.
    fn staleness(&self, push: &Accepted) -> u64 {
        self.state.version - push.base_version.min(self.state.version)
    }

    /// Answers `push` with its first outcome when it was settled before (sent again after its reply was lost) and
    /// gives `None`; gives `reply` back, still to be answered, when it was not.
    fn reply_unless_settled(&mut self, push: &Accepted, reply: ReplyTo) -> Option<ReplyTo> {
        let Some(first) = push.id.as_ref().and_then(|id| self.settled.find(id)) else { return Some(reply) };
        self.counters.duplicates.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("vsn_learner_duplicate_pushes_total").increment(1);
        let sequence = push.id.as_ref().map_or(0, |id| id.sequence);
        tracing::info!(actor = %push.actor_id, sequence, applied = first.applied, version = first.version, "duplicate push answered with its first outcome");
        let answer = PushReply { applied: first.applied, version: first.version, weights: None, duplicate: true };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
        None
    }

    /// Takes a push in order of arrival: dropped when too stale, kept for a later batch when its actor has one in
    /// the open batch, else joined to it.
    fn offer(&mut self, push: Accepted, reply: ReplyTo) {
        let staleness = self.staleness(&push);
        let rule = self.settings.aggregation;
        if staleness > rule.max_staleness {
            let (base, max) = (push.base_version, rule.max_staleness);
            tracing::info!(actor = %push.actor_id, staleness, base, max, "stale gradient dropped");
            self.not_applied(push, reply, Dropped::Stale);
        } else if self.batch.has(&push.actor_id) {
            if let Err((push, reply)) = self.deferred.defer(push.actor_id.clone(), (push, reply)) {
                tracing::info!(actor = %push.actor_id, "push not used: its actor already has pushes waiting for the next updates");
                self.not_applied(push, reply, Dropped::OverShare);
            }
        } else {
            self.join(push, reply, staleness);
        }
    }

    /// Clips `push` and adds it to the open batch with its staleness weight.
    fn join(&mut self, mut push: Accepted, reply: ReplyTo, staleness: u64) {
        clip_to_norm(&mut push.gradient, push.norm, self.settings.training.max_grad_norm);
        let weight = self.settings.aggregation.weight(staleness);
        if weight < 1.0 {
            self.counters.downweighted();
        }
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        let joined = Joined { stats: push.stats, norm: push.norm, id: push.id.take(), reply };
        self.batch.add(Member { actor_id: push.actor_id, staleness, weight, item: joined }, &push.gradient);
    }

    /// Settles `push` without applying it (for `why`): counted, remembered by identity, answered with the current
    /// version and weights.
    fn not_applied(&mut self, push: Accepted, reply: ReplyTo, why: Dropped) {
        self.counters.dropped(why);
        self.settle_unapplied(push, reply);
    }

    /// Remembers `push` as not applied and answers it with the current version and weights (its count is the
    /// caller's).
    fn settle_unapplied(&mut self, mut push: Accepted, reply: ReplyTo) {
        self.answer_unapplied(push.id.take(), reply);
    }

    /// Records the push of identity `id` as not applied and answers `reply` with the current version and weights.
    fn answer_unapplied(&mut self, id: Option<super::dedup::PushId>, reply: ReplyTo) {
        let version = self.state.version;
        if let Some(id) = id {
            self.settled.record(id, Settled { applied: false, version });
        }
        let answer = PushReply { applied: false, version, ..PushReply::default() };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
    }

    /// Answers every push of the open batch "not applied" and empties it.
    fn abandon_batch(&mut self) {
        for member in self.batch.take().members {
            self.counters.dropped(Dropped::AfterEnd);
            self.answer_unapplied(member.item.id, member.item.reply);
        }
    }

    /// Applies the open batch's mean as one optimizer step (nothing when it is empty), publishes the new version,
    /// answers its pushes, checkpoints when one is due, and opens the next batch with the pushes that waited.
    fn apply_batch(&mut self) {
        if self.batch.is_empty() {
            return;
        }
        let Taken { mean, mean_square, members } = self.batch.take();
        let n = members.len();
        let training = &self.settings.training;
        let state = &mut self.state;
        let lr = training.lr_for_batch(state.updates, n);
        state.optimizer.apply_mean(training, lr, &mut state.params, &mean, mean_square.as_deref(), n as u64);
        state.version += 1;
        state.updates += n as u64;
        let snapshot =
            Arc::new(WeightSnapshot::new(state.version, state.updates, &state.params, self.settings.lineage.clone()));
        self.publish.send_replace(snapshot.clone());

        let mut stats = RolloutStats::default();
        let mut vitals = Vitals { batch_size: n as u64, learning_rate: lr, ..Vitals::default() };
        let mean = 1.0 / n as f64;
        for member in &members {
            let s = &member.item.stats;
            (stats.agent_steps, stats.episodes) = (stats.agent_steps + s.agent_steps, stats.episodes + s.episodes);
            (stats.captured, stats.appeared) = (stats.captured + s.captured, stats.appeared + s.appeared);
            vitals.entropy += s.entropy * mean;
            vitals.live_g_fraction += s.live_g_fraction * mean;
            vitals.summed_feature_norm += s.summed_feature_norm * mean;
            vitals.value_loss += s.value_loss * mean;
            vitals.grad_norm += member.item.norm * mean;
            vitals.staleness += member.staleness as f64 * mean;
        }
        self.counters.updated(state.version, n as u64, &stats, vitals);
        let version = state.version;
        for member in members {
            let Joined { id, reply, .. } = member.item;
            if let Some(id) = id {
                self.settled.record(id, Settled { applied: true, version });
            }
            let answer = PushReply { applied: true, version, ..PushReply::default() };
            let _ = reply.send(Ok(Outcome { reply: answer, snapshot: snapshot.clone() }));
        }
        self.checkpoint_if_due();
        for (_, (push, reply)) in self.deferred.take_one_each() {
            let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
            self.offer(push, reply);
        }
    }

    /// Writes a checkpoint every `checkpoint_every` versions. A full disk or an I/O error must not stop training:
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

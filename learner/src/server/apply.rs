//! The apply thread: the one owner of the global parameters and the optimizer. It takes accepted gradients in
//! order of arrival (or, in the reproducible mode, in the round-robin order of `order`), answers a push sent
//! again with its first outcome, gathers the others into batches by the rule of `aggregate` (dropping those more
//! than `max_staleness` versions old), and applies each batch's weighted mean as one optimizer step: it bumps the
//! version, publishes the new weights, answers every push of the batch, and checkpoints every `checkpoint_every`
//! versions (by the writer thread of `writer`) and once more at the end. In the reproducible mode a batch is a
//! round of one push per slot.
//!
//! The thread fails, and with it the learner, only for what training cannot go on from: an update that turns the
//! parameters or the optimizer state non-finite (it is never published or saved), `max_checkpoint_failures`
//! checkpoint writes failing in a row (the writer's report), or a final checkpoint that cannot be written.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use thiserror::Error;

use tokio::sync::{mpsc, oneshot, watch};
use tonic::Status;
use vsn_common::a3c::RolloutStats;
use vsn_common::config::TrainingConfig;
use vsn_common::optim::clip_to_norm;
use vsn_proto::v1::PushReply;

use super::Reproducible;
use super::aggregate::{AggregationRule, Batch, BatchClock, Deferred, MAX_DEFERRED_PER_ACTOR, Member, Taken, Waiting};
use super::counters::{Counters, Dropped, Vitals};
use super::dedup::{Settled, SettledPushes};
use super::noise::NoiseScale;
use super::order::TurnOrder;
use super::rate::StreamSlots;
use super::share::{ClientShares, MAX_SHARE_WAIT};
use super::validate::Accepted;
use super::weights::WeightSnapshot;
use super::writer::{CheckpointWriter, Offer};
use vsn_artifacts::checkpoint::{Checkpoint, CheckpointError};

/// Why the apply thread stopped before it was told to: what training cannot go on from.
#[derive(Debug, Error)]
pub enum ApplyError {
    /// An update made the parameters or the optimizer's statistics infinite or NaN. It was not published or
    /// saved: the newest checkpoint holds the last finite state.
    #[error(
        "the update to version {version} ({gradients} gradients) made {what} non-finite, so it was neither \
         published nor saved; with the gradient clip (training.max_grad_norm) or the norm limit \
         (--max-gradient-norm) off, one huge gradient overflows f32"
    )]
    NonFinite {
        /// The version the update would have made.
        version: u64,
        /// Gradients the update averaged.
        gradients: usize,
        /// "the parameters" or "the optimizer state".
        what: &'static str,
    },
    /// Checkpoint writes failed this many times in a row: the learner stops rather than train on with nothing
    /// saved (its newest checkpoint is on disk), so that an orchestrator restarts it and an operator sees it.
    #[error(
        "{failures} checkpoint writes in a row failed (the last, of version {version}: {last}); the learner stops \
         rather than train on with nothing saved (--max-checkpoint-failures)"
    )]
    CheckpointsFailing {
        /// Failures in a row.
        failures: u32,
        /// The version of the last write tried.
        version: u64,
        /// The last failure.
        last: CheckpointError,
    },
    /// The final checkpoint could not be written.
    #[error("the final checkpoint: {0}")]
    FinalCheckpoint(#[from] CheckpointError),
}

/// Where the outcome of one push goes: the outcome, or a refusal the apply thread makes (a reproducible run's slot
/// with too many pushes waiting).
pub(super) type ReplyTo = oneshot::Sender<Result<Outcome, Status>>;

/// What the apply thread receives: gradients, then one stop.
pub(super) enum ApplyMessage {
    /// An accepted push and where its outcome goes.
    Gradient(Accepted, ReplyTo),
    /// Everything queued before this is applied; then the final checkpoint.
    Stop,
    /// What training cannot go on from, found beside the apply thread (by the checkpoint writer): the thread
    /// fails with it.
    Failed(ApplyError),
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
    /// The thread that writes checkpoints.
    pub(super) writer: CheckpointWriter,
    /// Versions between checkpoints (0: only the final one).
    pub(super) checkpoint_every: u64,
    /// This learner start's lineage, carried by every snapshot.
    pub(super) lineage: bytes::Bytes,
    /// The reproducible mode's slots and gradient budget; pushes in order of arrival when `None`.
    pub(super) reproducible: Option<Reproducible>,
    /// The weight streams each client holds open: its weight in the clients' shares.
    pub(super) streams: Arc<StreamSlots>,
    /// How long a reproducible round may wait for a slot's push before the slots it waits for are said.
    pub(super) stall_limit: std::time::Duration,
}

/// How often a reproducible run looks at the slots its round waits for.
const SLOT_CHECK: std::time::Duration = std::time::Duration::from_secs(1);

/// Why the apply thread woke without a message.
#[derive(Clone, Copy)]
enum Wake {
    /// The open batch's deadline.
    Batch,
    /// A push waiting over its client's share has waited its longest.
    Deferred,
    /// Time to look at a reproducible round's slots.
    Slots,
    /// Time to see whether the writer is free for a postponed checkpoint.
    Checkpoint,
}

/// How often a postponed checkpoint looks for a free writer.
const CATCH_UP_CHECK: std::time::Duration = std::time::Duration::from_millis(20);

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
) -> Result<Checkpoint, ApplyError> {
    let mut order = settings.reproducible.map(|run| InOrder {
        turns: TurnOrder::new(run.slots, state.version),
        end: run.updates.map(|updates| state.updates + updates),
        out_of_step: false,
        unapplied: Vec::new(),
        progress: (0, Instant::now()),
        said_missing: false,
    });
    // Squares of each push only when the rule's statistics take them.
    let keep_squares = settings.training.batch_lr_scaling.single_gradient_statistics();
    let mut applier = Applier {
        last_tried: state.version,
        state,
        settings,
        settled: SettledPushes::default(),
        publish,
        counters,
        batch: Batch::new(keep_squares),
        deferred: Deferred::default(),
        shares: ClientShares::default(),
        checkpoint_due: false,
        noise: NoiseScale::default(),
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
            applier.apply_batch()?;
            continue;
        }
        // A batch waits for its quorum no longer than the deadline, so stragglers never hold an update; with no
        // batch open, a push waiting over its client's share waits no longer than `MAX_SHARE_WAIT`.
        // A reproducible round is looked at every second, so that the slots it waits for are said.
        let wake = match (applier.batch.opened(), &order) {
            (Some(opened), None) => Some((applier.settings.aggregation.deadline(&clock, opened, target), Wake::Batch)),
            (None, None) => applier.deferred.oldest().map(|since| (since + MAX_SHARE_WAIT, Wake::Deferred)),
            (_, Some(_)) => Some((Instant::now() + SLOT_CHECK, Wake::Slots)),
        };
        applier.catch_up();
        let wake = match wake {
            _ if !applier.checkpoint_due => wake,
            Some((at, why)) if at <= Instant::now() + CATCH_UP_CHECK => Some((at, why)),
            _ => Some((Instant::now() + CATCH_UP_CHECK, Wake::Checkpoint)),
        };
        let message = match wake {
            Some((at, why)) => {
                let at = tokio::time::Instant::from_std(at);
                // The timer is made inside the runtime, which owns the clock.
                match (timer.block_on(async { tokio::time::timeout_at(at, requests.recv()).await }), why) {
                    (Ok(message), _) => message,
                    (Err(_elapsed), Wake::Batch) => {
                        applier.apply_batch()?;
                        continue;
                    }
                    (Err(_elapsed), Wake::Deferred) => {
                        applier.retry_deferred();
                        continue;
                    }
                    (Err(_elapsed), Wake::Checkpoint) => continue,
                    (Err(_elapsed), Wake::Slots) => {
                        if let Some(order) = &mut order {
                            order.watch_slots(&applier.counters, applier.settings.stall_limit);
                        }
                        continue;
                    }
                }
            }
            None => requests.blocking_recv(),
        };
        let (push, reply) = match message {
            Some(ApplyMessage::Gradient(push, reply)) => (push, reply),
            Some(ApplyMessage::Stop) | None => break,
            Some(ApplyMessage::Failed(error)) => return Err(error),
        };
        let now = Instant::now();
        clock.arrived(now);
        applier.counters.received(&push.stats);
        applier.shares.arrived(&push.client, now);
        let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
        match &mut order {
            Some(order) => {
                order.arrive(&mut applier, push, reply)?;
                order.watch_slots(&applier.counters, applier.settings.stall_limit);
            }
            None => applier.offer(push, reply, now),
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
            // Nothing waits for its share any longer: the run is ending.
            let waited = Instant::now().checked_sub(MAX_SHARE_WAIT).unwrap_or_else(Instant::now);
            for waiting in applier.deferred.take_all() {
                let (push, reply) = waiting.item;
                let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
                applier.offer(push, reply, waited);
            }
        }
        applier.apply_batch()?;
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
    /// The turns taken when last looked at, and since when they stand.
    progress: (u64, Instant),
    /// Whether the slots the round waits for were said.
    said_missing: bool,
}

impl InOrder {
    /// Says (once), exports and, once the round moves again, clears which slots the round has waited for longer
    /// than `limit`: a slot whose actor never pushes holds the whole run.
    fn watch_slots(&mut self, counters: &Counters, limit: std::time::Duration) {
        let (now, turns) = (Instant::now(), self.turns.turns());
        if turns != self.progress.0 {
            self.progress = (turns, now);
            if std::mem::take(&mut self.said_missing) {
                *counters.missing_slots.lock().expect("counters lock") = (Vec::new(), 0.0);
                metrics::gauge!("vsn_learner_reproducible_slots_missing").set(0.0);
                tracing::info!("the reproducible round moves again: every slot it waited for has pushed");
            }
            return;
        }
        let waited = now.saturating_duration_since(self.progress.1);
        let missing = self.turns.waiting_for();
        if waited < limit || missing.is_empty() {
            return;
        }
        metrics::gauge!("vsn_learner_reproducible_slots_missing").set(missing.len() as f64);
        if !self.said_missing {
            self.said_missing = true;
            tracing::warn!(
                slots = ?missing,
                waited_s = waited.as_secs(),
                "the reproducible run waits for slots whose actors have not pushed: each round needs a push of every \
                 slot, so nothing is applied until they do (start or restart those actors)"
            );
        }
        *counters.missing_slots.lock().expect("counters lock") = (missing, waited.as_secs_f64());
    }

    /// Queues `push` for its slot's turn, settles every push whose turn has come, and applies each round (one push
    /// per slot, in slot order) as one update.
    fn arrive(&mut self, applier: &mut Applier, push: Accepted, reply: ReplyTo) -> Result<(), ApplyError> {
        let slot = push.slot.expect("the service gives every push of a reproducible run its slot");
        if let Err(((_, reply), full)) = self.turns.wait(slot, (push, reply)) {
            let _ = reply.send(Err(Status::resource_exhausted(full.to_string())));
            return Ok(());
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
                applier.apply_batch()?;
                for (push, reply) in self.unapplied.drain(..) {
                    applier.settle_unapplied(push, reply);
                }
                self.turns.round_applied(applier.state.version);
            }
        }
        Ok(())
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
    /// The version at which a checkpoint was last handed to the writer (or found it busy).
    last_tried: u64,
    /// The pushes gathered for the next update.
    batch: Batch<Joined>,
    /// Pushes whose actor has one in the open batch, waiting for a later one.
    deferred: Deferred<(Accepted, ReplyTo)>,
    /// Each client's share of the recent gradients used.
    shares: ClientShares,
    /// A checkpoint interval was met while the writer was busy: the newest state goes to it once it is free.
    checkpoint_due: bool,
    /// The gradient noise scale of the pushes, estimated from the updates.
    noise: NoiseScale,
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

    /// Takes a push in order of arrival (it first arrived at `since`): dropped when too stale, kept for a later
    /// batch when its actor has one in the open batch or its client is over its share (the latter at most
    /// `MAX_SHARE_WAIT` since it arrived), else joined to the open batch.
    fn offer(&mut self, push: Accepted, reply: ReplyTo, since: Instant) {
        let staleness = self.staleness(&push);
        let rule = self.settings.aggregation;
        if staleness > rule.max_staleness {
            let (base, max) = (push.base_version, rule.max_staleness);
            tracing::info!(actor = %push.actor_id, staleness, base, max, "stale gradient dropped");
            self.not_applied(push, reply, Dropped::Stale);
            return;
        }
        let now = Instant::now();
        // The streams are looked up only where another client is active: never on a single host's path.
        let over_share = now.saturating_duration_since(since) < MAX_SHARE_WAIT
            && self.shares.others_active(&push.client, now)
            && self.shares.over_share(&push.client, &self.settings.streams.connected(), now);
        if !over_share && !self.batch.has(&push.actor_id) {
            self.join(push, reply, staleness);
            return;
        }
        // A client may keep a few pushes waiting for each actor it has connected.
        let connected = self.settings.streams.connected();
        let actors = connected.iter().find(|(client, _)| *client == push.client).map_or(1, |(_, n)| (*n).max(1));
        let waiting =
            Waiting { actor_id: push.actor_id.clone(), client: push.client.clone(), since, item: (push, reply) };
        if let Err((push, reply)) = self.deferred.defer(waiting, MAX_DEFERRED_PER_ACTOR * actors) {
            tracing::debug!(actor = %push.actor_id, client = %push.client, "push not used: its actor or client has as many waiting as it may");
            self.not_applied(push, reply, Dropped::OverShare);
        }
    }

    /// Offers again every push waiting for a later batch.
    fn retry_deferred(&mut self) {
        for waiting in self.deferred.take_all() {
            let (push, reply) = waiting.item;
            let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
            self.offer(push, reply, waiting.since);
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
        // Counted in its client's share as it joins, so that pushes joining one batch together see each other.
        self.shares.used(&push.client);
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
    fn apply_batch(&mut self) -> Result<(), ApplyError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let Taken { mean, mean_square, members } = self.batch.take();
        let n = members.len();
        let training = &self.settings.training;
        let state = &mut self.state;
        let lr = training.lr_for_batch(state.updates, n);
        state.optimizer.apply_mean(training, lr, &mut state.params, &mean, mean_square.as_deref(), n as u64);
        // Never published or saved: the batch's pushes are told why, and the newest checkpoint stays finite.
        let non_finite = if !state.params.iter().all(|p| p.is_finite()) {
            Some("the parameters")
        } else {
            (!state.optimizer.is_finite()).then_some("the optimizer state")
        };
        if let Some(what) = non_finite {
            let error = ApplyError::NonFinite { version: state.version + 1, gradients: n, what };
            for member in members {
                let status = format!("the learner can no longer apply updates: {error}");
                let _ = member.item.reply.send(Err(Status::unavailable(status)));
            }
            return Err(error);
        }
        state.version += 1;
        state.updates += n as u64;
        let snapshot =
            Arc::new(WeightSnapshot::new(state.version, state.updates, &state.params, self.settings.lineage.clone()));
        self.publish.send_replace(snapshot.clone());

        let mut stats = RolloutStats::default();
        let clip = training.max_grad_norm;
        let squared_norms: Vec<f64> = members
            .iter()
            .map(|m| (f64::from(m.weight) * vsn_common::optim::clipped_norm(m.item.norm, clip)).powi(2))
            .collect();
        self.noise.observe(&mean, &squared_norms);
        let noise_scale = self.noise.estimate();
        let mut vitals = Vitals { batch_size: n as u64, learning_rate: lr, noise_scale, ..Vitals::default() };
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
        for waiting in self.deferred.take_one_each() {
            let (push, reply) = waiting.item;
            let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
            self.offer(push, reply, waiting.since);
        }
        Ok(())
    }

    /// Hands a checkpoint to the writer every `checkpoint_every` versions. A writer still busy with the last one
    /// (a slow or hung disk) postpones it, said once and counted, never an update: the newest state is handed over
    /// once the writer is free (`catch_up`), so intervals met meanwhile coalesce into one write. In the
    /// reproducible mode the interval waits for the writer instead, so that the checkpoints written are the same.
    fn checkpoint_if_due(&mut self) {
        let (every, version) = (self.settings.checkpoint_every, self.state.version);
        if every == 0 || version - self.last_tried < every {
            return;
        }
        self.last_tried = version;
        // A reproducible run's checkpoints are of the same versions run after run: it waits for the writer.
        if self.settings.reproducible.is_some() {
            self.settings.writer.wait_idle();
        }
        if let Offer::Busy { version: writing, busy } = self.settings.writer.offer(&self.state) {
            self.counters.checkpoint_postponed();
            if !std::mem::replace(&mut self.checkpoint_due, true) {
                tracing::warn!(
                    version,
                    writing,
                    busy_s = busy.as_secs_f64(),
                    last_saved = self.settings.writer.last_saved(),
                    dir = %self.settings.writer.dir().display(),
                    "checkpoint postponed: the writer is still writing an earlier one (a slow or hung disk); training \
                     goes on and the newest state is written once the writer is free"
                );
            }
        }
    }

    /// Hands the newest state to the writer when a checkpoint was postponed and the writer is free now.
    fn catch_up(&mut self) {
        if self.checkpoint_due && matches!(self.settings.writer.offer(&self.state), Offer::Taken) {
            self.checkpoint_due = false;
            tracing::info!(version = self.state.version, "postponed checkpoint handed to the writer");
        }
    }

    /// The final checkpoint (not optional: its failure is the thread's), after the write in flight, and the state.
    fn finish(self) -> Result<Checkpoint, ApplyError> {
        let version = self.state.version;
        match self.settings.writer.write_final(&self.state)? {
            Some(path) => tracing::info!(path = %path.display(), version, "final checkpoint written"),
            // The interval's checkpoint was of this very version: said too, so that a stop always says where the
            // final state is.
            None => tracing::info!(version, "final checkpoint written already, at the last interval"),
        }
        Ok(self.state)
    }
}

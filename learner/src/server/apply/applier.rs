//! The apply thread's state, the global parameters and optimizer among it, and what it does with a push: answer a
//! copy with its first outcome, drop it when too stale, keep it for a later batch, or join it to the open batch;
//! and what it does with a batch: one optimizer step, published, answered and checkpointed.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::watch;
use tonic::Status;
use vsn_common::a3c::RolloutStats;
use vsn_common::optim::{clip_to_norm, clipped_norm};
use vsn_proto::v1::{MemberConflict, PushReply};

use super::super::aggregate::{Batch, BatchClock, Deferred, MAX_DEFERRED_PER_ACTOR, Member, Taken, Waiting};
use super::super::counters::{Counters, Dropped, Vitals};
use super::super::dedup::{PushId, Settled, SettledPushes};
use super::super::noise::NoiseScale;
use super::super::pushers::Pushers;
use super::super::share::{ClientShares, MAX_SHARE_WAIT};
use super::super::validate::Accepted;
use super::super::weights::WeightSnapshot;
use super::super::writer::Offer;
use super::{ApplyError, ApplySettings, Outcome, ReplyTo};
use vsn_artifacts::checkpoint::Checkpoint;

/// A push in the open batch: what its update needs besides the gradient (already in the batch's sum).
pub(super) struct Joined {
    /// Its rollout's (a relayed sum's: its members' totals).
    stats: RolloutStats,
    /// Its global norm before the clip.
    norm: f64,
    id: Option<PushId>,
    reply: ReplyTo,
    /// A relay's members, each as the learner would have weighted it; empty for an actor's own push.
    relayed: Vec<JoinedGradient>,
}

/// One gradient of a relayed sum in the open batch.
pub(super) struct JoinedGradient {
    stats: RolloutStats,
    /// Its norm before the relay's clip.
    norm: f64,
    staleness: u64,
    weight: f32,
    id: Option<PushId>,
}

impl Joined {
    /// Each gradient of the push as (weight, staleness, stats, norm before the clip): the push itself, or a
    /// relay's members.
    fn gradients(&self, weight: f32, staleness: u64) -> Vec<(f32, u64, &RolloutStats, f64)> {
        if self.relayed.is_empty() {
            return vec![(weight, staleness, &self.stats, self.norm)];
        }
        self.relayed.iter().map(|g| (g.weight, g.staleness, &g.stats, g.norm)).collect()
    }

    /// The identities to settle: the push's own and its members'.
    fn ids(&mut self) -> Vec<PushId> {
        self.id.take().into_iter().chain(self.relayed.iter_mut().filter_map(|g| g.id.take())).collect()
    }
}

/// The global state and what applies to it.
pub(crate) struct Applier {
    pub(super) state: Checkpoint,
    pub(super) settings: ApplySettings,
    /// Outcomes of recent pushes by identity: in this thread, so that checking and applying are one step.
    pub(super) settled: SettledPushes,
    pub(super) publish: watch::Sender<Arc<WeightSnapshot>>,
    pub(super) counters: Arc<Counters>,
    /// The version at which a checkpoint was last handed to the writer (or found it busy).
    pub(super) last_tried: u64,
    /// The pushes gathered for the next update.
    pub(super) batch: Batch<Joined>,
    /// Pushes whose actor has one in the open batch, waiting for a later one.
    pub(super) deferred: Deferred<(Accepted, ReplyTo)>,
    /// Each client's share of the recent gradients used.
    pub(super) shares: ClientShares,
    /// The actors whose pushes keep arriving: what the batch size and the shares follow.
    pub(super) pushers: Pushers,
    /// The recent rate of pushes, for the open batch's deadline.
    pub(super) clock: BatchClock,
    /// A checkpoint interval was met while the writer was busy: the newest state goes to it once it is free.
    pub(super) checkpoint_due: bool,
    /// The gradient noise scale of the pushes, estimated from the updates.
    pub(super) noise: NoiseScale,
    /// The identities of the pushes held (in the open batch, waiting for a later one, or for a reproducible
    /// turn), each with the replies of copies sent again while it was held: answered with its outcome when it is
    /// settled, never held as pushes of their own.
    pub(super) in_flight: HashMap<PushId, Vec<ReplyTo>>,
    /// Members of relayed sums sent back because a neighbour was too stale: counted received already, so not
    /// again when they come back in the relay's next sum.
    pub(super) returned: Returned,
}

/// The identities of members sent back to their relay after they were counted received, oldest first; bounded
/// (a relay that never sends them again leaves no lasting trace).
#[derive(Debug, Default)]
pub(crate) struct Returned {
    ids: std::collections::HashSet<PushId>,
    order: std::collections::VecDeque<PushId>,
}

impl Returned {
    /// Identities remembered at most.
    const MAX: usize = 4096;

    /// Notes that `id` was sent back.
    fn add(&mut self, id: PushId) {
        if self.ids.insert(id.clone()) {
            self.order.push_back(id);
        }
        while self.order.len() > Self::MAX {
            if let Some(old) = self.order.pop_front() {
                self.ids.remove(&old);
            }
        }
    }

    /// Whether `id` was sent back (and is no longer).
    fn take(&mut self, id: &PushId) -> bool {
        self.ids.remove(id)
    }
}

/// Copies of one held push that wait for its outcome; more are refused.
const MAX_COPIES_WAITING: usize = 4;

/// The most pushes an update takes from the line of those waiting, in multiples of its target
/// ([`Applier::ready`]).
pub(crate) const MAX_TAKEN_WAITING: usize = 4;

/// A batch's staleness-weighted mean Σ wᵢ·gᵢ / n, its mean square (when kept) and its mean weight Σ wᵢ / n.
struct WeightedMean<'a> {
    mean: &'a [f32],
    mean_square: Option<&'a [f32]>,
    mean_weight: f64,
}

impl WeightedMean<'_> {
    /// One optimizer step at rate `lr` for `gradients` gradients. Stale gradients' weights scale the step, not the
    /// gradient: RMSProp and Adam normalise a gradient's size away (wholly while their statistics are young), so
    /// weighting the sum alone left a batch of gradients 32 versions old stepping as far as a fresh one. The
    /// optimizer sees the weighted mean direction Σ wᵢ·gᵢ / Σ wᵢ and steps at the rate times the mean weight: the
    /// rate divided by staleness, as the rule says. A batch of full weights steps exactly as before.
    fn step(
        &self,
        optimizer: &mut vsn_common::optim::OptimizerState,
        training: &vsn_common::config::TrainingConfig,
        lr: f64,
        params: &mut [f32],
        gradients: u64,
    ) {
        if !(self.mean_weight > 0.0 && self.mean_weight < 1.0) {
            optimizer.apply_mean(training, lr, params, self.mean, self.mean_square, gradients);
            return;
        }
        let scale = (1.0 / self.mean_weight) as f32;
        let direction: Vec<f32> = self.mean.iter().map(|g| g * scale).collect();
        let squares: Option<Vec<f32>> = self.mean_square.map(|q| q.iter().map(|q| q * scale * scale).collect());
        optimizer.apply_mean(training, lr * self.mean_weight, params, &direction, squares.as_deref(), gradients);
    }
}

/// [`Applier::ready`] for a batch of `gathered` gradients.
fn ready(gathered: usize, target: usize, waiting: usize) -> bool {
    let most = MAX_TAKEN_WAITING.saturating_mul(target.max(1));
    gathered > 0 && gathered >= target && (waiting <= target || gathered >= most)
}

/// Why the apply thread wakes without a message, in the order of arrival: the open batch's deadline, or the
/// longest a push over its client's share may wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Due {
    /// The open batch's deadline.
    Batch,
    /// A push waiting over its client's share has waited its longest.
    Deferred,
}

impl Applier {
    /// The state and settings of a fresh apply thread (no push seen yet).
    pub(crate) fn new(
        state: Checkpoint,
        settings: ApplySettings,
        publish: watch::Sender<Arc<WeightSnapshot>>,
        counters: Arc<Counters>,
    ) -> Self {
        // Squares of each push only when the rule's statistics take them.
        let keep_squares = settings.training.batch_lr_scaling.single_gradient_statistics();
        Self {
            last_tried: state.version,
            state,
            settings,
            settled: SettledPushes::default(),
            publish,
            counters,
            batch: Batch::new(keep_squares),
            deferred: Deferred::default(),
            shares: ClientShares::default(),
            pushers: Pushers::default(),
            clock: BatchClock::default(),
            checkpoint_due: false,
            noise: NoiseScale::default(),
            in_flight: HashMap::new(),
            returned: Returned::default(),
        }
    }

    /// Takes a push arriving at `now`, in order of arrival (not the reproducible mode's): counted, noted in the
    /// push rate, its client's activity and the actors pushing, answered at once when it was settled before, else
    /// offered to the open batch. The batch may be full after it: see [`Applier::target`].
    pub(crate) fn arrive(&mut self, push: Accepted, reply: ReplyTo, now: Instant) {
        let Some(reply) = self.admit(&push, reply, now) else { return };
        self.offer(push, reply, now, now);
    }

    /// What every arrival goes through, in either mode: noted in the push rate, its client's activity and the
    /// actors pushing; then a copy of a push settled before is answered with its first outcome, and a copy of a
    /// push still held waits for that push's outcome (both counted as duplicates, `None`); any other push is
    /// counted received, its identity held, and its reply given back. So `received` counts each push once, and
    /// every push received is used, dropped, or still held.
    pub(super) fn admit(&mut self, push: &Accepted, reply: ReplyTo, now: Instant) -> Option<ReplyTo> {
        self.counters.taken();
        // A relay's sum is its members arriving together: the rate, the actors pushing and the counts are of
        // gradients, whoever carried them.
        for _ in 0..push.gradients() {
            self.clock.arrived(now);
        }
        self.shares.arrived(&push.client, now);
        if push.relayed.is_empty() {
            self.pushers.arrived(&push.client, &push.actor_id, now);
        }
        for member in &push.relayed {
            self.pushers.arrived(&push.client, &member.actor_id, now);
        }
        let reply = self.reply_unless_settled(push, reply)?;
        if let Some(id) = &push.id
            && let Some(key) = self.held_key(id, &push.paths)
            && let Some(copies) = self.in_flight.get_mut(&key)
        {
            self.counters.duplicate();
            if copies.len() >= MAX_COPIES_WAITING {
                let refusal = "more copies of this push wait for its outcome than the learner keeps";
                let _ = reply.send(Err(Status::resource_exhausted(refusal)));
            } else {
                copies.push(reply);
            }
            return None;
        }
        let conflicts = self.conflicts(push);
        if !conflicts.is_empty() {
            // Gradients sent again through another relay: none of the sum is applied, so that none is applied
            // twice; the relay answers those members and sends the others again.
            for _ in &conflicts {
                self.counters.duplicate();
            }
            tracing::info!(relay = %push.actor_id, client = %push.client, conflicts = conflicts.len(), gradients = push.gradients(), "relayed sum holds gradients seen before: sent back to be summed again");
            let answer = PushReply { applied: false, version: self.state.version, conflicts, ..PushReply::default() };
            let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
            return None;
        }
        if let Some(id) = &push.id {
            self.in_flight.insert(id.clone(), Vec::new());
        }
        for member in &push.relayed {
            if let Some(id) = &member.id {
                self.in_flight.insert(id.clone(), Vec::new());
            }
        }
        if push.relayed.is_empty() {
            self.counters.received(&push.stats);
        }
        for member in &push.relayed {
            // Members sent back earlier for a stale neighbour were counted received then.
            if !member.id.as_ref().is_some_and(|id| self.returned.take(id)) {
                self.counters.received(&member.stats);
            }
        }
        Some(reply)
    }

    /// The key under which push `id` is held now: its own, or the same push as sent over one of its session's
    /// other `paths` (a relay that died, the learner straight), if any.
    fn held_key(&self, id: &PushId, paths: &[String]) -> Option<PushId> {
        if self.in_flight.contains_key(id) {
            return Some(id.clone());
        }
        paths.iter().map(|path| id.on(path)).find(|key| self.in_flight.contains_key(key))
    }

    /// The first outcome of push `id`, recorded under its own key or under one of its session's other `paths`.
    fn settled_on(&self, id: &PushId, paths: &[String]) -> Option<Settled> {
        self.settled.find(id).or_else(|| paths.iter().find_map(|path| self.settled.find(&id.on(path))))
    }

    /// The members of a relayed sum that the learner settled before or holds now, with what it knows of them.
    fn conflicts(&self, push: &Accepted) -> Vec<MemberConflict> {
        let mut conflicts = Vec::new();
        for (index, member) in push.relayed.iter().enumerate() {
            let Some(id) = &member.id else { continue };
            let index = index as u32;
            if let Some(first) = self.settled_on(id, &member.paths) {
                let (applied, version) = (first.applied, first.version);
                conflicts.push(MemberConflict { member: index, applied, version, ..MemberConflict::default() });
            } else if self.held_key(id, &member.paths).is_some() {
                conflicts.push(MemberConflict { member: index, held: true, ..MemberConflict::default() });
            }
        }
        conflicts
    }

    /// Remembers the outcome of the held push `id` and answers the copies that waited for it.
    fn settle(&mut self, id: PushId, settled: Settled) {
        let copies = self.in_flight.remove(&id).unwrap_or_default();
        self.settled.record(id, settled);
        for copy in copies {
            let answer = PushReply {
                applied: settled.applied,
                version: settled.version,
                weights: None,
                duplicate: true,
                conflicts: Vec::new(),
            };
            let _ = copy.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
        }
    }

    /// Lets go of the held push `id` without an outcome (refused by its turn's bound); nothing waited for it.
    pub(super) fn release(&mut self, id: Option<&PushId>) {
        if let Some(id) = id {
            self.in_flight.remove(id);
        }
    }

    /// The pushes the open batch aims at, at `now`: from the actors pushing, never the streams held open (the
    /// counts are exported as they change).
    pub(crate) fn target(&mut self, now: Instant) -> usize {
        let pushing = self.pushers.count(now);
        let target = self.settings.aggregation.batch_size(pushing);
        self.counters.batch_rule(pushing, target);
        target
    }

    /// When the apply thread must act without a message, and why: the open batch's deadline (a batch waits for
    /// its quorum no longer, so stragglers never hold an update), or, with no batch open, the moment the push
    /// waiting longest over its client's share may wait no more (`MAX_SHARE_WAIT`).
    pub(crate) fn due(&self, target: usize) -> Option<(Instant, Due)> {
        match self.batch.opened() {
            Some(opened) => Some((self.settings.aggregation.deadline(&self.clock, opened, target), Due::Batch)),
            None => self.deferred.oldest().map(|since| (since + MAX_SHARE_WAIT, Due::Deferred)),
        }
    }

    /// Acts on what [`Applier::due`] said, at `now`.
    pub(crate) fn act_on(&mut self, due: Due, now: Instant) -> Result<(), ApplyError> {
        match due {
            Due::Batch => {
                self.counters.batch_at_deadline();
                self.apply_batch(now)?;
                // The time the batch's pushes waited for it is no gap between pushes.
                self.clock.held(now);
            }
            Due::Deferred => self.retry_deferred(now),
        }
        Ok(())
    }

    /// Versions between `push`'s base and the current weights.
    pub(super) fn staleness(&self, push: &Accepted) -> u64 {
        self.state.version - push.base_version.min(self.state.version)
    }

    /// The members of a relayed sum beyond `max_staleness`, by index.
    fn stale_members(&self, push: &Accepted) -> Vec<usize> {
        let (version, max) = (self.state.version, self.settings.aggregation.max_staleness);
        let stale = |m: &super::super::validate::RelayedMember| version - m.base_version.min(version) > max;
        push.relayed.iter().enumerate().filter(|(_, m)| stale(m)).map(|(index, _)| index).collect()
    }

    /// A relayed sum some of whose members are too stale (`stale`, by index; not all): those are dropped (counted,
    /// settled as not applied), and the sum goes back to its relay with them named, so that the others come
    /// again in a sum of their own, whose weight is theirs alone.
    fn send_back_stale(&mut self, mut push: Accepted, reply: ReplyTo, stale: &[usize]) {
        let version = self.state.version;
        let mut conflicts = Vec::with_capacity(stale.len());
        self.release(push.id.take().as_ref());
        for (index, member) in push.relayed.iter_mut().enumerate() {
            let id = member.id.take();
            if stale.contains(&index) {
                self.counters.dropped(Dropped::Stale);
                if let Some(id) = id {
                    self.settle(id, Settled { applied: false, version });
                }
                let member = index as u32;
                conflicts.push(MemberConflict { member, stale: true, version, ..MemberConflict::default() });
            } else if let Some(id) = id {
                self.release(Some(&id));
                self.returned.add(id);
            }
        }
        tracing::info!(relay = %push.actor_id, client = %push.client, stale = stale.len(), gradients = push.gradients(), "relayed sum sent back without its stale members");
        let answer = PushReply { applied: false, version, conflicts, ..PushReply::default() };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
    }

    /// Answers `push` with its first outcome when it was settled before (sent again after its reply was lost) and
    /// gives `None`; gives `reply` back, still to be answered, when it was not.
    pub(super) fn reply_unless_settled(&mut self, push: &Accepted, reply: ReplyTo) -> Option<ReplyTo> {
        // An actor's push may have been settled over another path (a relay that died).
        let Some(first) = push.id.as_ref().and_then(|id| self.settled_on(id, &push.paths)) else { return Some(reply) };
        self.counters.duplicate();
        let sequence = push.id.as_ref().map_or(0, |id| id.sequence);
        tracing::info!(actor = %push.actor_id, sequence, applied = first.applied, version = first.version, "duplicate push answered with its first outcome");
        let answer = PushReply {
            applied: first.applied,
            version: first.version,
            weights: None,
            duplicate: true,
            conflicts: Vec::new(),
        };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
        None
    }

    /// Takes a push in order of arrival (it first arrived at `since`; it is `now`): dropped when too stale, kept
    /// for a later batch when its actor has one in the open batch or its client is over its share (the latter at
    /// most `MAX_SHARE_WAIT` since it arrived), else joined to the open batch.
    pub(super) fn offer(&mut self, push: Accepted, reply: ReplyTo, since: Instant, now: Instant) {
        let staleness = self.staleness(&push);
        let rule = self.settings.aggregation;
        // A relay's members are judged one by one: the stale ones are dropped and the others sent back.
        let stale = self.stale_members(&push);
        if !stale.is_empty() && stale.len() < push.relayed.len() {
            self.send_back_stale(push, reply, &stale);
            return;
        }
        if staleness > rule.max_staleness {
            let (base, max) = (push.base_version, rule.max_staleness);
            tracing::info!(actor = %push.actor_id, staleness, base, max, "stale gradient dropped");
            self.not_applied(push, reply, Dropped::Stale);
            return;
        }
        // The clients' actors are counted only where another client is active: never on a single host's path.
        let over_share = now.saturating_duration_since(since) < MAX_SHARE_WAIT
            && self.shares.others_active(&push.client, now)
            && self.shares.over_share(&push.client, &self.pushers.by_client(now), now);
        // One gradient an actor a batch, whoever carries it (a relay's sum: each of its members').
        let in_batch = match push.relayed.is_empty() {
            true => self.batch.has(&push.actor_id),
            false => push.relayed.iter().any(|member| self.batch.has(&member.actor_id)),
        };
        if !over_share && !in_batch {
            self.join(push, reply, staleness, now);
            return;
        }
        // A client may keep a few pushes waiting for each of its actors that push.
        let actors = self.pushers.of_client(&push.client, now).max(1);
        // A relay's sum waits under a key of its own, so that every waiting sum is offered to the next batch (one
        // whose members are all free there joins it), not one a relay a batch.
        let key = match (&push.id, push.relayed.is_empty()) {
            (Some(id), false) => format!("{} sum {}", push.actor_id, id.sequence),
            _ => push.actor_id.clone(),
        };
        let waiting = Waiting { actor_id: key, client: push.client.clone(), since, item: (push, reply) };
        // A relay's sums wait under its id as its actors' pushes would under theirs.
        let bound = MAX_DEFERRED_PER_ACTOR * actors;
        let per_id = if waiting.item.0.relayed.is_empty() { MAX_DEFERRED_PER_ACTOR } else { bound };
        if let Err((push, reply)) = self.deferred.defer_bounded(waiting, per_id, bound) {
            tracing::debug!(actor = %push.actor_id, client = %push.client, "push not used: its actor or client has as many waiting as it may");
            self.not_applied(push, reply, Dropped::OverShare);
        }
    }

    /// Offers again every push waiting for a later batch, at `now`.
    pub(super) fn retry_deferred(&mut self, now: Instant) {
        for waiting in self.deferred.take_all() {
            let (push, reply) = waiting.item;
            let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
            self.offer(push, reply, waiting.since, now);
        }
    }

    /// Clips `push` and adds it to the open batch with its staleness weight, at `now`.
    pub(super) fn join(&mut self, mut push: Accepted, reply: ReplyTo, staleness: u64, now: Instant) {
        if !push.relayed.is_empty() {
            self.join_sum(push, reply, staleness, now);
            return;
        }
        clip_to_norm(&mut push.gradient, push.norm, self.settings.training.max_grad_norm);
        let weight = self.settings.aggregation.weight(staleness);
        if weight < 1.0 {
            self.counters.downweighted();
        }
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        // Counted in its client's share as it joins, so that pushes joining one batch together see each other.
        self.shares.used(&push.client);
        let joined = Joined { stats: push.stats, norm: push.norm, id: push.id.take(), reply, relayed: Vec::new() };
        self.batch.add_at(Member { actor_id: push.actor_id, staleness, weight, item: joined }, &push.gradient, now);
    }

    /// Adds a relay's sum (its members clipped by the relay) to the open batch as its members' count of
    /// gradients: each member weighted for its own staleness, the sum by their mean weight (the same whenever
    /// every member is within the tolerance, as the pipeline keeps them), each counted in the client's share.
    fn join_sum(&mut self, mut push: Accepted, reply: ReplyTo, staleness: u64, now: Instant) {
        let rule = self.settings.aggregation;
        let version = self.state.version;
        let actors: Vec<String> = push.relayed.iter().map(|m| m.actor_id.clone()).collect();
        let mut relayed = Vec::with_capacity(push.relayed.len());
        for member in push.relayed.drain(..) {
            let staleness = version - member.base_version.min(version);
            let weight = rule.weight(staleness);
            if weight < 1.0 {
                self.counters.downweighted();
            }
            metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
            self.shares.used(&push.client);
            relayed.push(JoinedGradient { stats: member.stats, norm: member.norm, staleness, weight, id: member.id });
        }
        let count = relayed.len();
        let weight = relayed.iter().map(|g| g.weight).sum::<f32>() / count as f32;
        let joined = Joined { stats: push.stats, norm: push.norm, id: push.id.take(), reply, relayed };
        let member = Member { actor_id: push.actor_id, staleness, weight, item: joined };
        self.batch.add_sum_at(member, &push.gradient, actors, now);
    }

    /// Settles `push` without applying it (for `why`): counted, remembered by identity, answered with the current
    /// version and weights.
    pub(super) fn not_applied(&mut self, push: Accepted, reply: ReplyTo, why: Dropped) {
        for _ in 0..push.gradients() {
            self.counters.dropped(why);
        }
        self.settle_unapplied(push, reply);
    }

    /// Remembers `push` (and a relay's members) as not applied and answers it with the current version and
    /// weights (its count is the caller's).
    pub(super) fn settle_unapplied(&mut self, mut push: Accepted, reply: ReplyTo) {
        let members = push.relayed.iter_mut().filter_map(|m| m.id.take());
        let ids: Vec<PushId> = push.id.take().into_iter().chain(members).collect();
        self.answer_unapplied(ids, reply);
    }

    /// Records the pushes of identities `ids` as not applied and answers `reply` with the current version and
    /// weights.
    pub(super) fn answer_unapplied(&mut self, ids: Vec<PushId>, reply: ReplyTo) {
        let version = self.state.version;
        for id in ids {
            self.settle(id, Settled { applied: false, version });
        }
        let answer = PushReply { applied: false, version, ..PushReply::default() };
        let _ = reply.send(Ok(Outcome { reply: answer, snapshot: self.publish.borrow().clone() }));
    }

    /// Answers every push of the open batch "not applied" and empties it.
    pub(super) fn abandon_batch(&mut self) {
        for mut member in self.batch.take().members {
            for _ in 0..member.item.relayed.len().max(1) {
                self.counters.dropped(Dropped::AfterEnd);
            }
            let ids = member.item.ids();
            self.answer_unapplied(ids, member.item.reply);
        }
    }

    /// Applies the open batch's mean as one optimizer step (nothing when it is empty), publishes the new version,
    /// answers its pushes, checkpoints when one is due, and opens the next batch, at `now`, with the pushes that
    /// waited.
    pub(crate) fn apply_batch(&mut self, now: Instant) -> Result<(), ApplyError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        // Gradients, not pushes: a relay's sum counts its members.
        let n = self.batch.len();
        let Taken { mean, mean_square, mean_weight, members } = self.batch.take();
        let training = &self.settings.training;
        let state = &mut self.state;
        // The noise scale measured before this batch: AdaScale's gain is fixed before the step is taken.
        // Each push advances the schedules by its experience: a push of fewer environments by its share.
        let experience = training.experience(members.iter().map(|m| m.item.stats.agent_steps).sum());
        let step = training.batch_step(state.schedule, n, experience, self.noise.estimate());
        let lr = step.lr;
        // (The noise scale below is measured on the weighted mean, as before.)
        let weighted = WeightedMean { mean: &mean, mean_square: mean_square.as_deref(), mean_weight };
        weighted.step(&mut state.optimizer, training, lr, &mut state.params, n as u64);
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
        state.schedule += step.advance;
        let snapshot = Arc::new(WeightSnapshot::new(state, self.settings.lineage.clone()));
        self.publish.send_replace(snapshot.clone());

        let mut stats = RolloutStats::default();
        let clip = training.max_grad_norm;
        let gradients: Vec<_> = members.iter().flat_map(|m| m.item.gradients(m.weight, m.staleness)).collect();
        let squared_norms: Vec<f64> = gradients
            .iter()
            .map(|&(weight, _, _, norm)| (f64::from(weight) * clipped_norm(norm, clip)).powi(2))
            .collect();
        self.noise.observe(&mean, &squared_norms);
        let noise_scale = self.noise.estimate();
        let mut vitals = Vitals { batch_size: n as u64, learning_rate: lr, noise_scale, ..Vitals::default() };
        let mean = 1.0 / n as f64;
        for &(_, staleness, s, norm) in &gradients {
            (stats.agent_steps, stats.episodes) = (stats.agent_steps + s.agent_steps, stats.episodes + s.episodes);
            (stats.captured, stats.appeared) = (stats.captured + s.captured, stats.appeared + s.appeared);
            vitals.entropy += s.entropy * mean;
            vitals.live_g_fraction += s.live_g_fraction * mean;
            vitals.summed_feature_norm += s.summed_feature_norm * mean;
            vitals.value_loss += s.value_loss * mean;
            vitals.explained_variance += s.explained_variance * mean;
            vitals.grad_norm += norm * mean;
            vitals.staleness += staleness as f64 * mean;
        }
        drop(gradients);
        self.counters.updated(state.version, n as u64, &stats, vitals);
        let version = state.version;
        for member in members {
            let mut joined = member.item;
            for id in joined.ids() {
                self.settle(id, Settled { applied: true, version });
            }
            let reply = joined.reply;
            let answer = PushReply { applied: true, version, ..PushReply::default() };
            let _ = reply.send(Ok(Outcome { reply: answer, snapshot: snapshot.clone() }));
        }
        self.checkpoint_if_due();
        for waiting in self.deferred.take_one_each() {
            let (push, reply) = waiting.item;
            let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
            self.offer(push, reply, waiting.since, now);
        }
        Ok(())
    }

    /// Hands a checkpoint to the writer every `checkpoint_every` versions. A writer still busy with the last one
    /// (a slow or hung disk) postpones it, said once and counted, never an update: the newest state is handed over
    /// once the writer is free (`catch_up`), so intervals met meanwhile coalesce into one write. In the
    /// reproducible mode the interval waits for the writer instead, so that the checkpoints written are the same.
    pub(super) fn checkpoint_if_due(&mut self) {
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
    pub(super) fn catch_up(&mut self) {
        if self.checkpoint_due && matches!(self.settings.writer.offer(&self.state), Offer::Taken) {
            self.checkpoint_due = false;
            tracing::info!(version = self.state.version, "postponed checkpoint handed to the writer");
        }
    }

    /// The failure the checkpoint writer left, once (see `CheckpointWriter::take_failure`).
    pub(crate) fn writer_failure(&self) -> Option<ApplyError> {
        self.settings.writer.take_failure().map(ApplyError::from)
    }

    /// Whether the open batch is to be applied now, aiming at `target`, with `waiting` pushes received and not yet
    /// taken: when it holds its target, unless more pushes wait than the target (then the update takes them
    /// first, up to [`MAX_TAKEN_WAITING`] times its target). Applying with a longer line than a batch would make
    /// every push in it a version staler for each update made before it is taken, all of them computed from the
    /// same weights: a learner at its ceiling, or a round of machines that start together, turned its line into
    /// updates of gradients ten versions old, and at 256 emulated machines the value head diverged
    /// (BENCHMARKS.md, "Past 32 machines").
    pub(crate) fn ready(&self, target: usize, waiting: usize) -> bool {
        ready(self.batch.len(), target, waiting)
    }

    /// Applies what is gathered, and every push still waiting for a later batch, as at a stop (nothing waits for
    /// its share any longer), at `now`.
    pub(crate) fn drain(&mut self, now: Instant) -> Result<(), ApplyError> {
        while !self.batch.is_empty() || !self.deferred.is_empty() {
            if self.batch.is_empty() {
                let waited = now.checked_sub(MAX_SHARE_WAIT).unwrap_or(now);
                for waiting in self.deferred.take_all() {
                    let (push, reply) = waiting.item;
                    let Some(reply) = self.reply_unless_settled(&push, reply) else { continue };
                    self.offer(push, reply, waited, now);
                }
            }
            self.apply_batch(now)?;
        }
        Ok(())
    }

    /// The final checkpoint (not optional: its failure is the thread's), after the write in flight, and the state.
    pub(crate) fn finish(self) -> Result<Checkpoint, ApplyError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        /// An update is never applied below its target nor empty; at its target it waits only while more pushes
        /// wait than the target, and never past [`MAX_TAKEN_WAITING`] times it.
        #[test]
        fn an_update_takes_a_longer_line_than_its_target_first_and_never_grows_past_the_bound(
            gathered in 0usize..600,
            target in 1usize..150,
            waiting in 0usize..600,
        ) {
            let applied = ready(gathered, target, waiting);
            if gathered < target || gathered == 0 {
                proptest::prop_assert!(!applied);
            } else if waiting <= target || gathered >= MAX_TAKEN_WAITING * target {
                proptest::prop_assert!(applied);
            } else {
                proptest::prop_assert!(!applied, "{gathered} of {target} with {waiting} waiting takes them first");
            }
        }
    }

    #[test]
    fn stale_weights_shrink_the_step_from_young_statistics_where_weighting_the_gradient_did_not() {
        use vsn_common::config::{OptimizerKind, TrainingConfig};
        use vsn_common::optim::OptimizerState;
        let training = TrainingConfig::default();
        let moved = |gradient: f32, weight: f64, as_step: bool| {
            let mut state = OptimizerState::new(OptimizerKind::Rmsprop, 1);
            let mut params = vec![0.0f32];
            let mean = [gradient * weight as f32];
            if as_step {
                let batch = WeightedMean { mean: &mean, mean_square: None, mean_weight: weight };
                batch.step(&mut state, &training, 1e-3, &mut params, 1);
            } else {
                state.apply_mean(&training, 1e-3, &mut params, &mean, None, 1);
            }
            f64::from(params[0]).abs()
        };
        let fresh = moved(5.0, 1.0, true);
        // A gradient 32 versions old (weight 8/32): a quarter of the fresh step now.
        assert!((moved(5.0, 0.25, true) / fresh - 0.25).abs() < 1e-3, "{} vs {fresh}", moved(5.0, 0.25, true));
        // Weighting the gradient alone (the rule before): the normalisation gives back nearly all of it.
        assert!(moved(5.0, 0.25, false) / fresh > 0.99, "{} vs {fresh}", moved(5.0, 0.25, false));
        assert_eq!(moved(5.0, 1.0, false), fresh, "full weights step exactly as before");
    }

    #[test]
    fn the_reproducible_mode_target_never_applies_and_never_overflows() {
        assert!(!ready(1_000_000, usize::MAX, 0));
        assert!(!ready(1_000_000, usize::MAX, usize::MAX));
        assert!(ready(1, 1, 1), "one push, one waiting: the line is no longer than a batch");
        assert!(!ready(1, 1, 2) && ready(4, 1, 200), "two waiting are taken first, up to 4");
    }
}

//! The relay's sums: validated, clipped gradients gathered by the learner's own batch rule (as many as the
//! relay's actors that push would give the learner at its target staleness, or what came within the deadline),
//! up to `SumRule::in_flight` sums travelling at once, each one's members answered from the learner's reply.
//!
//! A sum holds at most one gradient of each actor id (the learner's rule for a batch); a later push of that actor
//! waits for the next sum. A push sent again while the relay still holds it (in a sum being gathered, in flight,
//! or waiting) waits for that push's outcome beside it. When the learner refuses a sum because it saw some of its
//! gradients before (`PushReply.conflicts`), those settled are answered with their first outcome, those still
//! held by the learner wait a moment and go in a later sum, and the rest go again at once.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot, watch};
use tonic::{Code, Status};
use vsn_proto::codec;
use vsn_proto::v1::{
    Codec, GradientPush, MemberConflict, PushId, PushReply, RelayedGradient, RelayedSum, RolloutStats, Weights,
};

use super::upstream::{Upstream, is_transient};
use crate::server::aggregate::{AggregationRule, BatchClock};
use crate::server::pushers::Pushers;
use crate::server::validate::{Accepted, Refusal};

/// When a relay sends its sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SumRule {
    /// The staleness the learner's batches aim at (`learner serve --target-staleness`): a sum gathers
    /// ⌈2k / (s + 1)⌉ gradients for the k actors of this relay that push, its part of the learner's batch.
    pub target_staleness: u64,
    /// The longest the first gradient of a sum waits for the others (the wait is otherwise the learner's
    /// deadline rule: twice the time the target's gradients take to arrive at the recent rate).
    pub max_wait: Duration,
    /// A fixed wait instead of the rule's: a sum goes when it reaches the target or its first gradient has
    /// waited this long.
    pub fixed_wait: Option<Duration>,
    /// Sums that may travel unanswered at once: a sum gathered while others wait for their replies (in the
    /// learner's open batch, which may take several of a relay's sums) goes without waiting, so no gradient
    /// waits at the relay longer than the sum's wait.
    pub in_flight: usize,
}

impl Default for SumRule {
    fn default() -> Self {
        Self {
            target_staleness: AggregationRule::default().target_staleness,
            max_wait: Duration::from_millis(50),
            fixed_wait: None,
            in_flight: 8,
        }
    }
}

/// Gradients one sum holds at most.
const MAX_SUM: usize = 256;

/// Gradients the relay holds at most, gathering or waiting (each is a whole parameter vector).
const MAX_HELD: usize = 512;

/// Pushes of one actor that may wait for a later sum.
const MAX_LATER_PER_ACTOR: usize = 4;

/// Copies of one held push that may wait for its outcome.
const MAX_COPIES: usize = 4;

/// How long a gradient the learner still holds in a batch (sent again through this relay while an earlier
/// relay's sum holds it) waits before it goes in a sum again.
const PARK: Duration = Duration::from_millis(50);

/// Where a member's answer goes: the reply, or a refusal.
type AnswerTo = oneshot::Sender<Result<PushReply, Status>>;

/// One validated push handed to the sum task.
pub(super) struct Gradient {
    /// Validated, its gradient clipped to the run's `max_grad_norm`.
    pub(super) accepted: Accepted,
    /// The lineage it was validated against.
    pub(super) lineage: bytes::Bytes,
    /// Whether the actor asked for the newest weights in the reply.
    pub(super) with_weights: bool,
    pub(super) reply: AnswerTo,
}

/// A gradient the relay holds, with every reply that waits for its outcome (copies after the first).
struct Entry {
    accepted: Accepted,
    lineage: bytes::Bytes,
    replies: Vec<(AnswerTo, bool)>,
    since: Instant,
}

impl Entry {
    fn holds(&self, id: &crate::server::dedup::PushId) -> bool {
        self.accepted.id.as_ref().is_some_and(|own| own.session == id.session && own.sequence == id.sequence)
    }

    /// Answers every reply: the first as the learner answered, the copies as duplicates.
    fn answer(self, applied: bool, version: u64, duplicate: bool, weights: &Option<Weights>) {
        for (index, (reply, with_weights)) in self.replies.into_iter().enumerate() {
            let weights = if with_weights { weights.clone() } else { None };
            let duplicate = duplicate || index > 0;
            let _ = reply.send(Ok(PushReply { applied, version, weights, duplicate, conflicts: Vec::new() }));
        }
    }

    fn fail(self, status: &Status) {
        for (reply, _) in self.replies {
            let _ = reply.send(Err(status.clone()));
        }
    }
}

/// The sums sent and not yet answered: their tasks, each giving its sequence and the learner's answer, and their
/// members by sequence.
#[derive(Default)]
struct InFlight {
    tasks: tokio::task::JoinSet<(u64, Result<PushReply, Status>)>,
    members: HashMap<u64, Vec<Entry>>,
}

/// The sum task's state.
struct Summer {
    upstream: Arc<Upstream>,
    rule: SumRule,
    codec: Codec,
    /// The next sum, at most one gradient an actor.
    pending: Vec<Entry>,
    /// Gradients whose actor has one in `pending`, oldest first.
    later: VecDeque<Entry>,
    /// Gradients the learner still holds through another path, with when they may go again.
    parked: Vec<(Instant, Entry)>,
    in_flight: InFlight,
    pushers: Pushers,
    clock: BatchClock,
    /// The relay's own push identity: a session for the process, a sequence a sum.
    session: bytes::Bytes,
    sequence: u64,
    stop: watch::Receiver<bool>,
}

/// Runs the sum task until `stop` (or until every handler is gone).
pub(super) async fn run(
    upstream: Arc<Upstream>,
    mut gradients: mpsc::Receiver<Gradient>,
    rule: SumRule,
    stop: watch::Receiver<bool>,
) {
    let mut summer = Summer::new(upstream, rule, stop.clone());
    let mut stopping = stop;
    loop {
        let now = Instant::now();
        summer.unpark(now);
        let target = summer.target(now);
        let deadline = summer.deadline(target);
        let room = summer.in_flight.tasks.len() < summer.rule.in_flight.max(1);
        if room && deadline.is_some_and(|at| summer.pending.len() >= target || now >= at) {
            summer.send();
            continue;
        }
        let wake =
            [room.then_some(deadline).flatten(), summer.parked.iter().map(|p| p.0).min()].into_iter().flatten().min();
        let mut tasks = std::mem::take(&mut summer.in_flight.tasks);
        let sleep = async {
            match wake {
                Some(at) => tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await,
                None => std::future::pending().await,
            }
        };
        let done = async {
            match tasks.is_empty() {
                false => tasks.join_next().await,
                true => std::future::pending().await,
            }
        };
        tokio::select! {
            gradient = gradients.recv() => {
                summer.in_flight.tasks = tasks;
                match gradient {
                    Some(gradient) => summer.add(gradient, Instant::now()),
                    None => break,
                }
            }
            done = done => {
                summer.in_flight.tasks = tasks;
                match done {
                    Some(Ok((sequence, result))) => {
                        let members = summer.in_flight.members.remove(&sequence).unwrap_or_default();
                        summer.answer(members, result).await;
                    }
                    Some(Err(error)) => tracing::error!(%error, "a relay's push task failed"),
                    None => {}
                }
            }
            () = sleep => summer.in_flight.tasks = tasks,
            () = async { let _ = stopping.wait_for(|stopped| *stopped).await; } => {
                summer.in_flight.tasks = tasks;
                break;
            }
        }
    }
    gradients.close();
    summer.finish(&mut gradients).await;
}

impl Summer {
    /// A summer with nothing pending, in the upstream's codec, with a push session of its own.
    fn new(upstream: Arc<Upstream>, rule: SumRule, stop: watch::Receiver<bool>) -> Summer {
        let codec = Codec::try_from(upstream.fingerprint.codec).unwrap_or(Codec::F32Le);
        Summer {
            upstream,
            rule,
            codec,
            pending: Vec::new(),
            later: VecDeque::new(),
            parked: Vec::new(),
            in_flight: InFlight::default(),
            pushers: Pushers::default(),
            clock: BatchClock::default(),
            session: vsn_common::unique_bytes().into(),
            sequence: 0,
            stop,
        }
    }

    /// Gradients a sum aims at: the learner's batch rule for this relay's actors that push.
    fn target(&self, now: Instant) -> usize {
        let rule = AggregationRule { target_staleness: self.rule.target_staleness, ..AggregationRule::default() };
        rule.batch_size(self.pushers.count(now)).min(MAX_SUM)
    }

    /// When the gathered sum goes whatever it holds; `None` while it holds nothing.
    fn deadline(&self, target: usize) -> Option<Instant> {
        let opened = self.pending.iter().map(|entry| entry.since).min()?;
        Some(match self.rule.fixed_wait {
            Some(wait) => opened + wait,
            None => self.clock.deadline(opened, target).min(opened + self.rule.max_wait),
        })
    }

    fn held(&self) -> usize {
        let flying: usize = self.in_flight.members.values().map(Vec::len).sum();
        self.pending.len() + self.later.len() + self.parked.len() + flying
    }

    /// The entry that holds push `id`, wherever it waits.
    fn holding(&mut self, id: &crate::server::dedup::PushId) -> Option<&mut Entry> {
        let flying = self.in_flight.members.values_mut().flatten();
        self.pending
            .iter_mut()
            .chain(self.later.iter_mut())
            .chain(self.parked.iter_mut().map(|(_, entry)| entry))
            .chain(flying)
            .find(|entry| entry.holds(id))
    }

    /// Takes a validated gradient arriving at `now`.
    fn add(&mut self, gradient: Gradient, now: Instant) {
        let Gradient { accepted, lineage, with_weights, reply } = gradient;
        self.pushers.arrived("", &accepted.actor_id, now);
        self.clock.arrived(now);
        metrics::counter!("vsn_relay_gradients_received_total").increment(1);
        if let Some(id) = &accepted.id
            && let Some(entry) = self.holding(id)
        {
            if entry.replies.len() >= MAX_COPIES {
                let _ = reply.send(Err(Status::resource_exhausted(
                    "more copies of this push wait for its outcome than the relay keeps",
                )));
            } else {
                entry.replies.push((reply, with_weights));
            }
            return;
        }
        if self.held() >= MAX_HELD {
            let _ = reply.send(Err(Status::resource_exhausted(format!(
                "the relay holds {MAX_HELD} gradients already: the learner is slow or away; push again later"
            ))));
            return;
        }
        let actor = accepted.actor_id.clone();
        let entry = Entry { accepted, lineage, replies: vec![(reply, with_weights)], since: now };
        if !self.has_actor(&actor) {
            self.pending.push(entry);
        } else if self.later.iter().filter(|held| held.accepted.actor_id == actor).count() >= MAX_LATER_PER_ACTOR {
            entry.fail(&Status::resource_exhausted(format!(
                "actor {actor:?} has {MAX_LATER_PER_ACTOR} pushes waiting at the relay already"
            )));
        } else {
            self.later.push_back(entry);
        }
    }

    /// Whether a gradient of `actor` is in the next sum (one gradient an actor a sum; a later one waits for the
    /// sum after).
    fn has_actor(&self, actor: &str) -> bool {
        self.pending.iter().any(|p| p.accepted.actor_id == actor)
    }

    /// Moves what waits into the next sum, one gradient an actor.
    fn refill(&mut self) {
        let mut kept = VecDeque::new();
        while let Some(entry) = self.later.pop_front() {
            if self.pending.len() < MAX_SUM && !self.has_actor(&entry.accepted.actor_id) {
                self.pending.push(entry);
            } else {
                kept.push_back(entry);
            }
        }
        self.later = kept;
    }

    /// Gradients whose pause is over wait for a sum again.
    fn unpark(&mut self, now: Instant) {
        if self.parked.iter().any(|(at, _)| *at <= now) {
            let (due, parked): (Vec<_>, Vec<_>) =
                std::mem::take(&mut self.parked).into_iter().partition(|(at, _)| *at <= now);
            self.parked = parked;
            self.later.extend(due.into_iter().map(|(_, entry)| entry));
            self.refill();
        }
    }

    /// Sends the gathered gradients as one sum.
    fn send(&mut self) {
        let session = self.upstream.session();
        let take = self.pending.len().min(MAX_SUM);
        let mut members: Vec<Entry> = self.pending.drain(..take).collect();
        // Computed from the weights of an earlier learner start: refused as the learner would refuse them.
        let (current, earlier): (Vec<_>, Vec<_>) =
            members.drain(..).partition(|entry| entry.lineage == session.lineage);
        for entry in earlier {
            entry.fail(&Refusal::Lineage.status());
        }
        members = current;
        self.refill();
        let Some(first) = members.first() else { return };
        let mut sum = first.accepted.gradient.clone();
        for entry in &members[1..] {
            sum.iter_mut().zip(&entry.accepted.gradient).for_each(|(s, g)| *s += g);
        }
        let relayed = members
            .iter()
            .map(|entry| RelayedGradient {
                actor_id: entry.accepted.actor_id.clone(),
                base_version: entry.accepted.base_version,
                stats: Some(RolloutStats::from(&entry.accepted.stats)),
                norm: entry.accepted.norm,
                id: entry
                    .accepted
                    .id
                    .as_ref()
                    .map(|id| PushId { session: id.session.clone().into(), sequence: id.sequence }),
            })
            .collect();
        self.sequence += 1;
        let push = GradientPush {
            actor_id: self.upstream.relay_id.clone(),
            fingerprint: Some(self.upstream.fingerprint.clone()),
            base_version: members.iter().map(|entry| entry.accepted.base_version).min().unwrap_or(0),
            gradient: codec::encode(&sum, self.codec).into(),
            stats: None,
            reply_with_weights: true,
            id: Some(PushId { session: self.session.clone(), sequence: self.sequence }),
            lineage: session.lineage.clone(),
            relayed: Some(RelayedSum { members: relayed }),
        };
        metrics::counter!("vsn_relay_sums_sent_total").increment(1);
        metrics::histogram!("vsn_relay_sum_gradients").record(members.len() as f64);
        let (upstream, stop, sequence) = (self.upstream.clone(), self.stop.clone(), self.sequence);
        self.in_flight.tasks.spawn(async move { (sequence, push_sum(upstream, push, stop).await) });
        self.in_flight.members.insert(sequence, members);
    }

    /// Answers the members of a sum from the learner's reply (or refusal).
    async fn answer(&mut self, members: Vec<Entry>, result: Result<PushReply, Status>) {
        match result {
            Ok(reply) => {
                if let Some(weights) = &reply.weights {
                    self.upstream.offer_weights(weights);
                }
                self.upstream.saw_version(reply.version);
                let weights = self.upstream.weights();
                if reply.conflicts.is_empty() {
                    for entry in members {
                        entry.answer(reply.applied, reply.version, reply.duplicate, &weights);
                    }
                } else {
                    self.resum(members, &reply.conflicts, &weights);
                }
            }
            Err(status) => {
                tracing::warn!(code = ?status.code(), status = %status.message(), gradients = members.len(), "the learner refused a sum; its pushes are told why");
                if status.code() == Code::FailedPrecondition
                    && let Err(error) = self.upstream.register_again().await
                {
                    tracing::warn!(%error, "the relay could not register with the learner again");
                }
                for entry in members {
                    entry.fail(&status);
                }
            }
        }
        self.refill();
    }

    /// A sum the learner sent back for some of its members: those refused on their own are answered with their
    /// refusal, those dropped as stale as not applied, those it had settled before with their first outcome;
    /// those it holds wait a moment, and the others go first in the next sum.
    fn resum(&mut self, members: Vec<Entry>, conflicts: &[MemberConflict], weights: &Option<Weights>) {
        metrics::counter!("vsn_relay_sum_conflicts_total").increment(conflicts.len() as u64);
        tracing::info!(
            conflicts = conflicts.len(),
            gradients = members.len(),
            "the learner sent a sum back for some of its members; the others summed again without them"
        );
        let by_member: HashMap<u32, &MemberConflict> = conflicts.iter().map(|c| (c.member, c)).collect();
        let mut again = Vec::new();
        for (index, entry) in members.into_iter().enumerate() {
            match by_member.get(&(index as u32)) {
                Some(MemberConflict { refused: Some(refusal), .. }) => {
                    entry.fail(&Status::new(Code::from_i32(refusal.code), refusal.message.clone()))
                }
                Some(conflict) if conflict.held => self.parked.push((Instant::now() + PARK, entry)),
                Some(conflict) => entry.answer(conflict.applied, conflict.version, !conflict.stale, weights),
                None => again.push(entry),
            }
        }
        // First in the next sum; a push of the same actor that came meanwhile waits for the one after.
        for entry in again.into_iter().rev() {
            if let Some(at) = self.pending.iter().position(|p| p.accepted.actor_id == entry.accepted.actor_id) {
                self.later.push_front(self.pending.remove(at));
            }
            self.pending.insert(0, entry);
        }
    }

    /// At a stop: what no sum holds is answered UNAVAILABLE, so that its actors send it again wherever they
    /// reconnect; the sum in flight is waited for a moment.
    async fn finish(mut self, gradients: &mut mpsc::Receiver<Gradient>) {
        let stopping = Status::unavailable("the relay is stopping: send the push again");
        while let Ok(gradient) = gradients.try_recv() {
            let _ = gradient.reply.send(Err(stopping.clone()));
        }
        for entry in self.pending.drain(..).chain(self.later.drain(..)).chain(self.parked.drain(..).map(|(_, e)| e)) {
            entry.fail(&stopping);
        }
        let grace = tokio::time::Instant::now() + super::SHUTDOWN_GRACE;
        while !self.in_flight.tasks.is_empty() {
            match tokio::time::timeout_at(grace, self.in_flight.tasks.join_next()).await {
                Ok(Some(Ok((sequence, result)))) => {
                    let members = self.in_flight.members.remove(&sequence).unwrap_or_default();
                    self.answer(members, result).await;
                }
                Ok(_) => {}
                Err(_elapsed) => break,
            }
        }
        let flying: Vec<Entry> = std::mem::take(&mut self.in_flight.members).into_values().flatten().collect();
        let left = self.pending.drain(..).chain(self.later.drain(..)).chain(self.parked.drain(..).map(|(_, e)| e));
        for entry in left.chain(flying) {
            entry.fail(&stopping);
        }
    }
}

/// Sends one sum, and sends it again, with the same identity, while the learner is away or the connection
/// breaks (its reply may be what was lost: the learner then answers with the first outcome). At a stop it gives
/// up after the first failure.
async fn push_sum(
    upstream: Arc<Upstream>,
    push: GradientPush,
    stop: watch::Receiver<bool>,
) -> Result<PushReply, Status> {
    let mut delay = Duration::from_millis(50);
    loop {
        match upstream.client().push_gradients(push.clone()).await {
            Ok(reply) => return Ok(reply.into_inner()),
            Err(status) if is_transient(&status) && !*stop.borrow() => {
                metrics::counter!("vsn_relay_sums_resent_total").increment(1);
                tracing::info!(status = %status.message(), retry_in_ms = delay.as_millis() as u64, "the learner did not answer a sum; sending it again");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(2));
            }
            Err(status) => return Err(status),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::dedup::PushId as HeldId;

    const LINEAGE: &[u8] = b"lineage-1";

    fn summer() -> Summer {
        let (_stop_tx, stop) = watch::channel(false);
        Summer {
            session: bytes::Bytes::from_static(b"relay-session"),
            ..Summer::new(Upstream::unconnected(LINEAGE), SumRule::default(), stop)
        }
    }

    /// A validated push of `actor` with identity (`session`, `sequence`), and where its answer arrives.
    fn gradient(
        actor: &str,
        session: &[u8],
        sequence: u64,
    ) -> (Gradient, oneshot::Receiver<Result<PushReply, Status>>) {
        let (reply, answer) = oneshot::channel();
        let accepted = Accepted {
            actor_id: actor.into(),
            client: "127.0.0.1".into(),
            gradient: vec![1.0, 2.0],
            norm: 5f64.sqrt(),
            base_version: 0,
            stats: Default::default(),
            id: Some(HeldId { client: "127.0.0.1".into(), session: session.to_vec(), sequence }),
            paths: Vec::new(),
            slot: None,
            relayed: Vec::new(),
        };
        (Gradient { accepted, lineage: bytes::Bytes::from_static(LINEAGE), with_weights: false, reply }, answer)
    }

    fn actors(entries: &[Entry]) -> Vec<&str> {
        entries.iter().map(|entry| entry.accepted.actor_id.as_str()).collect()
    }

    fn answered(answer: &mut oneshot::Receiver<Result<PushReply, Status>>) -> Result<PushReply, Status> {
        answer.try_recv().expect("answered")
    }

    #[tokio::test]
    async fn copies_of_a_held_push_wait_for_its_outcome_up_to_a_bound() {
        let mut summer = summer();
        let now = Instant::now();
        let mut answers = Vec::new();
        for _ in 0..=MAX_COPIES {
            let (push, answer) = gradient("a", b"s", 1);
            summer.add(push, now);
            answers.push(answer);
        }
        assert_eq!(summer.pending.len(), 1, "copies join the push they copy, not the sum");
        assert_eq!(summer.pending[0].replies.len(), MAX_COPIES);
        let refused = answered(answers.last_mut().expect("answers")).expect_err("one copy too many");
        assert_eq!(refused.code(), Code::ResourceExhausted);

        summer.pending.remove(0).answer(true, 3, false, &None);
        let replies: Vec<PushReply> = answers[..MAX_COPIES].iter_mut().map(|a| answered(a).expect("reply")).collect();
        assert!(replies.iter().all(|reply| reply.applied && reply.version == 3));
        assert!(!replies[0].duplicate, "the first push is answered as the learner answered it");
        assert!(replies[1..].iter().all(|reply| reply.duplicate), "its copies as duplicates");
    }

    #[tokio::test]
    async fn an_actor_has_one_gradient_a_sum_and_a_bounded_queue_for_later_ones() {
        let mut summer = summer();
        let now = Instant::now();
        let mut answers = Vec::new();
        for sequence in 1..=(MAX_LATER_PER_ACTOR as u64 + 2) {
            let (push, answer) = gradient("a", b"s", sequence);
            summer.add(push, now);
            answers.push(answer);
        }
        let (push, _b) = gradient("b", b"t", 1);
        summer.add(push, now);
        assert_eq!(actors(&summer.pending), ["a", "b"]);
        assert_eq!(summer.later.len(), MAX_LATER_PER_ACTOR);
        let refused = answered(answers.last_mut().expect("answers")).expect_err("over the per-actor queue");
        assert_eq!(refused.code(), Code::ResourceExhausted);
        assert!(refused.message().contains("\"a\""), "{}", refused.message());

        // The next sum takes the oldest waiting gradient of `a`, and only one.
        summer.pending.clear();
        summer.refill();
        assert_eq!(actors(&summer.pending), ["a"]);
        assert_eq!(summer.pending[0].accepted.id.as_ref().map(|id| id.sequence), Some(2));
        assert_eq!(summer.later.len(), MAX_LATER_PER_ACTOR - 1);
    }

    #[tokio::test]
    async fn the_relay_holds_a_bounded_number_of_gradients() {
        let mut summer = summer();
        let now = Instant::now();
        let mut receivers = Vec::new();
        for actor in 0..MAX_HELD {
            let (push, answer) = gradient(&format!("actor-{actor}"), format!("s{actor}").as_bytes(), 1);
            summer.add(push, now);
            receivers.push(answer);
        }
        assert_eq!(summer.held(), MAX_HELD);
        let (push, mut answer) = gradient("one-more", b"late", 1);
        summer.add(push, now);
        let refused = answered(&mut answer).expect_err("over the relay's bound");
        assert_eq!(refused.code(), Code::ResourceExhausted);
        assert_eq!(summer.held(), MAX_HELD, "nothing held beyond the bound");
        assert!(receivers.iter_mut().all(|answer| answer.try_recv().is_err()), "the held ones still wait");
    }

    #[tokio::test]
    async fn a_sum_sent_back_answers_each_member_by_its_conflict_and_sums_the_rest_again_first() {
        let mut summer = summer();
        let mut answers = HashMap::new();
        let mut members = Vec::new();
        for actor in ["refused", "held", "settled", "stale", "again"] {
            let (push, answer) = gradient(actor, actor.as_bytes(), 1);
            let Gradient { accepted, lineage, with_weights, reply } = push;
            members.push(Entry { accepted, lineage, replies: vec![(reply, with_weights)], since: Instant::now() });
            answers.insert(actor, answer);
        }
        // A newer push of the member sent again came meanwhile, and so did another actor's.
        let (newer, mut newer_answer) = gradient("again", b"again", 2);
        summer.add(newer, Instant::now());
        let (other, _other) = gradient("other", b"other", 1);
        summer.add(other, Instant::now());

        let conflicts = [
            MemberConflict {
                member: 0,
                refused: Some(vsn_proto::v1::MemberRefusal {
                    code: Code::PermissionDenied as i32,
                    message: "not registered through this relay".into(),
                }),
                ..Default::default()
            },
            MemberConflict { member: 1, held: true, ..Default::default() },
            MemberConflict { member: 2, applied: true, version: 7, ..Default::default() },
            MemberConflict { member: 3, stale: true, version: 8, ..Default::default() },
        ];
        summer.resum(members, &conflicts, &None);

        let refused = answered(answers.get_mut("refused").expect("refused")).expect_err("its own refusal");
        assert_eq!(refused.code(), Code::PermissionDenied);
        assert_eq!(refused.message(), "not registered through this relay");
        let settled = answered(answers.get_mut("settled").expect("settled")).expect("its first outcome");
        assert!(settled.applied && settled.duplicate && settled.version == 7, "{settled:?}");
        let stale = answered(answers.get_mut("stale").expect("stale")).expect("dropped as stale");
        assert!(!stale.applied && !stale.duplicate && stale.version == 8, "{stale:?}");
        assert!(answers.get_mut("held").expect("held").try_recv().is_err(), "a held member waits");
        let parked: Vec<&str> = summer.parked.iter().map(|(_, entry)| entry.accepted.actor_id.as_str()).collect();
        assert_eq!(parked, ["held"]);
        assert_eq!(actors(&summer.pending), ["again", "other"], "the member sent again goes first");
        assert_eq!(summer.pending[0].accepted.id.as_ref().map(|id| id.sequence), Some(1));
        assert_eq!(actors(summer.later.make_contiguous()), ["again"], "its newer push waits for the sum after");
        assert!(newer_answer.try_recv().is_err());

        // The parked member goes again once its pause is over.
        summer.unpark(Instant::now() + PARK);
        assert!(summer.parked.is_empty());
        assert_eq!(actors(&summer.pending), ["again", "other", "held"]);
    }
}

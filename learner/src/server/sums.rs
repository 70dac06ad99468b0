//! A relay's sums as a state machine of the caller's clock: validated, clipped gradients gathered by the
//! learner's own batch rule (as many as the relay's actors that push would give the learner at its target
//! staleness, or what came within the deadline), up to `SumRule::in_flight` sums travelling at once, each one's
//! members answered from the learner's reply.
//!
//! A sum holds at most one gradient of each actor id (the learner's rule for a batch); a later push of that actor
//! waits for the next sum. A push sent again while the relay still holds it (in a sum being gathered, in flight,
//! or waiting) waits for that push's outcome beside it. When the learner refuses a sum because it saw some of its
//! gradients before (`PushReply.conflicts`), those settled are answered with their first outcome, those still
//! held by the learner wait a moment and go in a later sum, and the rest go again at once.
//!
//! **Architecture invariant:** [`Sums`] knows no runtime and no network: every call takes the instant it happens
//! at, and what is to be answered is returned, each answer with the caller's own token of where it goes. The
//! relay's task (`relay::sum`) drives it at wall-clock instants over gRPC; the emulated cluster
//! (`server::emulate`) at virtual ones, so an emulated relay sums as a real one does.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use tonic::{Code, Status};
use vsn_proto::v1::{MemberConflict, PushReply};

use super::aggregate::{AggregationRule, BatchClock};
use super::dedup::PushId;
use super::pushers::Pushers;
use super::validate::{Accepted, Refusal};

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
pub const MAX_SUM: usize = 256;

/// Gradients the relay holds at most, gathering or waiting (each is a whole parameter vector).
pub const MAX_HELD: usize = 512;

/// Pushes of one actor that may wait for a later sum.
pub const MAX_LATER_PER_ACTOR: usize = 4;

/// Copies of one held push that may wait for its outcome.
pub const MAX_COPIES: usize = 4;

/// How long a gradient the learner still holds in a batch (sent again through this relay while an earlier
/// relay's sum holds it) waits before it goes in a sum again.
pub const PARK: Duration = Duration::from_millis(50);

/// What a member's push is answered: the learner's reply for it (without weights, which the caller adds for
/// the pushes that asked), or a refusal.
pub type Answer = Result<PushReply, Status>;

/// A gradient the relay holds, with where each push of it waits for its outcome (`R`: the caller's token; copies
/// after the first).
pub struct Held<R> {
    /// The push, validated and clipped.
    pub accepted: Accepted,
    /// The lineage it was validated against.
    pub lineage: bytes::Bytes,
    replies: Vec<R>,
    since: Instant,
}

impl<R> Held<R> {
    fn holds(&self, id: &PushId) -> bool {
        self.accepted.id.as_ref().is_some_and(|own| own.session == id.session && own.sequence == id.sequence)
    }

    /// Every reply answered: the first as the learner answered, the copies as duplicates.
    fn answer(self, applied: bool, version: u64, duplicate: bool, out: &mut Vec<(R, Answer)>) {
        for (index, reply) in self.replies.into_iter().enumerate() {
            let duplicate = duplicate || index > 0;
            out.push((reply, Ok(PushReply { applied, version, weights: None, duplicate, conflicts: Vec::new() })));
        }
    }

    fn fail(self, status: &Status, out: &mut Vec<(R, Answer)>) {
        out.extend(self.replies.into_iter().map(|reply| (reply, Err(status.clone()))));
    }
}

/// A sum to send: its sequence (the relay's push identity's, one a sum), the summed gradient and the lowest base
/// version of its members ([`Sums::members`]).
#[derive(Debug)]
pub struct Sum {
    /// This sum's sequence number, from 1.
    pub sequence: u64,
    /// The members' gradients added up.
    pub gradient: Vec<f32>,
    /// The oldest weights a member was computed from.
    pub base_version: u64,
}

/// A relay's sums: what is gathered, waits or travels.
pub struct Sums<R> {
    rule: SumRule,
    /// The next sum, at most one gradient an actor.
    pending: Vec<Held<R>>,
    /// Gradients whose actor has one in `pending`, oldest first.
    later: VecDeque<Held<R>>,
    /// Gradients the learner still holds through another path, with when they may go again.
    parked: Vec<(Instant, Held<R>)>,
    /// The sums sent and not yet answered, by sequence.
    flying: HashMap<u64, Vec<Held<R>>>,
    pushers: Pushers,
    clock: BatchClock,
    sequence: u64,
}

impl<R> Sums<R> {
    /// Nothing gathered, held or in flight.
    pub fn new(rule: SumRule) -> Self {
        Self {
            rule,
            pending: Vec::new(),
            later: VecDeque::new(),
            parked: Vec::new(),
            flying: HashMap::new(),
            pushers: Pushers::default(),
            clock: BatchClock::default(),
            sequence: 0,
        }
    }

    /// Gradients a sum aims at: the learner's batch rule for this relay's actors that push.
    pub fn target(&self, now: Instant) -> usize {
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

    /// Sums sent and not yet answered.
    pub fn in_flight(&self) -> usize {
        self.flying.len()
    }

    fn room(&self) -> bool {
        self.flying.len() < self.rule.in_flight.max(1)
    }

    /// Whether a sum is to be sent at `now` (after [`Sums::unpark`]): there is room in flight, and the gathered
    /// gradients reach the target or the first of them has waited its deadline.
    pub fn ready(&self, now: Instant) -> bool {
        let target = self.target(now);
        self.room() && self.deadline(target).is_some_and(|at| self.pending.len() >= target || now >= at)
    }

    /// The next instant something is due without an arrival: the gathered sum's deadline (while there is room
    /// in flight) or a parked gradient's pause ending.
    pub fn wake(&self, now: Instant) -> Option<Instant> {
        let deadline = self.room().then(|| self.deadline(self.target(now))).flatten();
        [deadline, self.parked.iter().map(|p| p.0).min()].into_iter().flatten().min()
    }

    /// Gradients held, gathered, waiting, parked or in flight.
    pub fn held(&self) -> usize {
        let flying: usize = self.flying.values().map(Vec::len).sum();
        self.pending.len() + self.later.len() + self.parked.len() + flying
    }

    /// The entry that holds push `id`, wherever it waits.
    fn holding(&mut self, id: &PushId) -> Option<&mut Held<R>> {
        let flying = self.flying.values_mut().flatten();
        self.pending
            .iter_mut()
            .chain(self.later.iter_mut())
            .chain(self.parked.iter_mut().map(|(_, entry)| entry))
            .chain(flying)
            .find(|entry| entry.holds(id))
    }

    /// Takes a validated gradient arriving at `now`, answered at `reply`; gives `reply` back with its refusal
    /// when the relay cannot hold it (too many copies of one push, of one actor's pushes, or of gradients).
    pub fn add(
        &mut self,
        accepted: Accepted,
        lineage: bytes::Bytes,
        reply: R,
        now: Instant,
    ) -> Result<(), (R, Status)> {
        self.pushers.arrived("", &accepted.actor_id, now);
        self.clock.arrived(now);
        metrics::counter!("vsn_relay_gradients_received_total").increment(1);
        if let Some(id) = &accepted.id
            && let Some(entry) = self.holding(id)
        {
            if entry.replies.len() >= MAX_COPIES {
                let refusal = "more copies of this push wait for its outcome than the relay keeps";
                return Err((reply, Status::resource_exhausted(refusal)));
            }
            entry.replies.push(reply);
            return Ok(());
        }
        if self.held() >= MAX_HELD {
            return Err((
                reply,
                Status::resource_exhausted(format!(
                    "the relay holds {MAX_HELD} gradients already: the learner is slow or away; push again later"
                )),
            ));
        }
        let actor = &accepted.actor_id;
        let in_next = self.has_actor(actor);
        if in_next && self.later.iter().filter(|held| &held.accepted.actor_id == actor).count() >= MAX_LATER_PER_ACTOR {
            let refusal = format!("actor {actor:?} has {MAX_LATER_PER_ACTOR} pushes waiting at the relay already");
            return Err((reply, Status::resource_exhausted(refusal)));
        }
        let entry = Held { accepted, lineage, replies: vec![reply], since: now };
        match in_next {
            false => self.pending.push(entry),
            true => self.later.push_back(entry),
        }
        Ok(())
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

    /// Gradients whose pause is over at `now` wait for a sum again.
    pub fn unpark(&mut self, now: Instant) {
        if self.parked.iter().any(|(at, _)| *at <= now) {
            let (due, parked): (Vec<_>, Vec<_>) =
                std::mem::take(&mut self.parked).into_iter().partition(|(at, _)| *at <= now);
            self.parked = parked;
            self.later.extend(due.into_iter().map(|(_, entry)| entry));
            self.refill();
        }
    }

    /// Takes the gathered gradients as one sum, in flight until [`Sums::answered`]. Those computed from the
    /// weights of an earlier learner start than `lineage` are refused as the learner would refuse them, into
    /// `answers`; `None` when no gradient is left to send.
    pub fn take(&mut self, lineage: &[u8], answers: &mut Vec<(R, Answer)>) -> Option<Sum> {
        let take = self.pending.len().min(MAX_SUM);
        let (members, earlier): (Vec<_>, Vec<_>) =
            self.pending.drain(..take).partition(|entry| entry.lineage == lineage);
        for entry in earlier {
            entry.fail(&Refusal::Lineage.status(), answers);
        }
        self.refill();
        let first = members.first()?;
        let mut gradient = first.accepted.gradient.clone();
        for entry in &members[1..] {
            gradient.iter_mut().zip(&entry.accepted.gradient).for_each(|(s, g)| *s += g);
        }
        let base_version = members.iter().map(|entry| entry.accepted.base_version).min().unwrap_or(0);
        self.sequence += 1;
        self.flying.insert(self.sequence, members);
        Some(Sum { sequence: self.sequence, gradient, base_version })
    }

    /// The members of the sum in flight `sequence`, in the order the sum names them.
    pub fn members(&self, sequence: u64) -> impl Iterator<Item = &Accepted> {
        self.flying.get(&sequence).into_iter().flatten().map(|entry| &entry.accepted)
    }

    /// The learner's answer to sum `sequence`, at `now`: its members' answers. A reply that sends some members
    /// back (`conflicts`) answers those refused on their own with their refusal, those dropped as stale as not
    /// applied, those settled before with their first outcome; those the learner holds wait [`PARK`], and the
    /// others go first in the next sum.
    pub fn answered(&mut self, sequence: u64, result: Answer, now: Instant) -> Vec<(R, Answer)> {
        let members = self.flying.remove(&sequence).unwrap_or_default();
        let mut answers = Vec::new();
        match result {
            Ok(reply) if reply.conflicts.is_empty() => {
                for entry in members {
                    entry.answer(reply.applied, reply.version, reply.duplicate, &mut answers);
                }
            }
            Ok(reply) => self.resum(members, &reply.conflicts, now, &mut answers),
            Err(status) => {
                for entry in members {
                    entry.fail(&status, &mut answers);
                }
            }
        }
        self.refill();
        answers
    }

    fn resum(&mut self, members: Vec<Held<R>>, conflicts: &[MemberConflict], now: Instant, out: &mut Vec<(R, Answer)>) {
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
                    entry.fail(&Status::new(Code::from_i32(refusal.code), refusal.message.clone()), out)
                }
                Some(conflict) if conflict.held => self.parked.push((now + PARK, entry)),
                Some(conflict) => entry.answer(conflict.applied, conflict.version, !conflict.stale, out),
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

    /// Every reply of the gradients no sum in flight holds (gathered, waiting, parked), given up: at a stop.
    pub fn drain_waiting(&mut self) -> Vec<R> {
        let parked = self.parked.drain(..).map(|(_, entry)| entry);
        let entries: Vec<Held<R>> = self.pending.drain(..).chain(self.later.drain(..)).chain(parked).collect();
        entries.into_iter().flat_map(|entry| entry.replies).collect()
    }

    /// Every reply the relay still holds, in flight too, given up.
    pub fn drain_all(&mut self) -> Vec<R> {
        let mut replies = self.drain_waiting();
        let flying: Vec<Held<R>> = std::mem::take(&mut self.flying).into_values().flatten().collect();
        replies.extend(flying.into_iter().flat_map(|entry| entry.replies));
        replies
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINEAGE: &[u8] = b"lineage-1";

    /// A validated push of `actor` with identity (`session`, `sequence`).
    fn accepted(actor: &str, session: &[u8], sequence: u64) -> Accepted {
        Accepted {
            actor_id: actor.into(),
            client: "127.0.0.1".into(),
            gradient: vec![1.0, 2.0],
            norm: 5f64.sqrt(),
            base_version: 0,
            stats: Default::default(),
            id: Some(PushId { client: "127.0.0.1".into(), session: session.to_vec(), sequence }),
            paths: Vec::new(),
            slot: None,
            relayed: Vec::new(),
        }
    }

    fn lineage() -> bytes::Bytes {
        bytes::Bytes::from_static(LINEAGE)
    }

    fn actors<R>(entries: impl IntoIterator<Item = impl std::borrow::Borrow<Held<R>>>) -> Vec<String> {
        entries.into_iter().map(|entry| entry.borrow().accepted.actor_id.clone()).collect()
    }

    #[test]
    fn copies_of_a_held_push_wait_for_its_outcome_up_to_a_bound() {
        let mut sums = Sums::new(SumRule::default());
        let now = Instant::now();
        for copy in 0..MAX_COPIES {
            assert!(sums.add(accepted("a", b"s", 1), lineage(), copy, now).is_ok());
        }
        let (refused, status) = sums.add(accepted("a", b"s", 1), lineage(), MAX_COPIES, now).unwrap_err();
        assert_eq!((refused, status.code()), (MAX_COPIES, Code::ResourceExhausted), "one copy too many");
        assert_eq!(sums.pending.len(), 1, "copies join the push they copy, not the sum");

        let sum = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        assert_eq!(sum.gradient, [1.0, 2.0], "one gradient, however many copies");
        let reply = PushReply { applied: true, version: 3, ..PushReply::default() };
        let answers = sums.answered(sum.sequence, Ok(reply), now);
        let replies: Vec<(usize, PushReply)> = answers.into_iter().map(|(r, a)| (r, a.expect("reply"))).collect();
        assert_eq!(replies.iter().map(|(r, _)| *r).collect::<Vec<_>>(), (0..MAX_COPIES).collect::<Vec<_>>());
        assert!(replies.iter().all(|(_, reply)| reply.applied && reply.version == 3));
        assert!(!replies[0].1.duplicate, "the first push is answered as the learner answered it");
        assert!(replies[1..].iter().all(|(_, reply)| reply.duplicate), "its copies as duplicates");
        assert_eq!(sums.held(), 0);
    }

    #[test]
    fn an_actor_has_one_gradient_a_sum_and_a_bounded_queue_for_later_ones() {
        let mut sums = Sums::new(SumRule::default());
        let now = Instant::now();
        for sequence in 1..=(MAX_LATER_PER_ACTOR as u64 + 1) {
            assert!(sums.add(accepted("a", b"s", sequence), lineage(), sequence, now).is_ok());
        }
        let over = MAX_LATER_PER_ACTOR as u64 + 2;
        let (refused, status) = sums.add(accepted("a", b"s", over), lineage(), over, now).unwrap_err();
        assert_eq!((refused, status.code()), (over, Code::ResourceExhausted));
        assert!(status.message().contains("\"a\""), "{}", status.message());
        assert!(sums.add(accepted("b", b"t", 1), lineage(), 100, now).is_ok());
        assert_eq!(actors(&sums.pending), ["a", "b"]);
        assert_eq!(sums.later.len(), MAX_LATER_PER_ACTOR);

        // The next sum takes the oldest waiting gradient of `a`, and only one.
        let sum = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        assert_eq!(sum.gradient, [2.0, 4.0], "a and b added up");
        assert_eq!(actors(&sums.pending), ["a"]);
        assert_eq!(sums.pending[0].accepted.id.as_ref().map(|id| id.sequence), Some(2));
        assert_eq!(sums.later.len(), MAX_LATER_PER_ACTOR - 1);
        assert_eq!(sums.members(sum.sequence).map(|m| m.actor_id.as_str()).collect::<Vec<_>>(), ["a", "b"]);
    }

    #[test]
    fn the_relay_holds_a_bounded_number_of_gradients() {
        let mut sums = Sums::new(SumRule::default());
        let now = Instant::now();
        for actor in 0..MAX_HELD {
            let push = accepted(&format!("actor-{actor}"), format!("s{actor}").as_bytes(), 1);
            assert!(sums.add(push, lineage(), actor, now).is_ok());
        }
        assert_eq!(sums.held(), MAX_HELD);
        let (refused, status) = sums.add(accepted("one-more", b"late", 1), lineage(), MAX_HELD, now).unwrap_err();
        assert_eq!((refused, status.code()), (MAX_HELD, Code::ResourceExhausted), "over the relay's bound");
        assert_eq!(sums.held(), MAX_HELD, "nothing held beyond the bound");
        // A sum holds at most MAX_SUM; what it does not hold stays gathered for the next.
        let sum = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        assert_eq!(sums.members(sum.sequence).count(), MAX_SUM);
        assert_eq!((sums.held(), sums.in_flight()), (MAX_HELD, 1));
        assert_eq!(sums.drain_all().len(), MAX_HELD, "every held push is given up at a stop");
        assert_eq!(sums.held(), 0);
    }

    #[test]
    fn a_sum_goes_at_its_target_or_its_deadline_and_no_more_fly_than_the_rule_allows() {
        let rule = SumRule { fixed_wait: Some(Duration::from_millis(10)), in_flight: 1, ..SumRule::default() };
        let mut sums = Sums::new(rule);
        let start = Instant::now();
        assert!(!sums.ready(start) && sums.wake(start).is_none(), "nothing gathered");
        sums.add(accepted("a", b"a", 1), lineage(), 1, start).unwrap();
        // One actor seen once: a target of one.
        assert_eq!(sums.target(start), 1);
        assert!(sums.ready(start));
        let first = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        sums.add(accepted("a", b"a", 2), lineage(), 2, start).unwrap();
        assert!(!sums.ready(start), "one sum in flight is the rule's bound");
        assert_eq!(sums.wake(start), None, "nothing is due while there is no room");
        sums.answered(first.sequence, Ok(PushReply::default()), start);
        assert!(sums.ready(start));
        // A sum of an earlier lineage's gradient is refused as the learner refuses it, and no sum goes.
        let mut answers = Vec::new();
        let stale = bytes::Bytes::from_static(b"lineage-0");
        let mut other = Sums::new(rule);
        other.add(accepted("b", b"b", 1), stale, 7, start).unwrap();
        assert!(other.take(LINEAGE, &mut answers).is_none());
        assert_eq!(answers.len(), 1);
        assert_eq!(answers[0].0, 7);
        assert_eq!(answers[0].1.as_ref().unwrap_err().code(), Refusal::Lineage.status().code());
    }

    #[test]
    fn a_sum_sent_back_answers_each_member_by_its_conflict_and_sums_the_rest_again_first() {
        let mut sums = Sums::new(SumRule::default());
        let now = Instant::now();
        for actor in ["refused", "held", "settled", "stale", "again"] {
            sums.add(accepted(actor, actor.as_bytes(), 1), lineage(), actor, now).unwrap();
        }
        let sum = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        // A newer push of the member sent again came meanwhile, and so did another actor's.
        sums.add(accepted("again", b"again", 2), lineage(), "again, newer", now).unwrap();
        sums.add(accepted("other", b"other", 1), lineage(), "other", now).unwrap();

        let conflicts = vec![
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
        let answers: HashMap<&str, Answer> =
            sums.answered(sum.sequence, Ok(PushReply { conflicts, ..PushReply::default() }), now).into_iter().collect();
        assert_eq!(answers.len(), 3, "refused, settled and stale are answered: {:?}", answers.keys());
        let refused = answers["refused"].as_ref().expect_err("its own refusal");
        assert_eq!((refused.code(), refused.message()), (Code::PermissionDenied, "not registered through this relay"));
        let settled = answers["settled"].as_ref().expect("its first outcome");
        assert!(settled.applied && settled.duplicate && settled.version == 7, "{settled:?}");
        let stale = answers["stale"].as_ref().expect("dropped as stale");
        assert!(!stale.applied && !stale.duplicate && stale.version == 8, "{stale:?}");
        assert_eq!(actors(sums.parked.iter().map(|(_, entry)| entry)), ["held"], "a held member waits");
        assert_eq!(actors(&sums.pending), ["again", "other"], "the member sent again goes first");
        assert_eq!(sums.pending[0].accepted.id.as_ref().map(|id| id.sequence), Some(1));
        assert_eq!(actors(sums.later.make_contiguous().iter()), ["again"], "its newer push waits for the sum after");

        // The parked member goes again once its pause is over, and not before.
        assert!(sums.wake(now).is_some_and(|at| at <= now + PARK), "due by the end of the pause");
        sums.unpark(now + PARK - Duration::from_millis(1));
        assert_eq!(sums.parked.len(), 1);
        sums.unpark(now + PARK);
        assert!(sums.parked.is_empty());
        assert_eq!(actors(&sums.pending), ["again", "other", "held"]);
    }

    #[test]
    fn a_refused_sum_fails_each_member_with_the_learners_status() {
        let mut sums = Sums::new(SumRule::default());
        let now = Instant::now();
        sums.add(accepted("a", b"a", 1), lineage(), 'a', now).unwrap();
        sums.add(accepted("a", b"a", 1), lineage(), 'c', now).unwrap();
        sums.add(accepted("b", b"b", 1), lineage(), 'b', now).unwrap();
        let sum = sums.take(LINEAGE, &mut Vec::new()).expect("a sum");
        let answers = sums.answered(sum.sequence, Err(Status::unavailable("away")), now);
        let refused: Vec<(char, Code)> = answers.into_iter().map(|(r, a)| (r, a.unwrap_err().code())).collect();
        assert_eq!(refused, [('a', Code::Unavailable), ('c', Code::Unavailable), ('b', Code::Unavailable)]);
        assert_eq!(sums.held(), 0);
    }
}

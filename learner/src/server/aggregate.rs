//! How gradients become updates: the rule that gathers the pushes arriving for one update into a batch whose
//! staleness-weighted mean is one optimizer step.
//!
//! - **Batch size from the actors that push.** With one push in flight an actor's gradient comes from the weights
//!   answered to its push before last, so with N actors pushing at one rate a gradient is about 2N/B − 1 versions
//!   old when updates average B pushes. [`AggregationRule::batch_size`] picks B = ⌈2N / (s + 1)⌉ for the target
//!   staleness s (3 by default) and the N actors whose pushes keep arriving (`pushers`; never the weight streams
//!   held open), so staleness stays near s whatever N is; at 2 actors B is 1, the learner of earlier builds.
//! - **The line first.** When more pushes have been received and wait to be taken than B, a full batch takes them
//!   before it is applied, up to 4B (`Applier::ready`): each update made while they wait would make every one of
//!   them a version staler, and they were computed from the same weights.
//! - **A quorum, not a barrier.** A batch is applied once it holds B pushes, or once its first push has waited
//!   [`BatchClock::deadline`] (twice the time B pushes take to arrive at the recent rate), so an update never
//!   waits for stragglers or for actors that went away. The rate is of pushes arriving freely: the time a batch
//!   held its pushes until its deadline is not counted as a gap ([`BatchClock::held`]), so a deadline never
//!   lengthens the next one.
//! - **Fairness.** A batch takes at most one gradient per actor id (a relay's sum counts its members' ids, not the
//!   relay's); a second push of an id already in the batch waits
//!   for the next one (at most [`MAX_DEFERRED_PER_ACTOR`] wait per id; beyond, a push is not used), so no actor,
//!   however fast, can fill an update with its own pushes.
//! - **Staleness.** A gradient up to `staleness_tolerance` versions old counts fully; an older one is weighted by
//!   tolerance / staleness (Zhang et al. 2016's learning rate divided by staleness, past the staleness the
//!   pipeline itself makes); beyond `max_staleness` it is dropped. The mean is Σ wᵢ·gᵢ / n over the n pushes of
//!   the batch, and the optimizer steps along Σ wᵢ·gᵢ / Σ wᵢ at the rate times the mean weight Σ wᵢ / n
//!   (`Taken::mean_weight`), so stale pushes shrink the step itself, not only a gradient the optimizer's
//!   normalisation would scale back up.

use std::time::{Duration, Instant};

/// Pushes of one actor id that may wait for a later batch because one of its pushes is in the open one.
pub const MAX_DEFERRED_PER_ACTOR: usize = 4;

/// The aggregation settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AggregationRule {
    /// The staleness, in versions, that the batch size aims at.
    pub target_staleness: u64,
    /// Gradients up to this many versions old count fully; older ones are down-weighted.
    pub staleness_tolerance: u64,
    /// Gradients more than this many versions old are dropped.
    pub max_staleness: u64,
    /// How long a batch waits for its quorum; from the push rate ([`BatchClock::deadline`]) when `None`.
    pub quorum_wait: Option<Duration>,
    /// Pushes every update aims at whatever the actors (`--batch-size`); from the actors pushing when `None`.
    pub fixed_batch: Option<usize>,
}

impl Default for AggregationRule {
    fn default() -> Self {
        Self { target_staleness: 3, staleness_tolerance: 8, max_staleness: 64, quorum_wait: None, fixed_batch: None }
    }
}

impl AggregationRule {
    /// Pushes one update averages when `actors` push: ⌈2·actors / (target + 1)⌉, at least 1; the fixed size
    /// when one is set.
    pub fn batch_size(&self, actors: usize) -> usize {
        if let Some(fixed) = self.fixed_batch {
            return fixed.max(1);
        }
        let per = self.target_staleness as usize + 1;
        (2 * actors).div_ceil(per).max(1)
    }

    /// When a batch opened at `opened` and aiming at `batch` pushes is applied however many it holds.
    pub fn deadline(&self, clock: &BatchClock, opened: Instant, batch: usize) -> Instant {
        match self.quorum_wait {
            Some(wait) => opened + wait,
            None => clock.deadline(opened, batch),
        }
    }

    /// The weight of a gradient `staleness` versions old: 1 up to the tolerance, tolerance / staleness beyond.
    pub fn weight(&self, staleness: u64) -> f32 {
        if staleness <= self.staleness_tolerance {
            1.0
        } else {
            self.staleness_tolerance.max(1) as f32 / staleness as f32
        }
    }
}

/// One push in a batch, with what travels with it (its reply and statistics, as the apply thread needs them).
#[derive(Debug)]
pub struct Member<T> {
    /// The actor id it came from.
    pub actor_id: String,
    /// Its staleness when it joined, in versions.
    pub staleness: u64,
    /// Its weight in the sum.
    pub weight: f32,
    /// The rest.
    pub item: T,
}

/// The pushes gathered for the next update, the weighted sum of their gradients and, when the optimizer's rule
/// uses it, the sum of their squares.
#[derive(Debug)]
pub struct Batch<T> {
    sum: Vec<f32>,
    /// `None` when the rule takes the square of the mean, so no push pays for the squares.
    squares: Option<Vec<f32>>,
    members: Vec<Member<T>>,
    /// Gradients in the sum: one a push, a relay's members for its sum.
    gradients: usize,
    /// The sum of those gradients' weights.
    weights: f64,
    /// The actor ids of those gradients (a relay's sum adds its members', not the relay's).
    actors: std::collections::HashSet<String>,
    opened: Option<Instant>,
}

/// What a batch comes to: the mean Σ wᵢ·gᵢ / n over its n gradients, the mean square Σ (wᵢ·gᵢ)² / n element by
/// element (when kept), and the pushes.
#[derive(Debug)]
pub struct Taken<T> {
    /// The update's gradient.
    pub mean: Vec<f32>,
    /// The scale of its single gradients, for the optimizer's statistics; `None` unless the batch keeps squares.
    pub mean_square: Option<Vec<f32>>,
    /// The mean of its gradients' staleness weights (1 when none was past the tolerance).
    pub mean_weight: f64,
    /// The pushes, in the order they joined.
    pub members: Vec<Member<T>>,
}

impl<T> Batch<T> {
    /// An empty batch that keeps the sum of squares too when `squares`.
    pub fn new(squares: bool) -> Self {
        Self {
            sum: Vec::new(),
            squares: squares.then(Vec::new),
            members: Vec::new(),
            gradients: 0,
            weights: 0.0,
            actors: Default::default(),
            opened: None,
        }
    }

    /// Gradients gathered: one a push, and a relayed sum's members (what the batch size counts).
    pub fn len(&self) -> usize {
        self.gradients
    }

    /// Whether no push is gathered.
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// When the first push joined; `None` while empty.
    pub fn opened(&self) -> Option<Instant> {
        self.opened
    }

    /// Whether a gradient of `actor_id` is in the batch: its own push, or a member of a relay's sum.
    pub fn has(&self, actor_id: &str) -> bool {
        self.actors.contains(actor_id)
    }

    /// Adds `gradient` with `weight` (the sum is accumulated in the order of joining, so the same joins give the
    /// same bits), now.
    pub fn add(&mut self, member: Member<T>, gradient: &[f32]) {
        self.add_at(member, gradient, Instant::now());
    }

    /// [`Batch::add`] at the instant `now` (a virtual one, in an emulated run), which opens an empty batch.
    pub fn add_at(&mut self, member: Member<T>, gradient: &[f32], now: Instant) {
        let actor = member.actor_id.clone();
        self.add_sum_at(member, gradient, std::iter::once(actor), now);
    }

    /// Adds `sum`, the sum of the gradients of `actors` (a relay's members), with the member's weight, at `now`;
    /// the batch then counts that many gradients more, and holds a gradient of each of those actors. Never with
    /// squares for more than one: a sum does not carry its gradients' own.
    pub fn add_sum_at(
        &mut self,
        member: Member<T>,
        gradient: &[f32],
        actors: impl IntoIterator<Item = String>,
        now: Instant,
    ) {
        let actors: Vec<String> = actors.into_iter().collect();
        let count = actors.len().max(1);
        self.actors.extend(actors);
        assert!(count == 1 || self.squares.is_none(), "a sum of gradients carries no squares of its own");
        self.gradients += count;
        let weight = member.weight;
        self.weights += f64::from(weight) * count as f64;
        if self.members.is_empty() {
            self.sum.clear();
            self.sum.extend(gradient.iter().map(|&g| weight * g));
            if let Some(squares) = &mut self.squares {
                squares.clear();
                squares.extend(self.sum.iter().map(|&s| s * s));
            }
            self.opened = Some(now);
        } else {
            assert_eq!(self.sum.len(), gradient.len(), "gradient length");
            match &mut self.squares {
                Some(squares) => {
                    for ((s, q), &g) in self.sum.iter_mut().zip(squares.iter_mut()).zip(gradient) {
                        let weighted = weight * g;
                        *s += weighted;
                        *q += weighted * weighted;
                    }
                }
                None => self.sum.iter_mut().zip(gradient).for_each(|(s, &g)| *s += weight * g),
            }
        }
        self.members.push(member);
    }

    /// Ends the batch: its mean and mean square (in place of the sums, whose buffers it hands over) and its pushes.
    pub fn take(&mut self) -> Taken<T> {
        let gradients = std::mem::take(&mut self.gradients).max(1);
        let n = gradients as f32;
        let mean_weight = std::mem::take(&mut self.weights) / gradients as f64;
        let mut mean = std::mem::take(&mut self.sum);
        let mut mean_square = self.squares.as_mut().map(std::mem::take);
        if n > 1.0 {
            mean.iter_mut().for_each(|s| *s /= n);
            mean_square.iter_mut().flatten().for_each(|q| *q /= n);
        }
        self.opened = None;
        self.actors.clear();
        Taken { mean, mean_square, mean_weight, members: std::mem::take(&mut self.members) }
    }
}

/// Pushes that wait for a later batch because their actor already has one in the open batch, oldest first.
#[derive(Debug)]
pub struct Deferred<T> {
    /// (actor id, client, when it was first deferred, the push), oldest first.
    waiting: Vec<Waiting<T>>,
}

/// One push waiting for a later batch.
#[derive(Debug)]
pub struct Waiting<T> {
    /// Its actor id.
    pub actor_id: String,
    /// Its client (`Accepted::client`).
    pub client: String,
    /// When it first waited.
    pub since: Instant,
    /// The push.
    pub item: T,
}

impl<T> Default for Deferred<T> {
    fn default() -> Self {
        Self { waiting: Vec::new() }
    }
}

impl<T> Deferred<T> {
    /// Keeps `item` for a later batch; gives it back when its actor id has [`MAX_DEFERRED_PER_ACTOR`] waiting
    /// already, or its client `client_bound`.
    pub fn defer(&mut self, waiting: Waiting<T>, client_bound: usize) -> Result<(), T> {
        self.defer_bounded(waiting, MAX_DEFERRED_PER_ACTOR, client_bound)
    }

    /// [`Deferred::defer`] with `actor_bound` pushes of one id instead of [`MAX_DEFERRED_PER_ACTOR`] (a relay's
    /// sums carry many actors' gradients under the relay's id).
    pub fn defer_bounded(&mut self, waiting: Waiting<T>, actor_bound: usize, client_bound: usize) -> Result<(), T> {
        let same_actor = self.waiting.iter().filter(|w| w.actor_id == waiting.actor_id).count();
        let same_client = self.waiting.iter().filter(|w| w.client == waiting.client).count();
        if same_actor >= actor_bound || same_client >= client_bound {
            return Err(waiting.item);
        }
        self.waiting.push(waiting);
        Ok(())
    }

    /// Takes the oldest waiting push of every actor id, in order of arrival, for a new batch.
    pub fn take_one_each(&mut self) -> Vec<Waiting<T>> {
        let mut seen = std::collections::HashSet::new();
        let (taken, kept): (Vec<_>, Vec<_>) =
            std::mem::take(&mut self.waiting).into_iter().partition(|w| seen.insert(w.actor_id.clone()));
        self.waiting = kept;
        taken
    }

    /// Takes every waiting push, in order of arrival.
    pub fn take_all(&mut self) -> Vec<Waiting<T>> {
        std::mem::take(&mut self.waiting)
    }

    /// When the push that has waited longest began to wait.
    pub fn oldest(&self) -> Option<Instant> {
        self.waiting.iter().map(|w| w.since).min()
    }

    /// Pushes waiting.
    pub fn len(&self) -> usize {
        self.waiting.len()
    }

    /// Whether none wait.
    pub fn is_empty(&self) -> bool {
        self.waiting.is_empty()
    }
}

/// The recent rate of pushes, and from it how long a batch may wait for its quorum.
#[derive(Debug, Clone)]
pub struct BatchClock {
    last: Option<Instant>,
    /// Running mean of the seconds between pushes.
    interval_s: f64,
}

impl Default for BatchClock {
    fn default() -> Self {
        Self { last: None, interval_s: 0.01 }
    }
}

/// The shortest wait for a quorum: below it an update would rarely gather a second push.
const MIN_WAIT: Duration = Duration::from_millis(5);

/// The longest wait: an actor whose push is in a batch waits as long for its reply.
const MAX_WAIT: Duration = Duration::from_secs(10);

impl BatchClock {
    /// Notes a push arriving at `now`.
    pub fn arrived(&mut self, now: Instant) {
        if let Some(last) = self.last {
            let gap = now.saturating_duration_since(last).as_secs_f64();
            self.interval_s += 0.05 * (gap - self.interval_s);
        }
        self.last = Some(now);
    }

    /// Notes that a batch was applied at its deadline at `now`: its pushes' actors waited for it (with a push in
    /// flight an actor's next push waits for the answer), so the gap up to the next push is measured from `now`,
    /// not from the last push before the wait. Without this, a batch that waits lengthens the gaps, which
    /// lengthens the next deadline, up to [`MAX_WAIT`].
    pub fn held(&mut self, now: Instant) {
        if self.last.is_some() {
            self.last = Some(now);
        }
    }

    /// When a batch opened at `opened` and aiming at `batch` pushes is applied however many it holds: twice the
    /// time `batch` pushes take to arrive at the recent rate, within [5 ms, 10 s].
    pub fn deadline(&self, opened: Instant, batch: usize) -> Instant {
        let wait = Duration::from_secs_f64((2.0 * batch as f64 * self.interval_s).min(MAX_WAIT.as_secs_f64()));
        opened + wait.clamp(MIN_WAIT, MAX_WAIT)
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn waiting(actor: &str, client: &str, item: usize) -> Waiting<usize> {
        Waiting { actor_id: actor.into(), client: client.into(), since: Instant::now(), item }
    }

    fn items(taken: Vec<Waiting<usize>>) -> Vec<(String, usize)> {
        taken.into_iter().map(|w| (w.actor_id, w.item)).collect()
    }

    #[test]
    fn a_relays_sum_counts_and_holds_its_members_not_the_relay() {
        let mut batch = Batch::new(false);
        let member = |actor: &str| Member { actor_id: actor.into(), staleness: 0, weight: 1.0, item: () };
        batch.add_at(member("direct"), &[1.0, 1.0], Instant::now());
        let members = ["a".to_owned(), "b".to_owned(), "c".to_owned()];
        batch.add_sum_at(member("relay"), &[3.0, 6.0], members, Instant::now());
        assert_eq!(batch.len(), 4, "four gradients");
        assert!(batch.has("direct") && batch.has("a") && batch.has("c"));
        assert!(!batch.has("relay"), "the relay's own id holds no gradient: its next sum may join");
        let taken = batch.take();
        assert_eq!(taken.mean, [1.0, 1.75], "the mean over the four gradients");
        assert_eq!(taken.members.len(), 2);
        assert!(!batch.has("a") && batch.is_empty());
    }

    fn member(actor: &str, staleness: u64, weight: f32) -> Member<()> {
        Member { actor_id: actor.into(), staleness, weight, item: () }
    }

    #[test]
    fn the_batch_follows_the_actors_so_staleness_stays_near_the_target() {
        let rule = AggregationRule::default();
        let sizes: Vec<usize> = [0, 1, 2, 3, 8, 32, 64, 256].iter().map(|&n| rule.batch_size(n)).collect();
        assert_eq!(sizes, [1, 1, 1, 2, 4, 16, 32, 128], "⌈2N/4⌉: at 2 actors one push an update, as before");
        for actors in [2usize, 8, 32, 64, 256] {
            // With one push in flight a gradient is about 2N/B − 1 versions old.
            let staleness = 2.0 * actors as f64 / rule.batch_size(actors) as f64 - 1.0;
            assert!(staleness <= 3.0 + 1e-9, "{actors} actors: {staleness}");
        }
        let tight = AggregationRule { target_staleness: 0, ..rule };
        assert_eq!(tight.batch_size(8), 16, "staleness 0 asks for every push twice over");
        let fixed = AggregationRule { fixed_batch: Some(6), ..rule };
        assert_eq!([fixed.batch_size(0), fixed.batch_size(256)], [6, 6]);
    }

    #[test]
    fn gradients_count_fully_up_to_the_tolerance_then_by_tolerance_over_staleness() {
        let rule = AggregationRule { staleness_tolerance: 8, ..AggregationRule::default() };
        assert_eq!([rule.weight(0), rule.weight(8)], [1.0, 1.0]);
        assert_eq!([rule.weight(16), rule.weight(32)], [0.5, 0.25]);
        let none = AggregationRule { staleness_tolerance: 0, ..rule };
        assert_eq!([none.weight(0), none.weight(1), none.weight(4)], [1.0, 1.0, 0.25], "Zhang et al.: lr / τ");
    }

    #[test]
    fn the_update_is_the_weighted_sum_over_the_count() {
        let mut batch = Batch::new(true);
        assert!(batch.opened().is_none());
        batch.add(member("a", 0, 1.0), &[2.0, 4.0]);
        assert!(batch.opened().is_some() && batch.has("a") && !batch.has("b"));
        batch.add(member("b", 16, 0.5), &[4.0, 0.0]);
        let Taken { mean, mean_square, mean_weight, members } = batch.take();
        assert_eq!(mean, [2.0, 2.0], "(2 + 0.5·4) / 2, (4 + 0) / 2");
        assert_eq!(mean_weight, 0.75, "(1 + 0.5) / 2: the step's share of the rate");
        assert_eq!(mean_square, Some(vec![4.0, 8.0]), "(2² + 2²) / 2, (4² + 0²) / 2");
        assert_eq!(members.iter().map(|m| m.actor_id.as_str()).collect::<Vec<_>>(), ["a", "b"]);
        assert!(batch.is_empty() && batch.opened().is_none());
        batch.add(member("c", 0, 1.0), &[1.0, -3.0]);
        let one = batch.take();
        assert_eq!(
            (one.mean, one.mean_square),
            (vec![1.0, -3.0], Some(vec![1.0, 9.0])),
            "one push is its own, exactly"
        );
        let mut plain = Batch::new(false);
        plain.add(member("d", 0, 1.0), &[2.0]);
        plain.add(member("e", 0, 1.0), &[4.0]);
        let taken = plain.take();
        assert_eq!((taken.mean, taken.mean_square), (vec![3.0], None), "no squares unless kept");
        assert_eq!(taken.mean_weight, 1.0);
    }

    #[test]
    fn an_actor_has_one_push_a_batch_and_a_bounded_number_waiting() {
        let mut deferred = Deferred::default();
        for n in 0..MAX_DEFERRED_PER_ACTOR {
            deferred.defer(waiting("fast", "host", n), 100).unwrap();
        }
        assert_eq!(deferred.defer(waiting("fast", "host", 99), 100), Err(99), "a fifth push of one id waits no more");
        deferred.defer(waiting("slow", "host", 7), 100).unwrap();
        let first: Vec<_> = items(deferred.take_one_each());
        assert_eq!(first, [("fast".to_owned(), 0), ("slow".to_owned(), 7)], "the oldest of each id");
        assert_eq!(deferred.len(), MAX_DEFERRED_PER_ACTOR - 1);
        assert_eq!(items(deferred.take_one_each()), [("fast".to_owned(), 1)]);
        assert_eq!(deferred.take_all().len(), 2);
        assert!(deferred.is_empty());
        // A client's bound holds whatever ids it rotates.
        for n in 0..3 {
            deferred.defer(waiting(&format!("id-{n}"), "flood", n), 2).map_err(|_| n).ok();
        }
        assert_eq!(deferred.len(), 2, "two of the flood's three wait");
    }

    #[test]
    fn the_quorum_wait_follows_the_push_rate() {
        let mut clock = BatchClock::default();
        let start = Instant::now();
        for n in 0..200 {
            clock.arrived(start + Duration::from_millis(20 * n));
        }
        let wait = clock.deadline(start, 10) - start;
        assert!((wait.as_secs_f64() - 0.4).abs() < 0.02, "2 × 10 pushes × 20 ms: {wait:?}");
        assert_eq!(clock.deadline(start, 1_000_000) - start, MAX_WAIT);
        let mut fast = BatchClock::default();
        for n in 0..200 {
            fast.arrived(start + Duration::from_micros(10 * n));
        }
        assert_eq!(fast.deadline(start, 1) - start, MIN_WAIT);
    }

    #[test]
    fn a_batch_held_to_its_deadline_does_not_lengthen_the_next_deadline() {
        let (mut clock, start) = (BatchClock::default(), Instant::now());
        for n in 0..200 {
            clock.arrived(start + Duration::from_millis(20 * n));
        }
        let before = clock.deadline(start, 10) - start;
        // Every actor's push waits in a batch that reaches its deadline 2 s later; then pushes resume at their pace.
        let last = start + Duration::from_millis(20 * 199);
        let applied = last + Duration::from_secs(2);
        clock.held(applied);
        for n in 1..=5 {
            clock.arrived(applied + Duration::from_millis(20 * n));
        }
        let after = clock.deadline(start, 10) - start;
        assert!((after.as_secs_f64() - before.as_secs_f64()).abs() < 0.005, "{before:?} then {after:?}");
    }

    proptest! {
        /// The mean of equally weighted gradients is their arithmetic mean, whatever the order they join in.
        #[test]
        fn the_mean_of_full_weight_gradients_is_their_mean(grads in prop::collection::vec(prop::collection::vec(-100.0f32..100.0, 3), 1..20)) {
            let mut batch = Batch::new(false);
            for (n, g) in grads.iter().enumerate() {
                batch.add(member(&n.to_string(), 0, 1.0), g);
            }
            let Taken { mean, members, .. } = batch.take();
            prop_assert_eq!(members.len(), grads.len());
            for (i, &m) in mean.iter().enumerate() {
                let expected = grads.iter().map(|g| f64::from(g[i])).sum::<f64>() / grads.len() as f64;
                prop_assert!((f64::from(m) - expected).abs() < 1e-3, "{} vs {}", m, expected);
            }
        }

        /// A down-weighted gradient never moves the update more than a fresh one would, and the weight falls with
        /// staleness.
        #[test]
        fn weights_fall_with_staleness(tolerance in 0u64..32, a in 0u64..10_000, b in 0u64..10_000) {
            let rule = AggregationRule { staleness_tolerance: tolerance, ..AggregationRule::default() };
            let (young, old) = (a.min(b), a.max(b));
            prop_assert!(rule.weight(old) <= rule.weight(young));
            prop_assert!(rule.weight(old) > 0.0 && rule.weight(young) <= 1.0);
        }

        /// Each actor has at most one push in any batch its deferred pushes fill.
        #[test]
        fn a_batch_from_deferred_pushes_has_one_push_an_actor(ids in prop::collection::vec(0u8..5, 0..40)) {
            let mut deferred = Deferred::default();
            for (n, id) in ids.iter().enumerate() {
                let _ = deferred.defer(waiting(&id.to_string(), "host", n), usize::MAX);
            }
            let mut last_out: std::collections::HashMap<String, usize> = Default::default();
            while !deferred.is_empty() {
                let taken = items(deferred.take_one_each());
                let distinct: std::collections::HashSet<_> = taken.iter().map(|(id, _)| id.clone()).collect();
                prop_assert_eq!(distinct.len(), taken.len());
                // Each id's pushes come out in the order they went in, from one batch to the next.
                for (id, n) in &taken {
                    if let Some(before) = last_out.insert(id.clone(), *n) {
                        prop_assert!(before < *n, "{}: push {} came out after {}", id, n, before);
                    }
                }
                // And a batch holds them in order of arrival.
                prop_assert!(taken.windows(2).all(|w| w[0].1 < w[1].1));
            }
        }
    }
}

//! The actors that push: what the batch size and the clients' shares follow.
//!
//! Weight streams and actor ids cost a client nothing, so neither may size a batch or weigh a client: an idle
//! presence stream, an observer's full stream or a stalled actor would make every batch wait for pushes that never
//! come. What a client cannot fake cheaply is the pushes it really sends, from its own address (or certificate).
//! So an actor, a (client, actor id) pair, counts as *pushing* while its pushes keep arriving:
//!
//! - it has pushed at least twice (an id used once, as a client rotating ids uses each, never counts), and
//! - its last push arrived within [`PERIODS`] of its own mean period between pushes, and never longer ago than
//!   [`MAX_QUIET`] (nor sooner than [`MIN_QUIET`], so that one slow rollout does not drop it).
//!
//! And a client that has shown one id, once, within [`MIN_QUIET`], counts that id as pushing from its first push (a
//! client that shows a second id, as one rotating ids does, gets nothing of the kind). Without it, N machines
//! starting together counted none of their first round, so the first updates were batches of one while the rest
//! of the round, computed from the first weights, waited in line: at 256 emulated machines about 30 updates of
//! single gradients with the optimizer's statistics still empty, and the value head diverged (BENCHMARKS.md,
//! "Past 32 machines"). Counted from its first push, the first round's batches grow as it arrives.
//!
//! A frozen actor (a paused VM, a stopped process) stops counting a few of its periods after its last push; a
//! client counts as many actors as it keeps pushing, each at an actor's pace, so a client's count is bounded by
//! the pushes it sends (and those by its per-client push limit). The table is bounded: at most
//! [`MAX_IDS_PER_CLIENT`] ids a client (ids not pushing make room first) and [`MAX_CLIENTS`] clients (those
//! silent longest make room), so a flood of new ids costs only its own client's entries.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// An actor stops counting after this many of its mean periods without a push.
pub const PERIODS: f64 = 4.0;

/// The shortest quiet time after which an actor stops counting.
pub const MIN_QUIET: Duration = Duration::from_secs(1);

/// The longest: an actor silent this long stops counting whatever its period.
pub const MAX_QUIET: Duration = Duration::from_secs(10);

/// Actor ids tracked per client.
pub const MAX_IDS_PER_CLIENT: usize = 1024;

/// Clients tracked.
pub const MAX_CLIENTS: usize = 4096;

/// One actor id's pushes: when the last arrived, how many, and the running mean of the seconds between them.
#[derive(Debug, Clone, Copy)]
struct Seen {
    last: Instant,
    pushes: u32,
    period_s: f64,
}

impl Seen {
    /// Whether the actor counts as pushing at `now`.
    fn pushing(&self, now: Instant) -> bool {
        if self.pushes < 2 {
            return false;
        }
        let quiet = Duration::from_secs_f64((PERIODS * self.period_s).min(MAX_QUIET.as_secs_f64()));
        now.saturating_duration_since(self.last) <= quiet.clamp(MIN_QUIET, MAX_QUIET)
    }
}

/// The actor ids of one client.
#[derive(Debug, Default)]
struct Client {
    ids: HashMap<String, Seen>,
    last: Option<Instant>,
}

/// The actors that pushed recently, by client.
#[derive(Debug, Default)]
pub struct Pushers {
    clients: HashMap<String, Client>,
    /// When entries silent past [`MAX_QUIET`] were last removed.
    pruned: Option<Instant>,
}

impl Pushers {
    /// Notes a push of `actor` from `client` arriving at `now`.
    pub fn arrived(&mut self, client: &str, actor: &str, now: Instant) {
        if self.pruned.is_none_or(|at| now.saturating_duration_since(at) >= MAX_QUIET) {
            self.prune(now);
        }
        if !self.clients.contains_key(client) && self.clients.len() >= MAX_CLIENTS {
            // The client silent longest makes room.
            if let Some(oldest) = self.clients.iter().min_by_key(|(_, c)| c.last).map(|(name, _)| name.clone()) {
                self.clients.remove(&oldest);
            }
        }
        let entry = self.clients.entry(client.to_owned()).or_default();
        entry.last = Some(now);
        if let Some(seen) = entry.ids.get_mut(actor) {
            let gap = now.saturating_duration_since(seen.last).as_secs_f64();
            // The first gap is the period; later ones move it a quarter of the way.
            seen.period_s = if seen.pushes < 2 { gap } else { seen.period_s + 0.25 * (gap - seen.period_s) };
            seen.pushes = seen.pushes.saturating_add(1);
            seen.last = now;
            return;
        }
        if entry.ids.len() >= MAX_IDS_PER_CLIENT {
            entry.ids.retain(|_, seen| seen.pushing(now));
            if entry.ids.len() >= MAX_IDS_PER_CLIENT {
                return;
            }
        }
        entry.ids.insert(actor.to_owned(), Seen { last: now, pushes: 1, period_s: 0.0 });
    }

    /// Actors pushing at `now`, all clients.
    pub fn count(&self, now: Instant) -> usize {
        self.clients.values().map(|client| pushing(client, now)).sum()
    }

    /// Actors of `client` pushing at `now`.
    pub fn of_client(&self, client: &str, now: Instant) -> usize {
        self.clients.get(client).map_or(0, |c| pushing(c, now))
    }

    /// Every client with actors pushing at `now`, and how many.
    pub fn by_client(&self, now: Instant) -> Vec<(String, usize)> {
        self.clients.iter().map(|(name, client)| (name.clone(), pushing(client, now))).filter(|&(_, n)| n > 0).collect()
    }

    /// Forgets ids and clients silent past [`MAX_QUIET`].
    fn prune(&mut self, now: Instant) {
        let recent = |at: Instant| now.saturating_duration_since(at) < MAX_QUIET;
        self.clients.retain(|_, client| {
            client.ids.retain(|_, seen| recent(seen.last));
            !client.ids.is_empty()
        });
        self.pruned = Some(now);
    }
}

/// Actors of `client` pushing at `now`: its ids that count, or its only id, pushed once within [`MIN_QUIET`].
fn pushing(client: &Client, now: Instant) -> usize {
    let mut ids = client.ids.values();
    if let (Some(only), None) = (ids.next(), ids.next())
        && only.pushes == 1
    {
        return usize::from(now.saturating_duration_since(only.last) <= MIN_QUIET);
    }
    client.ids.values().filter(|seen| seen.pushing(now)).count()
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn at(start: Instant, ms: u64) -> Instant {
        start + Duration::from_millis(ms)
    }

    #[test]
    fn an_actor_counts_from_its_second_push_until_it_falls_silent() {
        let (mut pushers, start) = (Pushers::default(), Instant::now());
        pushers.arrived("host a", "a", start);
        assert_eq!(pushers.count(start), 1, "a client's only id counts from its first push");
        assert_eq!(pushers.count(start + MIN_QUIET + Duration::from_millis(1)), 0, "and not once it is quiet");
        let mut two = Pushers::default();
        two.arrived("host z", "y", start);
        two.arrived("host z", "z", start);
        assert_eq!(two.count(start), 0, "a client showing two ids, once each, is no actor yet");
        for n in 1..20 {
            pushers.arrived("host a", "a", at(start, 100 * n));
        }
        let last = at(start, 1900);
        assert_eq!((pushers.count(last), pushers.of_client("host a", last)), (1, 1));
        // Period 100 ms: silent for 4 periods is still within the 1 s floor; past it, gone.
        assert_eq!(pushers.count(last + Duration::from_millis(999)), 1);
        assert_eq!(pushers.count(last + Duration::from_millis(1001)), 0, "a frozen actor stops counting");
        // A slow actor (a push every 2 s) is given 4 periods.
        let mut slow = Pushers::default();
        for n in 0..5 {
            slow.arrived("host b", "b", at(start, 2000 * n));
        }
        assert_eq!(slow.count(at(start, 8000 + 7900)), 1);
        assert_eq!(slow.count(at(start, 8000 + 8100)), 0);
        // Never longer than MAX_QUIET.
        let mut glacial = Pushers::default();
        for n in 0..3 {
            glacial.arrived("host c", "c", at(start, 60_000 * n));
        }
        assert_eq!(glacial.count(at(start, 120_000) + MAX_QUIET + Duration::from_millis(1)), 0);
    }

    #[test]
    fn rotating_ids_count_as_no_actor_and_cost_only_their_clients_entries() {
        let (mut pushers, start) = (Pushers::default(), Instant::now());
        for n in 0..4 {
            pushers.arrived("host real", "real", at(start, 50 * n));
        }
        for n in 0..(3 * MAX_IDS_PER_CLIENT as u64) {
            pushers.arrived("host flood", &format!("flood-{n}"), at(start, 200 + n / 20));
        }
        let now = at(start, 400);
        assert_eq!(pushers.count(now), 1, "only the actor that keeps pushing");
        assert_eq!(pushers.of_client("host flood", now), 0);
        assert!(pushers.clients["host flood"].ids.len() <= MAX_IDS_PER_CLIENT);
        assert_eq!(pushers.by_client(now), [("host real".to_owned(), 1)]);
        // A new honest actor of another client counts from its first push.
        pushers.arrived("host new", "n", at(start, 410));
        assert_eq!(pushers.count(at(start, 415)), 2);
        pushers.arrived("host new", "n", at(start, 420));
        assert_eq!(pushers.count(at(start, 430)), 2);
    }

    #[test]
    fn the_client_table_is_bounded_and_the_silent_make_room() {
        let (mut pushers, start) = (Pushers::default(), Instant::now());
        for n in 0..(MAX_CLIENTS as u64 + 10) {
            pushers.arrived(&format!("host {n}"), "a", at(start, n / 100));
        }
        assert_eq!(pushers.clients.len(), MAX_CLIENTS);
        assert!(pushers.clients.contains_key(&format!("host {}", MAX_CLIENTS + 9)), "the newest is kept");
        // Past MAX_QUIET, the next push prunes the silent ones.
        pushers.arrived("host late", "a", start + MAX_QUIET + Duration::from_secs(1));
        assert_eq!(pushers.clients.len(), 1);
    }

    proptest! {
        /// However ids and clients arrive, the count is the sum over clients and never more than the ids that
        /// pushed twice and one for each client besides.
        #[test]
        fn the_count_is_the_sum_of_the_clients(pushes in proptest::collection::vec((0u8..3, 0u8..6, 0u64..300), 0..200)) {
            let (mut pushers, start) = (Pushers::default(), Instant::now());
            let mut elapsed = 0;
            let mut times: HashMap<(u8, u8), u32> = HashMap::new();
            for (client, id, gap) in pushes {
                elapsed += gap;
                pushers.arrived(&client.to_string(), &id.to_string(), at(start, elapsed));
                *times.entry((client, id)).or_default() += 1;
            }
            let now = at(start, elapsed);
            let by_client: usize = pushers.by_client(now).iter().map(|(_, n)| n).sum();
            prop_assert_eq!(pushers.count(now), by_client);
            let twice = times.values().filter(|&&n| n >= 2).count();
            let clients: std::collections::HashSet<u8> = times.keys().map(|&(client, _)| client).collect();
            // (An id silent past MAX_QUIET is forgotten, so a client's table may come to hold a single id.)
            prop_assert!(pushers.count(now) <= twice + clients.len());
            for client in &clients {
                let ids = times.iter().filter(|((c, _), n)| c == client && **n >= 2).count();
                prop_assert!(pushers.of_client(&client.to_string(), now) <= ids.max(1));
            }
        }
    }
}

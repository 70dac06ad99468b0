//! Each client's share of the gradients used, so that no client, whatever actor ids it rotates or streams it
//! holds, can make the others' gradients stale (by advancing the version with a flood of cheap pushes) or fill
//! updates with its own.
//!
//! A client (`service::client_identity`: the certificate under mutual TLS, else the IPv4 address or IPv6 /64)
//! is entitled to a share of the gradients used in proportion to its weight: its actors that push
//! (`pushers::Pushers`: ids whose pushes keep arriving, each at an actor's pace), or [`NOT_PUSHING_WEIGHT`] for a
//! client none of whose ids does (a tool, or a flood of ids used once each), over the weights of the active
//! clients (those that pushed within [`ACTIVE`]). Weight streams weigh nothing: they cost a client nothing. Every
//! push that is used may advance the version, so a client's share bounds how much faster it can make the version
//! move than the others alone would. A push of a client that has had more than its share of the last [`WINDOW`]
//! gradients used waits for a later update, at most [`MAX_SHARE_WAIT`]: so the version advances at the pace of
//! the clients within their share, a client alone (every actor of `learner train` is one client, 127.0.0.1) is
//! never held, and a flood beside real actors gets its share and no more.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Gradients used over which shares are counted.
pub const WINDOW: usize = 64;

/// The longest a client that stopped pushing still counts as active (competing for updates).
pub const ACTIVE: Duration = Duration::from_secs(10);

/// The shortest: a client counts as active for [`ACTIVE_GAPS`] of its own mean gaps between pushes after its
/// last, within [`MIN_ACTIVE`, `ACTIVE`], so that a client that stopped (a flood that ended) soon holds the others
/// no longer, while a slow host, pushing every few seconds, keeps its share between its pushes.
pub const MIN_ACTIVE: Duration = Duration::from_millis(250);

/// See [`MIN_ACTIVE`].
pub const ACTIVE_GAPS: f64 = 4.0;

/// The weight of a client none of whose actor ids counts as pushing, against 1 for each actor that does.
pub const NOT_PUSHING_WEIGHT: f64 = 0.125;

/// The longest a push over its client's share waits; after it, it is used as any other.
pub const MAX_SHARE_WAIT: Duration = Duration::from_secs(1);

/// The recent gradients used, by client, and when each client last pushed.
#[derive(Debug, Default)]
pub struct ClientShares {
    window: VecDeque<String>,
    counts: HashMap<String, usize>,
    /// Each client's last push and running mean gap between its pushes, in seconds.
    seen: HashMap<String, (Instant, f64)>,
    /// When `seen` was last pruned of clients no longer active.
    pruned: Option<Instant>,
}

impl ClientShares {
    /// Notes a push of `client` arriving at `now`.
    pub fn arrived(&mut self, client: &str, now: Instant) {
        match self.seen.get_mut(client) {
            Some((at, gap_s)) => {
                *gap_s += 0.25 * (now.saturating_duration_since(*at).as_secs_f64() - *gap_s);
                *at = now;
            }
            None => {
                // Until a gap is seen, a client is active for `ACTIVE`.
                self.seen.insert(client.to_owned(), (now, ACTIVE.as_secs_f64()));
            }
        }
        if self.pruned.is_none_or(|at| now.saturating_duration_since(at) >= ACTIVE) {
            self.seen.retain(|_, (at, _)| now.saturating_duration_since(*at) < ACTIVE);
            self.pruned = Some(now);
        }
    }

    /// Whether `client` is active at `now`: its last push within [`ACTIVE_GAPS`] of its mean gaps.
    fn active(&self, client: &str, now: Instant) -> bool {
        self.seen.get(client).is_some_and(|&(at, gap_s)| {
            let quiet = Duration::from_secs_f64((ACTIVE_GAPS * gap_s).min(ACTIVE.as_secs_f64()));
            now.saturating_duration_since(at) < quiet.clamp(MIN_ACTIVE, ACTIVE)
        })
    }

    /// Whether any client other than `client` is active at `now`: without one, no push is over its share (and the
    /// caller need not count the clients' actors).
    pub fn others_active(&self, client: &str, now: Instant) -> bool {
        self.seen.keys().any(|c| c != client && self.active(c, now))
    }

    /// Whether `client` has had more than its share of the recent gradients used, given the clients with actors
    /// pushing and how many (`pushing`, from `pushers::Pushers::by_client`); `false` while it is the only active
    /// client.
    pub fn over_share(&self, client: &str, pushing: &[(String, usize)], now: Instant) -> bool {
        let weight = |c: &str| {
            pushing.iter().find(|(name, n)| name == c && *n > 0).map_or(NOT_PUSHING_WEIGHT, |(_, n)| *n as f64)
        };
        let mut clients: Vec<&str> = self.seen.keys().map(String::as_str).filter(|c| self.active(c, now)).collect();
        clients.push(client);
        clients.sort_unstable();
        clients.dedup();
        if clients.len() < 2 {
            return false;
        }
        let total: f64 = clients.iter().map(|c| weight(c)).sum();
        let share = weight(client) / total;
        let used = self.counts.get(client).copied().unwrap_or(0) as f64;
        used >= share * self.window.len() as f64 + 1.0
    }

    /// Notes a gradient of `client` used (joined to a batch).
    pub fn used(&mut self, client: &str) {
        *self.counts.entry(client.to_owned()).or_default() += 1;
        self.window.push_back(client.to_owned());
        if self.window.len() > WINDOW
            && let Some(oldest) = self.window.pop_front()
            && let Some(count) = self.counts.get_mut(&oldest)
        {
            *count -= 1;
            if *count == 0 {
                self.counts.remove(&oldest);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    #[test]
    fn a_client_alone_is_never_over_its_share() {
        let mut shares = ClientShares::default();
        let now = Instant::now();
        for _ in 0..200 {
            shares.arrived("host a", now);
            assert!(!shares.over_share("host a", &[("host a".into(), 2)], now));
            shares.used("host a");
        }
    }

    /// Two clients that always have a push ready, `first`'s tried first each time: how many of each are used
    /// over 3,000 tries, given the actors pushing of each (`connected`).
    fn race(first: &str, second: &str, connected: &[(String, usize)]) -> (usize, usize) {
        let (mut shares, now) = (ClientShares::default(), Instant::now());
        let mut used = (0, 0);
        for _ in 0..3000 {
            shares.arrived(first, now);
            shares.arrived(second, now);
            if !shares.over_share(first, connected, now) {
                shares.used(first);
                used.0 += 1;
            }
            if !shares.over_share(second, connected, now) {
                shares.used(second);
                used.1 += 1;
            }
        }
        used
    }

    #[test]
    fn a_flood_beside_pushing_actors_gets_its_weight_and_no_more() {
        // Its share of a window, and one more.
        let most = |share: f64| (share * WINDOW as f64 + 1.0).ceil() / WINDOW as f64;
        let (flood, actors) = race("flood", "actors", &[("actors".to_owned(), 2)]);
        let flood_share = flood as f64 / (flood + actors) as f64;
        let weight = NOT_PUSHING_WEIGHT / (2.0 + NOT_PUSHING_WEIGHT);
        assert!(flood_share <= most(weight) && flood_share > weight * 0.8, "{flood_share} for {weight}");
        // A client of 2 pushing actors beside one of 1: a third.
        let (other, actors) = race("other", "actors", &[("actors".to_owned(), 2), ("other".to_owned(), 1)]);
        let share = other as f64 / (other + actors) as f64;
        assert!(share <= most(1.0 / 3.0) && share >= 1.0 / 3.0 - 1.0 / WINDOW as f64, "1 of 3: {share}");
    }

    #[test]
    fn a_flood_that_stopped_soon_holds_the_others_no_longer_and_a_slow_host_keeps_its_share() {
        let (mut shares, start) = (ClientShares::default(), Instant::now());
        // A flood pushes every 20 ms for a second beside an actor host, then stops.
        for n in 0..50 {
            shares.arrived("flood", start + Duration::from_millis(20 * n));
        }
        let stopped = start + Duration::from_millis(20 * 49);
        for _ in 0..WINDOW {
            shares.used("actors");
        }
        shares.arrived("actors", stopped);
        assert!(shares.over_share("actors", &[("actors".into(), 4)], stopped), "the flood still competes");
        let later = stopped + MIN_ACTIVE;
        shares.arrived("actors", later);
        assert!(!shares.over_share("actors", &[("actors".into(), 4)], later), "the flood stopped a while ago");
        // A host pushing every 2 s is active between its pushes.
        let mut slow = ClientShares::default();
        for n in 0..5 {
            slow.arrived("slow host", start + Duration::from_secs(2 * n));
        }
        assert!(slow.others_active("flood", start + Duration::from_secs(8 + 7)));
        assert!(!slow.others_active("flood", start + ACTIVE + Duration::from_secs(8)));
    }

    #[test]
    fn a_client_that_went_quiet_stops_counting_after_a_while() {
        let mut shares = ClientShares::default();
        let start = Instant::now();
        shares.arrived("gone", start);
        for _ in 0..WINDOW {
            shares.used("here");
        }
        shares.arrived("here", start + Duration::from_secs(1));
        assert!(shares.over_share("here", &[], start + Duration::from_secs(1)), "2 active clients, 1/2 each");
        assert!(!shares.over_share("here", &[], start + ACTIVE), "the other is no longer active");
    }

    proptest! {
        #[test]
        fn counts_follow_the_window(clients in proptest::collection::vec(0u8..4, 0..300)) {
            let mut shares = ClientShares::default();
            for client in &clients {
                shares.used(&client.to_string());
            }
            let tail = &clients[clients.len().saturating_sub(WINDOW)..];
            for client in 0u8..4 {
                let expected = tail.iter().filter(|c| **c == client).count();
                prop_assert_eq!(shares.counts.get(&client.to_string()).copied().unwrap_or(0), expected);
            }
        }
    }
}

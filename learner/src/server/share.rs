//! Each client's share of the gradients used, so that no client, whatever actor ids it rotates, can make the
//! others' gradients stale (by advancing the version with a flood of cheap pushes) or fill updates with its own.
//!
//! A client (`service::client_identity`: the certificate under mutual TLS, else the IPv4 address or IPv6 /64)
//! is entitled to a share of the gradients used in proportion to its weight: its connected actors (the weight
//! streams it holds open, at most `rate::MAX_PRESENCE_STREAMS_PER_CLIENT`), or [`UNCONNECTED_WEIGHT`] for a
//! client that holds none (a tool, not a host of actors), over the weights of the active clients (those that
//! pushed within [`ACTIVE`]). Every push that is used may advance the version, so a client's share bounds how much
//! faster it can make the version move than the others alone would. A push of a client that has had more
//! than its share of the last [`WINDOW`] gradients used waits for a later update, at most [`MAX_SHARE_WAIT`]:
//! so the version advances at the pace of the clients within their share, a client alone (every actor of
//! `learner train` is one client, 127.0.0.1) is never held, and a flood beside real actors gets its share and no
//! more.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Gradients used over which shares are counted.
pub const WINDOW: usize = 64;

/// How long a client that stopped pushing (and holds no stream) still counts as active.
pub const ACTIVE: Duration = Duration::from_secs(10);

/// The weight of a client that holds no weight stream, against 1 for each connected actor.
pub const UNCONNECTED_WEIGHT: f64 = 0.125;

/// The longest a push over its client's share waits; after it, it is used as any other.
pub const MAX_SHARE_WAIT: Duration = Duration::from_secs(1);

/// The recent gradients used, by client, and when each client last pushed.
#[derive(Debug, Default)]
pub struct ClientShares {
    window: VecDeque<String>,
    counts: HashMap<String, usize>,
    seen: HashMap<String, Instant>,
    /// When `seen` was last pruned of clients no longer active.
    pruned: Option<Instant>,
}

impl ClientShares {
    /// Notes a push of `client` arriving at `now`.
    pub fn arrived(&mut self, client: &str, now: Instant) {
        match self.seen.get_mut(client) {
            Some(at) => *at = now,
            None => {
                self.seen.insert(client.to_owned(), now);
            }
        }
        if self.pruned.is_none_or(|at| now.saturating_duration_since(at) >= ACTIVE) {
            self.seen.retain(|_, at| now.saturating_duration_since(*at) < ACTIVE);
            self.pruned = Some(now);
        }
    }

    /// Whether any client other than `client` is active at `now`: without one, no push is over its share (and the
    /// caller need not look up the streams).
    pub fn others_active(&self, client: &str, now: Instant) -> bool {
        self.seen.iter().any(|(c, at)| c != client && now.saturating_duration_since(*at) < ACTIVE)
    }

    /// Whether `client` has had more than its share of the recent gradients used, given the clients holding
    /// streams and how many (`connected`); `false` while it is the only active client.
    pub fn over_share(&self, client: &str, connected: &[(String, usize)], now: Instant) -> bool {
        let weight = |c: &str| {
            connected.iter().find(|(name, n)| name == c && *n > 0).map_or(UNCONNECTED_WEIGHT, |(_, n)| *n as f64)
        };
        let active = |c: &str| self.seen.get(c).is_some_and(|at| now.saturating_duration_since(*at) < ACTIVE);
        let mut clients: Vec<&str> = self.seen.keys().map(String::as_str).filter(|c| active(c)).collect();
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
    /// over 3,000 tries, given the streams `connected` holds.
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
    fn a_flood_beside_connected_actors_gets_its_weight_and_no_more() {
        // Its share of a window, and one more.
        let most = |share: f64| (share * WINDOW as f64 + 1.0).ceil() / WINDOW as f64;
        let (flood, actors) = race("flood", "actors", &[("actors".to_owned(), 2)]);
        let flood_share = flood as f64 / (flood + actors) as f64;
        let weight = UNCONNECTED_WEIGHT / (2.0 + UNCONNECTED_WEIGHT);
        assert!(flood_share <= most(weight) && flood_share > weight * 0.8, "{flood_share} for {weight}");
        // A client of 2 connected actors beside one of 1: a third.
        let (other, actors) = race("other", "actors", &[("actors".to_owned(), 2), ("other".to_owned(), 1)]);
        let share = other as f64 / (other + actors) as f64;
        assert!(share <= most(1.0 / 3.0) && share >= 1.0 / 3.0 - 1.0 / WINDOW as f64, "1 of 3: {share}");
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

//! At-most-once apply: the outcomes of recent pushes by their identity (session, sequence), kept by the apply
//! thread, so that a push sent again after a broken connection (the learner applied it, the reply was lost) is
//! answered with its first outcome instead of being applied twice.
//!
//! Memory and work are bounded: the newest [`OUTCOMES_PER_SESSION`] outcomes of each session (an actor has at
//! most a few pushes unanswered, and resends them in order), at most [`MAX_SESSIONS`] sessions, and at most
//! [`MAX_SESSIONS_PER_CLIENT`] of them from one client, whose own least recently used go first: a client rotating
//! session ids pushes out its own. When the whole table is full, the client holding the most sessions loses its
//! least recently used, so no client can push out the sessions of one that holds fewer. Sessions are keyed by the
//! client that made them (a relay, for its members) and the session id, so that no client can answer for, evict
//! or settle in advance another's pushes; a push sent again over another path is looked for under the other
//! clients its session registered through (`registrations`), never under any client's word. Finding the session to forget takes
//! constant work on average (a queue in order of use per client, compacted now and then); only a full table
//! looks over its clients for the largest.

use std::collections::{HashMap, VecDeque};

/// Outcomes remembered per session.
pub const OUTCOMES_PER_SESSION: usize = 32;

/// Sessions remembered.
pub const MAX_SESSIONS: usize = 4096;

/// Sessions remembered of one client (see `Accepted::client`): a quarter of the table.
pub const MAX_SESSIONS_PER_CLIENT: usize = MAX_SESSIONS / 4;

/// The longest session id taken, in bytes.
pub const MAX_SESSION_BYTES: usize = 64;

/// A push's identity.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PushId {
    /// Who sent it (`Accepted::client`): sessions of one client are apart from another's. Empty when unknown.
    pub client: String,
    /// Made once per actor process.
    pub session: Vec<u8>,
    /// Grows with every gradient the process computes.
    pub sequence: u64,
}

impl PushId {
    /// The same push as `client` would have recorded it: where a push sent again over another path (another
    /// relay, or straight to the learner) is looked for.
    pub fn on(&self, client: &str) -> Self {
        Self { client: client.to_owned(), ..self.clone() }
    }
}

/// What became of a settled push.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Settled {
    /// Applied (or dropped as stale).
    pub applied: bool,
    /// The learner's version right after it.
    pub version: u64,
}

#[derive(Debug, Default)]
struct Session {
    /// (sequence, outcome), oldest first.
    outcomes: VecDeque<(u64, Settled)>,
    /// When it was last used, on the table's own clock.
    used: u64,
}

/// A client's session id and the client.
type Key = (String, Vec<u8>);

/// Sessions in order of use, oldest first, each with the time of that use; an entry whose session was used
/// again since (or forgotten) is passed over.
#[derive(Debug, Default)]
struct UseOrder {
    entries: VecDeque<(Key, u64)>,
}

impl UseOrder {
    fn used(&mut self, key: Key, at: u64) {
        self.entries.push_back((key, at));
    }

    /// The least recently used session still remembered, taken out of the order.
    fn oldest(&mut self, sessions: &HashMap<Key, Session>) -> Option<Key> {
        while let Some((key, at)) = self.entries.pop_front() {
            if sessions.get(&key).is_some_and(|s| s.used == at) {
                return Some(key);
            }
        }
        None
    }

    /// When the least recently used session still remembered was used, the entries passed over dropped.
    fn oldest_use(&mut self, sessions: &HashMap<Key, Session>) -> Option<u64> {
        while let Some((key, at)) = self.entries.front() {
            if sessions.get(key).is_some_and(|s| s.used == *at) {
                return Some(*at);
            }
            self.entries.pop_front();
        }
        None
    }

    /// Drops the entries passed over, once they outnumber the live ones: constant work per use on average.
    fn compact(&mut self, sessions: &HashMap<Key, Session>, live: usize) {
        if self.entries.len() > 2 * live + 64 {
            self.entries.retain(|(key, at)| sessions.get(key).is_some_and(|s| s.used == *at));
        }
    }
}

/// The outcomes of recent pushes, by client and identity.
#[derive(Debug, Default)]
pub struct SettledPushes {
    sessions: HashMap<Key, Session>,
    /// Each client's sessions in order of use, and how many it has.
    clients: HashMap<String, (UseOrder, usize)>,
    clock: u64,
}

impl SettledPushes {
    /// The first outcome of push `id`, if it was settled and is still remembered.
    pub fn find(&self, id: &PushId) -> Option<Settled> {
        let session = self.sessions.get(&(id.client.clone(), id.session.clone()))?;
        session.outcomes.iter().find(|(sequence, _)| *sequence == id.sequence).map(|(_, settled)| *settled)
    }

    /// Remembers the outcome of push `id`.
    pub fn record(&mut self, id: PushId, settled: Settled) {
        self.clock += 1;
        let key = (id.client, id.session);
        if !self.sessions.contains_key(&key) {
            let own = self.clients.get(&key.0).map_or(0, |(_, count)| *count);
            let from = if own >= MAX_SESSIONS_PER_CLIENT {
                Some(key.0.clone())
            } else if self.sessions.len() >= MAX_SESSIONS {
                // The client holding the most sessions gives one up (the newcomer itself when it holds as many);
                // among clients holding as many, the one whose oldest session was used longest ago.
                let most = self.clients.values().map(|(_, n)| *n).max().unwrap_or(0);
                if most > own {
                    let sessions = &self.sessions;
                    self.clients
                        .iter_mut()
                        .filter(|(_, (_, n))| *n == most)
                        .filter_map(|(client, (order, _))| Some((order.oldest_use(sessions)?, client.clone())))
                        .min()
                        .map(|(_, client)| client)
                } else {
                    Some(key.0.clone())
                }
            } else {
                None
            };
            let sessions = &self.sessions;
            let forget =
                from.and_then(|client| self.clients.get_mut(&client)).and_then(|(order, _)| order.oldest(sessions));
            if let Some(forgotten) = forget {
                self.forget(&forgotten);
            }
            self.clients.entry(key.0.clone()).or_default().1 += 1;
        }
        let session = self.sessions.entry(key.clone()).or_default();
        session.used = self.clock;
        session.outcomes.push_back((id.sequence, settled));
        if session.outcomes.len() > OUTCOMES_PER_SESSION {
            session.outcomes.pop_front();
        }
        let (order, count) = self.clients.get_mut(&key.0).expect("the client was counted");
        order.used(key, self.clock);
        order.compact(&self.sessions, *count);
    }

    fn forget(&mut self, key: &Key) {
        self.sessions.remove(key);
        if let Some((_, count)) = self.clients.get_mut(&key.0) {
            *count -= 1;
            if *count == 0 {
                self.clients.remove(&key.0);
            }
        }
    }

    /// Sessions remembered now.
    pub fn sessions(&self) -> usize {
        self.sessions.len()
    }

    /// Sessions remembered now of `client`.
    pub fn sessions_of(&self, client: &str) -> usize {
        self.clients.get(client).map_or(0, |(_, count)| *count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(session: u8, sequence: u64) -> PushId {
        from("c", vec![session; 16], sequence)
    }

    fn from(client: &str, session: Vec<u8>, sequence: u64) -> PushId {
        PushId { client: client.into(), session, sequence }
    }

    #[test]
    fn a_settled_push_is_found_with_its_first_outcome_and_others_are_not() {
        let mut table = SettledPushes::default();
        table.record(id(1, 7), Settled { applied: true, version: 40 });
        table.record(id(1, 8), Settled { applied: false, version: 41 });
        assert_eq!(table.find(&id(1, 7)), Some(Settled { applied: true, version: 40 }));
        assert_eq!(table.find(&id(1, 8)), Some(Settled { applied: false, version: 41 }));
        assert_eq!(table.find(&id(1, 9)), None);
        assert_eq!(table.find(&id(2, 7)), None, "another session");
    }

    #[test]
    fn memory_is_bounded_per_session_and_in_sessions() {
        let mut table = SettledPushes::default();
        for sequence in 0..100 {
            table.record(id(1, sequence), Settled { applied: true, version: sequence });
        }
        assert_eq!(table.find(&id(1, 99 - OUTCOMES_PER_SESSION as u64)), None, "older than the window");
        assert!(table.find(&id(1, 100 - OUTCOMES_PER_SESSION as u64)).is_some());
        for n in 0..MAX_SESSIONS as u64 + 10 {
            // Each from a client of its own: the table's bound, not a client's.
            table.record(
                from(&format!("client {n}"), n.to_le_bytes().to_vec(), 0),
                Settled { applied: true, version: n },
            );
            if n == 20 {
                // Session 1 pushes again: it is not the least recently used any more when the table fills.
                table.record(id(1, 100), Settled { applied: true, version: 100 });
            }
        }
        assert_eq!(table.sessions(), MAX_SESSIONS);
        assert!(table.find(&id(1, 100)).is_some(), "recently used sessions stay");
        assert_eq!(table.find(&from("client 0", 0u64.to_le_bytes().to_vec(), 0)), None, "the oldest went");
        assert!(table.find(&from("client 20", 20u64.to_le_bytes().to_vec(), 0)).is_some());
    }

    #[test]
    fn a_client_rotating_sessions_pushes_out_only_its_own_and_answers_for_no_one_else() {
        let mut table = SettledPushes::default();
        table.record(from("honest", vec![1; 16], 5), Settled { applied: true, version: 9 });
        for n in 0..(MAX_SESSIONS as u64 * 3) {
            table.record(from("flood", n.to_le_bytes().to_vec(), 0), Settled { applied: true, version: n });
        }
        assert_eq!(table.sessions_of("flood"), MAX_SESSIONS_PER_CLIENT);
        assert_eq!(table.find(&from("honest", vec![1; 16], 5)), Some(Settled { applied: true, version: 9 }), "kept");
        assert_eq!(table.find(&from("flood", vec![1; 16], 5)), None, "another client's session is not its own");
        // The flood's newest sessions are the ones kept.
        assert!(table.find(&from("flood", (MAX_SESSIONS as u64 * 3 - 1).to_le_bytes().to_vec(), 0)).is_some());
    }

    #[test]
    fn several_flooding_clients_fill_the_table_without_pushing_out_a_client_holding_fewer() {
        let mut table = SettledPushes::default();
        for session in 0..3u8 {
            table.record(from("honest", vec![session; 16], 1), Settled { applied: true, version: 1 });
        }
        let floods = 5;
        for n in 0..(MAX_SESSIONS_PER_CLIENT as u64 * 2) {
            for flood in 0..floods {
                let client = format!("flood {flood}");
                table.record(from(&client, n.to_le_bytes().to_vec(), 0), Settled { applied: true, version: n });
            }
        }
        assert_eq!(table.sessions(), MAX_SESSIONS, "the table is full");
        for session in 0..3u8 {
            assert!(table.find(&from("honest", vec![session; 16], 1)).is_some(), "the honest client's oldest stay");
        }
        let held: Vec<usize> = (0..floods).map(|flood| table.sessions_of(&format!("flood {flood}"))).collect();
        let (least, most) = (held.iter().min().copied(), held.iter().max().copied());
        assert!(most.unwrap_or(0) - least.unwrap_or(0) <= 1, "the floods share what is left evenly: {held:?}");
        assert_eq!(held.iter().sum::<usize>(), MAX_SESSIONS - 3);
    }
}

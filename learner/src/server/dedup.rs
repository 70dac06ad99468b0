//! At-most-once apply: the outcomes of recent pushes by their identity (session, sequence), kept by the apply
//! thread, so that a push sent again after a broken connection (the learner applied it, the reply was lost) is
//! answered with its first outcome instead of being applied twice.
//!
//! Memory is bounded: the newest [`OUTCOMES_PER_SESSION`] outcomes of each session (an actor has at most a few
//! pushes unanswered, and resends them in order), and at most [`MAX_SESSIONS`] sessions, the least recently used
//! forgotten first.

use std::collections::{HashMap, VecDeque};

/// Outcomes remembered per session.
pub const OUTCOMES_PER_SESSION: usize = 32;

/// Sessions remembered.
pub const MAX_SESSIONS: usize = 4096;

/// The longest session id taken, in bytes.
pub const MAX_SESSION_BYTES: usize = 64;

/// A push's identity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PushId {
    /// Made once per actor process.
    pub session: Vec<u8>,
    /// Grows with every gradient the process computes.
    pub sequence: u64,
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

/// The outcomes of recent pushes, by identity.
#[derive(Debug, Default)]
pub struct SettledPushes {
    sessions: HashMap<Vec<u8>, Session>,
    clock: u64,
}

impl SettledPushes {
    /// The first outcome of push `id`, if it was settled and is still remembered.
    pub fn find(&mut self, id: &PushId) -> Option<Settled> {
        self.clock += 1;
        let session = self.sessions.get_mut(&id.session)?;
        session.used = self.clock;
        session.outcomes.iter().find(|(sequence, _)| *sequence == id.sequence).map(|(_, settled)| *settled)
    }

    /// Remembers the outcome of push `id`.
    pub fn record(&mut self, id: PushId, settled: Settled) {
        self.clock += 1;
        if !self.sessions.contains_key(&id.session) && self.sessions.len() >= MAX_SESSIONS {
            let oldest = self.sessions.iter().min_by_key(|(_, s)| s.used).map(|(key, _)| key.clone());
            if let Some(oldest) = oldest {
                self.sessions.remove(&oldest);
            }
        }
        let session = self.sessions.entry(id.session).or_default();
        session.used = self.clock;
        session.outcomes.push_back((id.sequence, settled));
        if session.outcomes.len() > OUTCOMES_PER_SESSION {
            session.outcomes.pop_front();
        }
    }

    /// Sessions remembered now.
    pub fn sessions(&self) -> usize {
        self.sessions.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(session: u8, sequence: u64) -> PushId {
        PushId { session: vec![session; 16], sequence }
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
            let session = PushId { session: n.to_le_bytes().to_vec(), sequence: 0 };
            table.record(session, Settled { applied: true, version: n });
            if n == 20 {
                // Session 1 used again: it is not the least recently used any more when the table fills.
                assert!(table.find(&id(1, 99)).is_some());
            }
        }
        assert_eq!(table.sessions(), MAX_SESSIONS);
        assert!(table.find(&id(1, 99)).is_some(), "recently used sessions stay");
        assert_eq!(table.find(&PushId { session: 0u64.to_le_bytes().to_vec(), sequence: 0 }), None, "the oldest went");
    }
}

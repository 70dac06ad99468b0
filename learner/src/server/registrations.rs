//! Who registered through whom: for each client (a relay, or a client that pushes its own gradients), the actors
//! that registered through it with their push session, so that a relay's sum may hold only members registered
//! through that relay, and the paths of each session (the clients it registered through), where a push sent
//! again over another path is looked for.
//!
//! Memory is bounded and no client can push out another's: each client holds at most
//! [`MAX_ACTORS_PER_CLIENT`] actors (its own least recently seen go first), relays and other clients are apart
//! ([`MAX_RELAYS`], [`MAX_CLIENTS`]; a full pool forgets its least recently seen client), an actor not seen for
//! [`REGISTRATION_TTL`] is forgotten, and a session keeps its newest [`MAX_PATHS`] paths.
//!
//! Architecture invariant: a relay's word is bounded by this table, never by the sum's own fields: a member is
//! taken only when its actor id and session registered through the client that sends it.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Actors one client may have registered at once: a relay's actors, or the actor processes behind one address.
pub const MAX_ACTORS_PER_CLIENT: usize = 1024;

/// Relay clients remembered at once.
pub const MAX_RELAYS: usize = 256;

/// Other clients remembered at once.
pub const MAX_CLIENTS: usize = 4096;

/// How long an actor is remembered after its registration or its last member taken.
pub const REGISTRATION_TTL: Duration = Duration::from_secs(600);

/// Clients remembered per session: the paths an actor took most recently (a relay, a second relay, the learner).
pub const MAX_PATHS: usize = 4;

/// Why a relay's member is not taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NotRegistered {
    /// No registration of that actor id through the relay (or it expired).
    #[error("actor {0:?} has not registered through this relay (or its registration expired): register again")]
    Actor(String),
    /// The actor registered with another session: another process of that id, or a session made up.
    #[error("actor {0:?} registered through this relay with another push session: register again")]
    Session(String),
}

#[derive(Debug)]
struct Registered {
    session: Vec<u8>,
    seen: Instant,
}

#[derive(Debug)]
struct Client {
    actors: HashMap<String, Registered>,
    seen: Instant,
    relay: bool,
}

/// The registrations of every client, by the identity the client cannot choose (`service::client_identity`).
#[derive(Debug, Default)]
pub struct Registrations {
    clients: HashMap<String, Client>,
    /// Each session's clients, oldest first.
    paths: HashMap<Vec<u8>, VecDeque<String>>,
}

impl Registrations {
    /// Records that `actor` with push session `session` registered through `client` (a relay when `relay`) at
    /// `now`. A new registration of the actor id replaces its earlier session.
    pub fn register(&mut self, client: &str, relay: bool, actor: &str, session: &[u8], now: Instant) {
        if !self.clients.contains_key(client) {
            self.make_room(relay, now);
        }
        let entry = self.clients.entry(client.to_owned()).or_insert_with(|| Client {
            actors: HashMap::new(),
            seen: now,
            relay,
        });
        entry.seen = now;
        entry.relay |= relay;
        let replaced = match entry.actors.get(actor) {
            Some(old) if old.session == session => None,
            Some(old) => Some(old.session.clone()),
            None if entry.actors.len() >= MAX_ACTORS_PER_CLIENT => {
                let oldest = entry.actors.iter().min_by_key(|(_, r)| r.seen).map(|(id, _)| id.clone());
                oldest.and_then(|id| entry.actors.remove(&id)).map(|r| r.session)
            }
            None => None,
        };
        entry.actors.insert(actor.to_owned(), Registered { session: session.to_vec(), seen: now });
        if let Some(old) = replaced {
            self.unlink(&old, client);
        }
        if !session.is_empty() {
            let paths = self.paths.entry(session.to_vec()).or_default();
            paths.retain(|path| path != client);
            paths.push_back(client.to_owned());
            while paths.len() > MAX_PATHS {
                paths.pop_front();
            }
        }
    }

    /// Checks that `actor` with `session` registered through `relay` (and has not expired at `now`), and notes
    /// it seen.
    pub fn member(&mut self, relay: &str, actor: &str, session: &[u8], now: Instant) -> Result<(), NotRegistered> {
        let client = self.clients.get_mut(relay).ok_or_else(|| NotRegistered::Actor(actor.to_owned()))?;
        let registered = client
            .actors
            .get_mut(actor)
            .filter(|r| now.saturating_duration_since(r.seen) < REGISTRATION_TTL)
            .ok_or_else(|| NotRegistered::Actor(actor.to_owned()))?;
        if registered.session != session {
            return Err(NotRegistered::Session(actor.to_owned()));
        }
        registered.seen = now;
        client.seen = now;
        Ok(())
    }

    /// The clients other than `client` that `session` registered through: where a push of it sent again over
    /// another path is looked for.
    pub fn other_paths(&self, session: &[u8], client: &str) -> Vec<String> {
        self.paths
            .get(session)
            .map_or_else(Vec::new, |paths| paths.iter().filter(|path| path.as_str() != client).cloned().collect())
    }

    /// Actors registered through `client` now (expired ones included until they are pushed out).
    pub fn actors_of(&self, client: &str) -> usize {
        self.clients.get(client).map_or(0, |c| c.actors.len())
    }

    /// Clients remembered now.
    pub fn clients(&self) -> usize {
        self.clients.len()
    }

    /// Before a new client of the kind `relay` is added: forgets the expired clients of that pool, then, when it
    /// is still full, its least recently seen.
    fn make_room(&mut self, relay: bool, now: Instant) {
        let bound = if relay { MAX_RELAYS } else { MAX_CLIENTS };
        let in_pool = |c: &Client| c.relay == relay;
        if self.clients.values().filter(|c| in_pool(c)).count() < bound {
            return;
        }
        let expired: Vec<String> = self
            .clients
            .iter()
            .filter(|(_, c)| in_pool(c) && now.saturating_duration_since(c.seen) >= REGISTRATION_TTL)
            .map(|(name, _)| name.clone())
            .collect();
        let forget = if expired.is_empty() {
            self.clients
                .iter()
                .filter(|(_, c)| in_pool(c))
                .min_by_key(|(_, c)| c.seen)
                .map(|(n, _)| n.clone())
                .into_iter()
                .collect()
        } else {
            expired
        };
        for name in forget {
            if let Some(client) = self.clients.remove(&name) {
                for registered in client.actors.into_values() {
                    self.unlink(&registered.session, &name);
                }
            }
        }
    }

    /// Takes `client` off the paths of `session`.
    fn unlink(&mut self, session: &[u8], client: &str) {
        if let Some(paths) = self.paths.get_mut(session) {
            paths.retain(|path| path != client);
            if paths.is_empty() {
                self.paths.remove(session);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_member_is_taken_only_from_the_relay_it_registered_through_with_its_session() {
        let now = Instant::now();
        let mut table = Registrations::default();
        table.register("relay a", true, "actor-1", b"s1", now);
        assert_eq!(table.member("relay a", "actor-1", b"s1", now), Ok(()));
        assert_eq!(table.member("relay b", "actor-1", b"s1", now), Err(NotRegistered::Actor("actor-1".into())));
        assert_eq!(table.member("relay a", "actor-2", b"s1", now), Err(NotRegistered::Actor("actor-2".into())));
        assert_eq!(table.member("relay a", "actor-1", b"s2", now), Err(NotRegistered::Session("actor-1".into())));
        let later = now + REGISTRATION_TTL;
        assert_eq!(table.member("relay a", "actor-1", b"s1", later), Err(NotRegistered::Actor("actor-1".into())));
    }

    #[test]
    fn a_session_is_found_on_its_other_paths_and_a_new_session_moves_the_actor() {
        let now = Instant::now();
        let mut table = Registrations::default();
        table.register("relay a", true, "actor-1", b"s1", now);
        table.register("host 10.0.0.9", false, "actor-1", b"s1", now);
        assert_eq!(table.other_paths(b"s1", "host 10.0.0.9"), ["relay a"]);
        assert_eq!(table.other_paths(b"s1", "relay a"), ["host 10.0.0.9"]);
        // The actor restarted (a new process, a new session) and registered through relay a again.
        table.register("relay a", true, "actor-1", b"s9", now);
        assert_eq!(table.other_paths(b"s1", "x"), ["host 10.0.0.9"], "relay a no longer holds s1");
        assert_eq!(table.member("relay a", "actor-1", b"s1", now), Err(NotRegistered::Session("actor-1".into())));
    }

    #[test]
    fn one_client_registering_without_end_pushes_out_only_its_own_actors() {
        let now = Instant::now();
        let mut table = Registrations::default();
        table.register("relay honest", true, "actor-1", b"s1", now);
        for n in 0..(3 * MAX_ACTORS_PER_CLIENT) {
            let at = now + Duration::from_millis(n as u64);
            table.register("relay flood", true, &format!("fake-{n}"), &n.to_le_bytes(), at);
        }
        assert_eq!(table.actors_of("relay flood"), MAX_ACTORS_PER_CLIENT);
        assert_eq!(table.member("relay honest", "actor-1", b"s1", now), Ok(()));
        // Its newest are kept, its oldest are gone (and off their sessions' paths).
        let last = 3 * MAX_ACTORS_PER_CLIENT - 1;
        let at = now + Duration::from_millis(last as u64);
        assert_eq!(table.member("relay flood", &format!("fake-{last}"), &last.to_le_bytes(), at), Ok(()));
        assert!(table.other_paths(&0usize.to_le_bytes(), "x").is_empty());
        // Clients of addresses never push relays out.
        for n in 0..(MAX_CLIENTS + 10) {
            table.register(&format!("host {n}"), false, "a", &[], now + Duration::from_secs(1));
        }
        assert_eq!(table.member("relay honest", "actor-1", b"s1", now), Ok(()));
        assert!(table.clients() <= MAX_CLIENTS + MAX_RELAYS);
    }
}

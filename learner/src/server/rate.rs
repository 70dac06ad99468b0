//! Rate limits: a token bucket per key (an actor id, a client), in a table of bounded size; and the bound on
//! weight streams one client may hold open.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

/// One actor's bucket.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    /// Pushes it may still make now.
    tokens: f64,
    /// When `tokens` was last brought up to date.
    updated: Instant,
}

/// Actor ids the limiter tracks at most. Ids are at most `validate::MAX_ACTOR_ID_BYTES` long, so the table
/// stays under a few MiB whatever clients send.
pub const MAX_TRACKED_ACTORS: usize = 4096;

/// Why a push was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateRefusal {
    /// The actor's bucket is empty: it pushes faster than the rate.
    OverRate,
    /// The table is full of actors that pushed within the last burst's refill time: a new id waits.
    TooManyActors,
}

/// Token buckets of push rate, one per actor id: each holds up to `max(rate, 1)` pushes and refills at `rate`
/// per second. At most [`MAX_TRACKED_ACTORS`] are kept: a bucket idle long enough to be full again is the same as
/// none, so such buckets are dropped when the table fills; a new id finding only active ones is refused.
#[derive(Debug, Default)]
pub struct RateLimiter {
    buckets: Mutex<HashMap<String, Bucket>>,
}

impl RateLimiter {
    /// Takes one token from `actor`'s bucket now. A `rate` of 0 or less admits all and tracks nothing.
    pub fn admit(&self, actor: &str, rate: f64) -> Result<(), RateRefusal> {
        self.admit_at(actor, rate, Instant::now())
    }

    /// [`RateLimiter::admit`] with a bucket of `burst` tokens (at least 1) instead of one second's worth.
    pub fn admit_burst(&self, key: &str, rate: f64, burst: f64) -> Result<(), RateRefusal> {
        self.admit_burst_at(key, rate, burst, Instant::now())
    }

    /// [`RateLimiter::admit`] at the instant `now`, which never goes back.
    pub fn admit_at(&self, actor: &str, rate: f64, now: Instant) -> Result<(), RateRefusal> {
        self.admit_burst_at(actor, rate, rate, now)
    }

    /// [`RateLimiter::admit_burst`] at the instant `now`, which never goes back.
    pub fn admit_burst_at(&self, actor: &str, rate: f64, burst: f64, now: Instant) -> Result<(), RateRefusal> {
        if rate <= 0.0 {
            return Ok(());
        }
        let burst = burst.max(1.0);
        let mut buckets = self.buckets.lock().expect("rate limiter lock");
        if !buckets.contains_key(actor) && buckets.len() >= MAX_TRACKED_ACTORS {
            let refilled = |bucket: &Bucket| {
                bucket.tokens + now.saturating_duration_since(bucket.updated).as_secs_f64() * rate >= burst
            };
            buckets.retain(|_, bucket| !refilled(bucket));
            if buckets.len() >= MAX_TRACKED_ACTORS {
                return Err(RateRefusal::TooManyActors);
            }
        }
        let bucket = buckets.entry(actor.to_owned()).or_insert(Bucket { tokens: burst, updated: now });
        let refill = now.saturating_duration_since(bucket.updated).as_secs_f64() * rate;
        bucket.tokens = (bucket.tokens + refill).min(burst);
        bucket.updated = now;
        if bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            Ok(())
        } else {
            Err(RateRefusal::OverRate)
        }
    }

    /// Actor ids tracked now.
    pub fn tracked(&self) -> usize {
        self.buckets.lock().expect("rate limiter lock").len()
    }
}

/// Weight streams one client may hold open at once: presence-only ones (what actors open, one each; they count
/// as connected actors, which sets the batch size) and full ones (each sends every version's parameters).
pub const MAX_PRESENCE_STREAMS_PER_CLIENT: usize = 1024;

/// See [`MAX_PRESENCE_STREAMS_PER_CLIENT`].
pub const MAX_FULL_STREAMS_PER_CLIENT: usize = 8;

/// The weight streams open per client and kind.
#[derive(Debug, Default)]
pub struct StreamSlots {
    open: Mutex<HashMap<(String, bool), usize>>,
}

/// One open stream's slot, given back when dropped.
#[derive(Debug)]
pub struct StreamSlot {
    slots: std::sync::Arc<StreamSlots>,
    key: (String, bool),
}

impl StreamSlots {
    /// A slot for a stream of `client` (full, or presence only), unless it holds as many as it may; the bound
    /// when refused.
    pub fn take(self: &std::sync::Arc<Self>, client: &str, full: bool) -> Result<StreamSlot, usize> {
        let bound = if full { MAX_FULL_STREAMS_PER_CLIENT } else { MAX_PRESENCE_STREAMS_PER_CLIENT };
        let key = (client.to_owned(), full);
        let mut open = self.open.lock().expect("stream slots lock");
        let count = open.entry(key.clone()).or_default();
        if *count >= bound {
            return Err(bound);
        }
        *count += 1;
        Ok(StreamSlot { slots: self.clone(), key })
    }
}

impl StreamSlots {
    /// The clients holding streams open, each with how many.
    pub fn connected(&self) -> Vec<(String, usize)> {
        let open = self.open.lock().expect("stream slots lock");
        let mut clients: HashMap<&str, usize> = HashMap::new();
        for ((client, _), count) in open.iter() {
            *clients.entry(client.as_str()).or_default() += count;
        }
        clients.into_iter().map(|(client, count)| (client.to_owned(), count)).collect()
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        let mut open = self.slots.open.lock().expect("stream slots lock");
        if let Some(count) = open.get_mut(&self.key) {
            *count -= 1;
            if *count == 0 {
                open.remove(&self.key);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn admitted(limiter: &RateLimiter, actor: &str, rate: f64, at: Instant, pushes: usize) -> usize {
        (0..pushes).filter(|_| limiter.admit_at(actor, rate, at).is_ok()).count()
    }

    #[test]
    fn a_burst_of_the_rate_then_refusals_then_the_rate() {
        let limiter = RateLimiter::default();
        let start = Instant::now();
        assert_eq!(admitted(&limiter, "a", 50.0, start, 80), 50, "the burst is one second's worth");
        assert_eq!(admitted(&limiter, "a", 50.0, start + Duration::from_millis(100), 10), 5, "5 refilled in 0.1 s");
        assert_eq!(admitted(&limiter, "a", 50.0, start + Duration::from_secs(60), 80), 50, "full again, not more");
    }

    #[test]
    fn actors_have_their_own_buckets() {
        let limiter = RateLimiter::default();
        let now = Instant::now();
        assert_eq!(admitted(&limiter, "greedy", 2.0, now, 5), 2);
        assert_eq!(admitted(&limiter, "polite", 2.0, now, 1), 1);
    }

    #[test]
    fn slow_rates_allow_one_and_refill_by_the_rate() {
        let limiter = RateLimiter::default();
        let start = Instant::now();
        assert_eq!(admitted(&limiter, "a", 0.5, start, 3), 1);
        assert_eq!(admitted(&limiter, "a", 0.5, start + Duration::from_millis(1900), 1), 0);
        assert_eq!(admitted(&limiter, "a", 0.5, start + Duration::from_millis(2100), 1), 1);
    }

    #[test]
    fn the_table_is_bounded_idle_buckets_make_room_and_active_ones_keep_theirs() {
        let limiter = RateLimiter::default();
        let start = Instant::now();
        for n in 0..MAX_TRACKED_ACTORS {
            assert_eq!(limiter.admit_at(&format!("id-{n}"), 2.0, start), Ok(()));
        }
        // Full of buckets that pushed just now: a new id waits; known ids go on.
        assert_eq!(limiter.admit_at("newcomer", 2.0, start), Err(RateRefusal::TooManyActors));
        assert_eq!(limiter.admit_at("id-7", 2.0, start), Ok(()));
        assert_eq!(limiter.admit_at("id-7", 2.0, start), Err(RateRefusal::OverRate));
        assert_eq!(limiter.tracked(), MAX_TRACKED_ACTORS);
        // 0.6 s later every bucket but id-7's is full again (1 + 1.2 tokens; id-7 has 1.2): those are dropped
        // and the newcomer gets in.
        let later = start + Duration::from_millis(600);
        assert_eq!(limiter.admit_at("newcomer", 2.0, later), Ok(()));
        assert_eq!(limiter.tracked(), 2, "id-7 (not refilled yet) and the newcomer");
        assert_eq!(limiter.admit_at("id-7", 2.0, later), Ok(()), "id-7 kept its bucket: 1.2 tokens");
        assert_eq!(limiter.admit_at("id-7", 2.0, later), Err(RateRefusal::OverRate));
    }

    #[test]
    fn a_burst_of_its_own_then_the_rate() {
        let limiter = RateLimiter::default();
        let start = Instant::now();
        let admitted = (0..400).filter(|_| limiter.admit_burst_at("c", 20.0, 300.0, start).is_ok()).count();
        assert_eq!(admitted, 300);
        let later = start + Duration::from_millis(500);
        assert_eq!((0..50).filter(|_| limiter.admit_burst_at("c", 20.0, 300.0, later).is_ok()).count(), 10);
    }

    #[test]
    fn a_client_holds_at_most_its_streams_and_a_closed_one_frees_its_slot() {
        let slots = std::sync::Arc::new(StreamSlots::default());
        let full: Vec<StreamSlot> = (0..MAX_FULL_STREAMS_PER_CLIENT).map(|_| slots.take("c", true).unwrap()).collect();
        assert_eq!(slots.take("c", true).unwrap_err(), MAX_FULL_STREAMS_PER_CLIENT);
        assert!(slots.take("c", false).is_ok(), "presence streams are counted apart");
        assert!(slots.take("d", true).is_ok(), "another client has its own");
        drop(full);
        assert!(slots.take("c", true).is_ok());
    }

    #[test]
    fn zero_means_no_limit() {
        let limiter = RateLimiter::default();
        assert_eq!(admitted(&limiter, "a", 0.0, Instant::now(), 1000), 1000);
    }
}

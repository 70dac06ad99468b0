//! The per-actor push rate limit: a token bucket per actor id.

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

/// Token buckets of push rate, one per actor id: each holds up to `max(rate, 1)` pushes and refills at `rate`
/// per second.
#[derive(Debug, Default)]
pub struct RateLimiter {
    buckets: Mutex<HashMap<String, Bucket>>,
}

impl RateLimiter {
    /// Takes one token from `actor`'s bucket now; false when it is empty. A `rate` of 0 or less admits all.
    pub fn admit(&self, actor: &str, rate: f64) -> bool {
        self.admit_at(actor, rate, Instant::now())
    }

    /// [`RateLimiter::admit`] at the instant `now`, which never goes back for one actor.
    pub fn admit_at(&self, actor: &str, rate: f64, now: Instant) -> bool {
        if rate <= 0.0 {
            return true;
        }
        let burst = rate.max(1.0);
        let mut buckets = self.buckets.lock().expect("rate limiter lock");
        let bucket = buckets.entry(actor.to_owned()).or_insert(Bucket { tokens: burst, updated: now });
        let refill = now.saturating_duration_since(bucket.updated).as_secs_f64() * rate;
        bucket.tokens = (bucket.tokens + refill).min(burst);
        bucket.updated = now;
        if bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn admitted(limiter: &RateLimiter, actor: &str, rate: f64, at: Instant, pushes: usize) -> usize {
        (0..pushes).filter(|_| limiter.admit_at(actor, rate, at)).count()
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
    fn zero_means_no_limit() {
        let limiter = RateLimiter::default();
        assert_eq!(admitted(&limiter, "a", 0.0, Instant::now(), 1000), 1000);
    }
}

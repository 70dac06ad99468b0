//! The watchdog: health NOT_SERVING while pushes wait for the apply thread and it takes none for the stall
//! limit, SERVING again once it does.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tonic_health::ServingStatus;

use super::counters::Counters;
use super::service::LEARNER_SERVICE;

/// How often the watchdog looks at the apply thread.
pub(super) const WATCHDOG_TICK: Duration = Duration::from_millis(250);

/// Turns health NOT_SERVING while the apply thread takes no push for `limit` though pushes wait for it (a stall:
/// liveness must see it, not only a dead thread), and SERVING again once it takes one.
pub(super) async fn watchdog(counters: Arc<Counters>, health: tonic_health::server::HealthReporter, limit: Duration) {
    let progress = || (counters.pushes_taken(), counters.updates_applied.load(Ordering::SeqCst));
    let mut ticker = tokio::time::interval(WATCHDOG_TICK);
    let mut watch = StallWatch::new(limit, progress(), std::time::Instant::now());
    loop {
        ticker.tick().await;
        let waiting = counters.pushes_waiting();
        // What the handlers handed over and the apply thread has not taken: the alert on a stuck apply thread
        // reads it, since a stuck thread counts nothing itself.
        metrics::gauge!("vsn_learner_pushes_waiting").set(waiting as f64);
        let Some(stalled) = watch.observe(progress(), waiting, std::time::Instant::now()) else { continue };
        let status = if stalled {
            tracing::error!(
                waiting,
                limit_s = limit.as_secs_f64(),
                "the apply thread has taken no push while pushes wait: health is NOT_SERVING until it does"
            );
            ServingStatus::NotServing
        } else {
            tracing::info!("the apply thread takes pushes again: health is SERVING");
            ServingStatus::Serving
        };
        metrics::gauge!("vsn_learner_serving").set(if stalled { 0.0 } else { 1.0 });
        health.set_service_status("", status).await;
        health.set_service_status(LEARNER_SERVICE, status).await;
    }
}

/// The watchdog's judgement: the apply thread is stalled when pushes have waited for it and its progress (pushes
/// taken, updates applied) has not moved for `limit`.
pub(super) struct StallWatch {
    limit: Duration,
    progress: (u64, u64),
    /// Since when the progress stood still with pushes waiting.
    since: std::time::Instant,
    stalled: bool,
}

impl StallWatch {
    pub(super) fn new(limit: Duration, progress: (u64, u64), now: std::time::Instant) -> Self {
        Self { limit, progress, since: now, stalled: false }
    }

    /// Takes a look at `now`; gives the new judgement when it changed (`true`: stalled).
    pub(super) fn observe(&mut self, progress: (u64, u64), waiting: u64, now: std::time::Instant) -> Option<bool> {
        if progress != self.progress || waiting == 0 {
            (self.progress, self.since) = (progress, now);
            return std::mem::replace(&mut self.stalled, false).then_some(false);
        }
        (!self.stalled && now - self.since >= self.limit).then(|| {
            self.stalled = true;
            true
        })
    }
}

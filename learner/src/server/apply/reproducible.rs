//! The reproducible mode in the apply thread: pushes wait for their slot's turn, a round of one push per slot is
//! one update, and a slot whose actor never pushes is said.

use std::time::Instant;

use tonic::Status;

use super::super::counters::{Counters, Dropped};
use super::super::order::TurnOrder;
use super::super::validate::Accepted;
use super::applier::Applier;
use super::{ApplyError, ReplyTo};

/// The reproducible mode's state in the apply thread.
pub(super) struct InOrder {
    pub(super) turns: TurnOrder<(Accepted, ReplyTo)>,
    /// The gradient count at which the run is complete: pushes after it are answered "not applied".
    pub(super) end: Option<u64>,
    /// Whether a push out of step was seen (said once).
    pub(super) out_of_step: bool,
    /// Pushes of this round that are out of step: answered "not applied" once the round is, with its weights, so
    /// that their next push is in step.
    pub(super) unapplied: Vec<(Accepted, ReplyTo)>,
    /// The turns taken when last looked at, and since when they stand.
    pub(super) progress: (u64, Instant),
    /// Whether the slots the round waits for were said.
    pub(super) said_missing: bool,
}

impl InOrder {
    /// Says (once), exports and, once the round moves again, clears which slots the round has waited for longer
    /// than `limit`: a slot whose actor never pushes holds the whole run.
    pub(super) fn watch_slots(&mut self, counters: &Counters, limit: std::time::Duration) {
        let (now, turns) = (Instant::now(), self.turns.turns());
        if turns != self.progress.0 {
            self.progress = (turns, now);
            if std::mem::take(&mut self.said_missing) {
                *counters.missing_slots.lock().expect("counters lock") = (Vec::new(), 0.0);
                metrics::gauge!("vsn_learner_reproducible_slots_missing").set(0.0);
                tracing::info!("the reproducible round moves again: every slot it waited for has pushed");
            }
            return;
        }
        let waited = now.saturating_duration_since(self.progress.1);
        let missing = self.turns.waiting_for();
        if waited < limit || missing.is_empty() {
            return;
        }
        metrics::gauge!("vsn_learner_reproducible_slots_missing").set(missing.len() as f64);
        if !self.said_missing {
            self.said_missing = true;
            tracing::warn!(
                slots = ?missing,
                waited_s = waited.as_secs(),
                "the reproducible run waits for slots whose actors have not pushed: each round needs a push of every \
                 slot, so nothing is applied until they do (start or restart those actors)"
            );
        }
        *counters.missing_slots.lock().expect("counters lock") = (missing, waited.as_secs_f64());
    }

    /// Queues `push` for its slot's turn, settles every push whose turn has come, and applies each round (one push
    /// per slot, in slot order) as one update.
    pub(super) fn arrive(&mut self, applier: &mut Applier, push: Accepted, reply: ReplyTo) -> Result<(), ApplyError> {
        let slot = push.slot.expect("the service gives every push of a reproducible run its slot");
        if let Err(((push, reply), full)) = self.turns.wait(slot, (push, reply)) {
            applier.release(push.id.as_ref());
            let _ = reply.send(Err(Status::resource_exhausted(full.to_string())));
            return Ok(());
        }
        while let Some(turn) = self.turns.take_turn() {
            let (push, reply) = turn.item;
            // A push sent again while its first copy waited: the first copy's outcome, without taking a turn.
            let Some(reply) = applier.reply_unless_settled(&push, reply) else { continue };
            if self.end.is_some_and(|end| applier.state.updates >= end) {
                applier.not_applied(push, reply, Dropped::AfterEnd);
            } else if push.base_version != turn.expected_base {
                applier.counters.dropped(Dropped::OutOfStep);
                if !self.out_of_step {
                    self.out_of_step = true;
                    tracing::warn!(
                        actor = %push.actor_id,
                        slot = turn.slot,
                        base = push.base_version,
                        expected = turn.expected_base,
                        "a push was computed from other weights than the reproducible order implies (an actor \
                         restarted or was refused); it is not applied, training goes on, and this run is no longer \
                         reproducible"
                    );
                }
                self.unapplied.push((push, reply));
            } else {
                let staleness = applier.staleness(&push);
                applier.join(push, reply, staleness, Instant::now());
            }
            if self.turns.done() {
                applier.apply_batch(Instant::now())?;
                for (push, reply) in self.unapplied.drain(..) {
                    applier.settle_unapplied(push, reply);
                }
                self.turns.round_applied(applier.state.version);
            }
        }
        Ok(())
    }
}

//! The apply thread: the one owner of the global parameters and the optimizer. It takes accepted gradients in
//! order of arrival (or, in the reproducible mode, in the round-robin order of `order`), answers a push sent
//! again with its first outcome, gathers the others into batches by the rule of `aggregate` (dropping those more
//! than `max_staleness` versions old), and applies each batch's weighted mean as one optimizer step: it bumps the
//! version, publishes the new weights, answers every push of the batch, and checkpoints every `checkpoint_every`
//! versions (by the writer thread of `writer`) and once more at the end. In the reproducible mode a batch is a
//! round of one push per slot.
//!
//! `apply_loop` (here) waits for pushes and deadlines; `applier` holds the state and applies batches;
//! `reproducible` takes a reproducible run's pushes in round-robin turns.
//!
//! The thread fails, and with it the learner, only for what training cannot go on from: an update that turns the
//! parameters or the optimizer state non-finite (it is never published or saved), `max_checkpoint_failures`
//! checkpoint writes failing in a row (the writer's report), or a final checkpoint that cannot be written.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use thiserror::Error;

use tokio::sync::{mpsc, oneshot, watch};
use tonic::Status;
use vsn_common::config::TrainingConfig;
use vsn_proto::v1::PushReply;

use super::aggregate::AggregationRule;
use super::counters::Counters;
use super::options::Reproducible;
use super::order::TurnOrder;
use super::validate::Accepted;
use super::weights::WeightSnapshot;
use super::writer::{CheckpointWriter, WritesFailing};
pub(crate) use applier::{Applier, Due};
use reproducible::InOrder;
use vsn_artifacts::checkpoint::{Checkpoint, CheckpointError};

mod applier;
mod reproducible;

/// Why the apply thread stopped before it was told to: what training cannot go on from.
#[derive(Debug, Error)]
pub enum ApplyError {
    /// An update made the parameters or the optimizer's statistics infinite or NaN. It was not published or
    /// saved: the newest checkpoint holds the last finite state.
    #[error(
        "the update to version {version} ({gradients} gradients) made {what} non-finite, so it was neither \
         published nor saved; with the gradient clip (training.max_grad_norm) or the norm limit \
         (--refuse-norm-above) off, one huge gradient overflows f32"
    )]
    NonFinite {
        /// The version the update would have made.
        version: u64,
        /// Gradients the update averaged.
        gradients: usize,
        /// "the parameters" or "the optimizer state".
        what: &'static str,
    },
    /// Checkpoint writes failed `--max-checkpoint-failures` times in a row: the learner stops rather than train on
    /// with nothing saved (its newest checkpoint is on disk), so that an orchestrator restarts it and an operator
    /// sees it.
    #[error(transparent)]
    CheckpointsFailing(#[from] WritesFailing),
    /// The final checkpoint could not be written.
    #[error("the final checkpoint: {0}")]
    FinalCheckpoint(#[from] CheckpointError),
}

/// Where the outcome of one push goes: the outcome, or a refusal the apply thread makes (a reproducible run's slot
/// with too many pushes waiting).
pub(super) type ReplyTo = oneshot::Sender<Result<Outcome, Status>>;

/// What the apply thread receives: gradients, then one stop.
#[expect(
    clippy::large_enum_variant,
    reason = "nearly every message is a gradient: boxing it would only add an allocation a push"
)]
pub(crate) enum ApplyMessage {
    /// An accepted push and where its outcome goes.
    Gradient(Accepted, ReplyTo),
    /// Everything queued before this is applied; then the final checkpoint.
    Stop,
    /// The checkpoint writer left a failure (`CheckpointWriter::take_failure`): the thread fails with it. Only a
    /// wake-up, sent without waiting; the thread looks for the failure before every message, so one that finds
    /// the queue full is not lost.
    WriterFailed,
}

/// The writer's wake-up for the apply thread behind `queue`: a `try_send`, which never blocks the writer.
pub(super) fn wake_on_writer_failure(queue: mpsc::Sender<ApplyMessage>) -> Box<dyn Fn() + Send> {
    Box::new(move || {
        let _ = queue.try_send(ApplyMessage::WriterFailed);
    })
}

/// What became of one gradient: the reply (applied or dropped, and the version after it) and the weights of that
/// version, for a push that asked for them.
pub(super) struct Outcome {
    /// The reply, without weights.
    pub(super) reply: PushReply,
    /// The newest weights when the gradient was done with.
    pub(super) snapshot: Arc<WeightSnapshot>,
}

/// What the apply thread needs besides its queue.
pub(super) struct ApplySettings {
    /// The A3C settings: the clip and the learning-rate schedule.
    pub(super) training: TrainingConfig,
    /// How pushes are gathered into updates, weighted and dropped.
    pub(super) aggregation: AggregationRule,
    /// The thread that writes checkpoints.
    pub(super) writer: CheckpointWriter,
    /// Versions between checkpoints (0: only the final one).
    pub(super) checkpoint_every: u64,
    /// This learner start's lineage, carried by every snapshot.
    pub(super) lineage: bytes::Bytes,
    /// The reproducible mode's slots and gradient budget; pushes in order of arrival when `None`.
    pub(super) reproducible: Option<Reproducible>,
    /// How long a reproducible round may wait for a slot's push before the slots it waits for are said.
    pub(super) stall_limit: std::time::Duration,
}

/// How often a reproducible run looks at the slots its round waits for.
const SLOT_CHECK: std::time::Duration = std::time::Duration::from_secs(1);

/// Why the apply thread woke without a message.
#[derive(Clone, Copy)]
enum Wake {
    /// The open batch's deadline, or a push over its client's share that has waited its longest.
    Due(Due),
    /// Time to look at a reproducible round's slots.
    Slots,
    /// Time to see whether the writer is free for a postponed checkpoint.
    Checkpoint,
}

/// How often a postponed checkpoint looks for a free writer.
const CATCH_UP_CHECK: std::time::Duration = std::time::Duration::from_millis(20);

/// The running apply thread: its queue (every handler holds a sender), whether it failed, and its handle.
pub(super) struct ApplyThread {
    queue: mpsc::Sender<ApplyMessage>,
    failed: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Result<Checkpoint, ApplyError>>,
}

impl ApplyThread {
    /// Starts the thread on `state`, taking messages from `queue`'s receiver and publishing each version on
    /// `publish`. A failure sets the flag of [`ApplyThread::failed`] before the thread ends, and is said at once.
    pub(super) fn spawn(
        state: Checkpoint,
        settings: ApplySettings,
        queue: (mpsc::Sender<ApplyMessage>, mpsc::Receiver<ApplyMessage>),
        publish: watch::Sender<Arc<WeightSnapshot>>,
        counters: Arc<Counters>,
    ) -> std::io::Result<Self> {
        let (sender, mut receiver) = queue;
        // The clock a batch's quorum wait needs, on the apply thread itself.
        let timer = tokio::runtime::Builder::new_current_thread().enable_time().build()?;
        let failed = Arc::new(AtomicBool::new(false));
        let thread_failed = failed.clone();
        let handle = std::thread::Builder::new().name("apply".into()).spawn(move || {
            // The receiver outlives the loop, so that a push refused because the loop ended sees the flag set.
            let ended = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                apply_loop(state, settings, &mut receiver, publish, counters, &timer)
            }));
            match ended {
                Ok(Ok(state)) => Ok(state),
                Ok(Err(error)) => {
                    thread_failed.store(true, Ordering::SeqCst);
                    // Said at once: the server notices the thread is gone and stops, but the reason is here.
                    tracing::error!(%error, "the apply thread failed; the learner can no longer apply updates");
                    Err(error)
                }
                Err(panic) => {
                    thread_failed.store(true, Ordering::SeqCst);
                    std::panic::resume_unwind(panic)
                }
            }
        })?;
        Ok(Self { queue: sender, failed, handle })
    }

    /// A sender into the thread's queue.
    pub(super) fn queue(&self) -> mpsc::Sender<ApplyMessage> {
        self.queue.clone()
    }

    /// Set once the thread has failed (an error or a panic).
    pub(super) fn failed(&self) -> Arc<AtomicBool> {
        self.failed.clone()
    }

    /// Tells the thread to apply what is queued and write the final checkpoint, and waits for it.
    pub(super) async fn stop(self) -> anyhow::Result<Result<Checkpoint, ApplyError>> {
        let _ = self.queue.send(ApplyMessage::Stop).await;
        let handle = self.handle;
        let joined = tokio::task::spawn_blocking(move || handle.join()).await;
        let joined = joined.map_err(|e| anyhow::anyhow!("the apply thread's join: {e}"))?;
        joined.map_err(|_| anyhow::anyhow!("the apply thread panicked"))
    }
}

/// Gathers and applies gradients until `Stop`; then applies what is gathered, writes the final checkpoint and
/// returns the state. `timer` is a current-thread runtime with a clock, for a batch's quorum wait.
fn apply_loop(
    state: Checkpoint,
    settings: ApplySettings,
    requests: &mut mpsc::Receiver<ApplyMessage>,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
    timer: &tokio::runtime::Runtime,
) -> Result<Checkpoint, ApplyError> {
    let mut order = settings.reproducible.map(|run| InOrder {
        turns: TurnOrder::new(run.slots, state.version),
        end: run.updates.map(|updates| state.updates + updates),
        out_of_step: false,
        unapplied: Vec::new(),
        progress: (0, Instant::now()),
        said_missing: false,
    });
    let mut applier = Applier::new(state, settings, publish, counters);
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    loop {
        if let Some(failed) = applier.writer_failure() {
            return Err(failed);
        }
        let target = match order {
            Some(_) => usize::MAX,
            None => applier.target(Instant::now()),
        };
        // The pushes already received and waiting in the channel: an update takes them first when more wait
        // than its target (`Applier::ready`).
        if applier.ready(target, requests.len()) {
            applier.apply_batch(Instant::now())?;
            continue;
        }
        // A reproducible round is looked at every second, so that the slots it waits for are said.
        let wake = match &order {
            None => applier.due(target).map(|(at, due)| (at, Wake::Due(due))),
            Some(_) => Some((Instant::now() + SLOT_CHECK, Wake::Slots)),
        };
        applier.catch_up();
        let wake = match wake {
            _ if !applier.checkpoint_due => wake,
            Some((at, why)) if at <= Instant::now() + CATCH_UP_CHECK => Some((at, why)),
            _ => Some((Instant::now() + CATCH_UP_CHECK, Wake::Checkpoint)),
        };
        let message = match wake {
            Some((at, why)) => {
                let at = tokio::time::Instant::from_std(at);
                // The timer is made inside the runtime, which owns the clock.
                match (timer.block_on(async { tokio::time::timeout_at(at, requests.recv()).await }), why) {
                    (Ok(message), _) => message,
                    (Err(_elapsed), Wake::Due(due)) => {
                        applier.act_on(due, Instant::now())?;
                        continue;
                    }
                    (Err(_elapsed), Wake::Checkpoint) => continue,
                    (Err(_elapsed), Wake::Slots) => {
                        if let Some(order) = &mut order {
                            order.watch_slots(&applier.counters, applier.settings.stall_limit);
                        }
                        continue;
                    }
                }
            }
            None => requests.blocking_recv(),
        };
        let (push, reply) = match message {
            Some(ApplyMessage::Gradient(push, reply)) => (push, reply),
            Some(ApplyMessage::Stop) | None => break,
            Some(ApplyMessage::WriterFailed) => continue,
        };
        let now = Instant::now();
        match &mut order {
            Some(order) => {
                let Some(reply) = applier.admit(&push, reply, now) else { continue };
                order.arrive(&mut applier, push, reply)?;
                order.watch_slots(&applier.counters, applier.settings.stall_limit);
            }
            None => applier.arrive(push, reply, now),
        }
    }
    // A reproducible run's round cut short by the stop is not applied: which slots had their turn depends on
    // timing, and the final checkpoint must not.
    if order.is_some() {
        applier.abandon_batch();
    }
    // What is gathered, and every push still waiting for a later batch, is applied before the final checkpoint.
    applier.drain(Instant::now())?;
    applier.finish()
}

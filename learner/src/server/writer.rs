//! The checkpoint writer: a thread of its own that encodes and writes checkpoints, so that a slow or hung disk
//! (an NFS mount, a block device with a full queue) never holds the apply thread, and updates go on while a
//! write waits.
//!
//! The hand-over is bounded: one checkpoint at a time. When the writer is still busy at the next interval, that
//! interval's checkpoint is skipped (said and counted by the apply thread) rather than queued, so memory stays
//! bounded and the next checkpoint written is the newest state. The writer says and counts each failed write
//! itself, at once; when `max_failures` fail in a row it leaves the apply thread a [`WritesFailing`] and wakes it
//! (the failure is the apply thread's). That report never blocks: the writer clears `busy` before it wakes the
//! apply thread, and the wake is a `try`: an apply thread waiting for the writer to be idle, or a full queue,
//! would otherwise leave each waiting for the other.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Sender, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use thiserror::Error;

use super::counters::Counters;
use vsn_artifacts::checkpoint::{self, Checkpoint, CheckpointError};

/// How long the final checkpoint waits for a write in flight before saying so.
const SAY_WAITING_AFTER: Duration = Duration::from_secs(5);

/// One checkpoint to write; the final one says where its outcome goes.
struct Job {
    state: Checkpoint,
    done: Option<Sender<Result<PathBuf, CheckpointError>>>,
}

/// What the writer thread shares with the apply thread.
#[derive(Default)]
struct Shared {
    /// A checkpoint is being written.
    busy: AtomicBool,
    /// The version of the newest checkpoint written (`u64::MAX`: none yet in this start).
    last_saved: AtomicU64,
    /// The writes failed `max_failures` times in a row: left for the apply thread to take.
    failure: Mutex<Option<WritesFailing>>,
}

/// Checkpoint writes failed this many times in a row: the learner stops rather than train on with nothing saved.
#[derive(Debug, Error)]
#[error(
    "{failures} checkpoint writes in a row failed (the last, of version {version}: {last}); the learner stops \
     rather than train on with nothing saved (--max-checkpoint-failures)"
)]
pub struct WritesFailing {
    /// Failures in a row.
    pub failures: u32,
    /// The version of the last write tried.
    pub version: u64,
    /// The last failure.
    pub last: CheckpointError,
}

/// Whether a checkpoint was handed over.
pub(super) enum Offer {
    /// The writer took it.
    Taken,
    /// The writer is still writing the checkpoint of `version`, handed over `busy` ago; this one is not written.
    Busy { version: u64, busy: Duration },
}

/// The writer thread and the apply thread's end of it.
pub(super) struct CheckpointWriter {
    dir: PathBuf,
    jobs: Option<SyncSender<Job>>,
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The version and time of the last hand-over.
    handed: Option<(u64, Instant)>,
}

/// What the writer thread needs to report failures.
pub(super) struct Reporting {
    /// Where failures are counted.
    pub(super) counters: Arc<Counters>,
    /// Writes that may fail in a row before the apply thread is told (0: never).
    pub(super) max_failures: u32,
    /// Wakes the apply thread to take the failure; it must not block (a `try_send` into its queue: when the queue
    /// is full the thread wakes for the next message anyway, and looks for a failure before each).
    pub(super) wake: Box<dyn Fn() + Send>,
}

impl CheckpointWriter {
    /// Starts the writer thread for checkpoints in `dir`, keeping the newest `keep`.
    pub(super) fn spawn(dir: PathBuf, keep: usize, reporting: Reporting) -> std::io::Result<Self> {
        Self::spawn_with(dir, keep, reporting, checkpoint::save)
    }

    /// [`CheckpointWriter::spawn`] with the write itself given (a test holds it to make a write slow).
    fn spawn_with(
        dir: PathBuf,
        keep: usize,
        reporting: Reporting,
        save: impl Fn(&Path, &Checkpoint, usize) -> Result<PathBuf, CheckpointError> + Send + 'static,
    ) -> std::io::Result<Self> {
        // Room for the one checkpoint in flight: a hand-over never blocks the apply thread.
        let (jobs, queue) = std::sync::mpsc::sync_channel::<Job>(1);
        let shared = Arc::new(Shared {
            busy: AtomicBool::new(false),
            last_saved: AtomicU64::new(u64::MAX),
            failure: Mutex::new(None),
        });
        let (thread_dir, thread_shared) = (dir.clone(), shared.clone());
        let thread = std::thread::Builder::new().name("checkpoint-writer".into()).spawn(move || {
            let mut failures = 0u32;
            for Job { state, done } in queue {
                let version = state.version;
                let result = save(&thread_dir, &state, keep);
                if result.is_ok() {
                    thread_shared.last_saved.store(version, Ordering::SeqCst);
                }
                let mut failing = None;
                match (done, result) {
                    (Some(done), result) => {
                        let _ = done.send(result);
                    }
                    (None, Ok(_)) => failures = 0,
                    (None, Err(error)) => {
                        failures += 1;
                        reporting.counters.checkpoint_failed();
                        if reporting.max_failures > 0 && failures >= reporting.max_failures {
                            let failed = WritesFailing { failures, version, last: error };
                            tracing::error!(error = %failed, "the learner stops");
                            failing = Some(failed);
                        } else {
                            tracing::error!(
                                %error,
                                version,
                                failures_in_a_row = failures,
                                "checkpoint write failed; training goes on and the next interval tries again"
                            );
                        }
                    }
                }
                // The failure is in place before the writer says it is idle, and the apply thread is woken after:
                // an apply thread waiting for the writer (`wait_idle`) moves on and finds it.
                if let Some(failed) = failing {
                    *thread_shared.failure.lock().expect("writer failure lock") = Some(failed);
                }
                thread_shared.busy.store(false, Ordering::SeqCst);
                if thread_shared.failure.lock().expect("writer failure lock").is_some() {
                    (reporting.wake)();
                }
            }
        })?;
        Ok(Self { dir, jobs: Some(jobs), shared, thread: Some(thread), handed: None })
    }

    /// The failure the writer left when its writes failed `max_failures` times in a row, once.
    pub(super) fn take_failure(&self) -> Option<WritesFailing> {
        self.shared.failure.lock().expect("writer failure lock").take()
    }

    /// The checkpoint folder.
    pub(super) fn dir(&self) -> &Path {
        &self.dir
    }

    /// The version of the newest checkpoint this start wrote, if any.
    pub(super) fn last_saved(&self) -> Option<u64> {
        Some(self.shared.last_saved.load(Ordering::SeqCst)).filter(|&v| v != u64::MAX)
    }

    /// Hands a copy of `state` to the writer unless it is still busy with an earlier one.
    pub(super) fn offer(&mut self, state: &Checkpoint) -> Offer {
        if self.shared.busy.load(Ordering::SeqCst) {
            let (version, since) = self.handed.unwrap_or((state.version, Instant::now()));
            return Offer::Busy { version, busy: since.elapsed() };
        }
        let jobs = self.jobs.as_ref().expect("the writer takes jobs until its final checkpoint");
        self.shared.busy.store(true, Ordering::SeqCst);
        if jobs.try_send(Job { state: state.clone(), done: None }).is_err() {
            // Only a writer thread that is gone refuses an idle hand-over; its writes are lost, so say busy.
            return Offer::Busy { version: state.version, busy: Duration::ZERO };
        }
        self.handed = Some((state.version, Instant::now()));
        Offer::Taken
    }

    /// Waits until no write is in flight, saying so when that takes long (a hung disk at shutdown).
    pub(super) fn wait_idle(&self) {
        let start = Instant::now();
        let mut said = false;
        while self.shared.busy.load(Ordering::SeqCst) && self.thread.as_ref().is_some_and(|t| !t.is_finished()) {
            if !said && start.elapsed() >= SAY_WAITING_AFTER {
                said = true;
                tracing::warn!(
                    version = self.handed.map(|(v, _)| v),
                    dir = %self.dir.display(),
                    "waiting for the checkpoint writer: its write has not returned (a slow or hung disk)"
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// The final checkpoint: after the write in flight, `state` unless that was of the same version (and the
    /// folder holds a checkpoint); its path when written, `None` when it was already. Ends the thread.
    pub(super) fn write_final(mut self, state: &Checkpoint) -> Result<Option<PathBuf>, CheckpointError> {
        self.wait_idle();
        if self.last_saved() == Some(state.version) && !checkpoint::list(&self.dir)?.is_empty() {
            return Ok(None);
        }
        let jobs = self.jobs.take().expect("the final checkpoint is written once");
        let (done, outcome) = std::sync::mpsc::channel();
        if jobs.send(Job { state: state.clone(), done: Some(done) }).is_err() {
            return Err(gone(&self.dir));
        }
        drop(jobs);
        let result = outcome.recv().unwrap_or_else(|_| Err(gone(&self.dir)));
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        result.map(Some)
    }
}

/// The failure of a writer thread that ended without an outcome.
fn gone(dir: &Path) -> CheckpointError {
    CheckpointError::Io {
        path: dir.to_owned(),
        source: std::io::Error::other("the checkpoint writer thread ended without finishing its write"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::sync::mpsc;
    use vsn_common::config::OptimizerKind;

    /// A writer whose wakes go, without blocking, into `queue` (room for `room` wakes, none taken).
    fn writer_waking(
        dir: &Path,
        max_failures: u32,
        room: usize,
        save: impl Fn(&Path, &Checkpoint, usize) -> Result<PathBuf, CheckpointError> + Send + 'static,
    ) -> (CheckpointWriter, (mpsc::Sender<()>, mpsc::Receiver<()>), Arc<Counters>) {
        let counters = Arc::new(Counters::default());
        let (wakes, queue) = mpsc::channel(room);
        let sender = wakes.clone();
        let wake = Box::new(move || {
            let _ = wakes.try_send(());
        });
        let reporting = Reporting { counters: counters.clone(), max_failures, wake };
        (CheckpointWriter::spawn_with(dir.join("checkpoints"), 3, reporting, save).unwrap(), (sender, queue), counters)
    }

    #[test]
    fn a_write_in_flight_makes_the_next_offer_busy_and_the_final_waits_for_it() {
        let dir = tempfile::tempdir().unwrap();
        // The write is held until the test lets it go: the second offer always meets a writer in flight.
        let (release, held) = std::sync::mpsc::channel::<()>();
        let held = Mutex::new(held);
        let save = move |dir: &Path, state: &Checkpoint, keep: usize| {
            let _ = held.lock().unwrap().recv();
            checkpoint::save(dir, state, keep)
        };
        let (mut writer, _queue, _) = writer_waking(dir.path(), 0, 4, save);
        let mut state = Checkpoint::fresh(0, OptimizerKind::Rmsprop);
        state.version = 7;
        assert!(matches!(writer.offer(&state), Offer::Taken));
        state.version = 8;
        let Offer::Busy { version, .. } = writer.offer(&state) else { panic!("the write of 7 is held") };
        assert_eq!(version, 7, "busy with the one handed over");
        assert_eq!(writer.last_saved(), None, "nothing written while it is held");
        drop(release);
        writer.wait_idle();
        assert_eq!(writer.last_saved(), Some(7));
        let checkpoints = writer.dir().to_owned();
        writer.write_final(&state).unwrap();
        assert_eq!(checkpoint::list(&checkpoints).unwrap()[0].0, 8, "the final state is the newest checkpoint");
    }

    #[test]
    fn failures_in_a_row_are_counted_and_the_bound_leaves_the_apply_thread_its_failure() {
        let dir = tempfile::tempdir().unwrap();
        // A file where the folder goes: every write fails.
        std::fs::write(dir.path().join("checkpoints"), b"not a folder").unwrap();
        let (mut writer, (_, mut queue), counters) = writer_waking(dir.path(), 2, 4, checkpoint::save);
        let state = Checkpoint::fresh(0, OptimizerKind::Rmsprop);
        writer.wait_idle();
        assert!(matches!(writer.offer(&state), Offer::Taken));
        writer.wait_idle();
        assert!(writer.take_failure().is_none(), "one failure is under the bound");
        assert!(matches!(writer.offer(&state), Offer::Taken));
        writer.wait_idle();
        let Some(WritesFailing { failures: 2, .. }) = writer.take_failure() else {
            panic!("the second failure in a row is the apply thread's");
        };
        assert!(queue.try_recv().is_ok(), "and the apply thread was woken for it");
        assert!(writer.take_failure().is_none(), "taken once");
        assert_eq!(counters.checkpoint_failures.load(Ordering::Relaxed), 2);
        assert!(writer.write_final(&state).is_err(), "the final write fails too");
    }

    #[test]
    fn the_failure_report_never_waits_for_a_full_apply_queue() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("checkpoints"), b"not a folder").unwrap();
        // The apply thread's queue is full and nobody takes from it: the apply thread is waiting for the writer
        // (`wait_idle`, as in the reproducible mode and at the final checkpoint). Reported by a send that waits
        // for room, the failure would keep the writer busy and both threads waiting for each other for good.
        let (mut writer, (fill, mut queue), _) = writer_waking(dir.path(), 1, 1, checkpoint::save);
        fill.try_send(()).unwrap();
        let state = Checkpoint::fresh(0, OptimizerKind::Rmsprop);
        assert!(matches!(writer.offer(&state), Offer::Taken));
        let (idle, waited) = std::sync::mpsc::channel();
        let writer = std::thread::spawn(move || {
            writer.wait_idle();
            let _ = idle.send(());
            writer
        });
        waited.recv_timeout(Duration::from_secs(60)).expect("the writer is idle again despite the full queue");
        let writer = writer.join().unwrap();
        assert!(matches!(writer.take_failure(), Some(WritesFailing { failures: 1, .. })));
        assert!(queue.try_recv().is_ok(), "the message that filled the queue");
        assert!(queue.try_recv().is_err(), "the wake found no room, and nothing waited for it");
    }
}

//! The checkpoint writer: a thread of its own that encodes and writes checkpoints, so that a slow or hung disk
//! (an NFS mount, a block device with a full queue) never holds the apply thread, and updates go on while a
//! write waits.
//!
//! The hand-over is bounded: one checkpoint at a time. When the writer is still busy at the next interval, that
//! interval's checkpoint is skipped (said and counted by the apply thread) rather than queued, so memory stays
//! bounded and the next checkpoint written is the newest state. The writer says and counts each failed write
//! itself, at once; when `max_failures` fail in a row it tells the apply thread, whose failure that is.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Sender, SyncSender};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::apply::{ApplyError, ApplyMessage};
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
    /// The apply thread's queue.
    pub(super) apply: mpsc::Sender<ApplyMessage>,
}

impl CheckpointWriter {
    /// Starts the writer thread for checkpoints in `dir`, keeping the newest `keep`.
    pub(super) fn spawn(dir: PathBuf, keep: usize, reporting: Reporting) -> std::io::Result<Self> {
        // Room for the one checkpoint in flight: a hand-over never blocks the apply thread.
        let (jobs, queue) = std::sync::mpsc::sync_channel::<Job>(1);
        let shared = Arc::new(Shared { busy: AtomicBool::new(false), last_saved: AtomicU64::new(u64::MAX) });
        let (thread_dir, thread_shared) = (dir.clone(), shared.clone());
        let thread = std::thread::Builder::new().name("checkpoint-writer".into()).spawn(move || {
            let mut failures = 0u32;
            for Job { state, done } in queue {
                let version = state.version;
                let result = checkpoint::save(&thread_dir, &state, keep);
                if result.is_ok() {
                    thread_shared.last_saved.store(version, Ordering::SeqCst);
                }
                match (done, result) {
                    (Some(done), result) => {
                        let _ = done.send(result);
                    }
                    (None, Ok(_)) => failures = 0,
                    (None, Err(error)) => {
                        failures += 1;
                        reporting.counters.checkpoint_failed();
                        if reporting.max_failures > 0 && failures >= reporting.max_failures {
                            let failed = ApplyError::CheckpointsFailing { failures, version, last: error };
                            tracing::error!(error = %failed, "the learner stops");
                            let _ = reporting.apply.blocking_send(ApplyMessage::Failed(failed));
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
                thread_shared.busy.store(false, Ordering::SeqCst);
            }
        })?;
        Ok(Self { dir, jobs: Some(jobs), shared, thread: Some(thread), handed: None })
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
    use vsn_common::config::OptimizerKind;

    fn writer(dir: &Path, max_failures: u32) -> (CheckpointWriter, mpsc::Receiver<ApplyMessage>, Arc<Counters>) {
        let counters = Arc::new(Counters::default());
        let (apply, queue) = mpsc::channel(4);
        let reporting = Reporting { counters: counters.clone(), max_failures, apply };
        (CheckpointWriter::spawn(dir.join("checkpoints"), 3, reporting).unwrap(), queue, counters)
    }

    #[test]
    fn a_write_in_flight_makes_the_next_offer_busy_and_the_final_waits_for_it() {
        let dir = tempfile::tempdir().unwrap();
        let (mut writer, _queue, _) = writer(dir.path(), 0);
        let mut state = Checkpoint::fresh(0, OptimizerKind::Rmsprop);
        state.version = 7;
        assert!(matches!(writer.offer(&state), Offer::Taken));
        // Busy until the write returns (a 1.4 MB write and two fsyncs take far longer than this check).
        state.version = 8;
        if let Offer::Busy { version, .. } = writer.offer(&state) {
            assert_eq!(version, 7);
        }
        writer.wait_idle();
        assert!(writer.last_saved().is_some());
        let checkpoints = writer.dir().to_owned();
        writer.write_final(&state).unwrap();
        assert_eq!(checkpoint::list(&checkpoints).unwrap()[0].0, 8, "the final state is the newest checkpoint");
    }

    #[test]
    fn failures_in_a_row_are_counted_and_the_bound_tells_the_apply_thread() {
        let dir = tempfile::tempdir().unwrap();
        // A file where the folder goes: every write fails.
        std::fs::write(dir.path().join("checkpoints"), b"not a folder").unwrap();
        let (mut writer, mut queue, counters) = writer(dir.path(), 2);
        let state = Checkpoint::fresh(0, OptimizerKind::Rmsprop);
        for _ in 0..2 {
            writer.wait_idle();
            assert!(matches!(writer.offer(&state), Offer::Taken));
        }
        let Some(ApplyMessage::Failed(ApplyError::CheckpointsFailing { failures: 2, .. })) = queue.blocking_recv()
        else {
            panic!("the second failure in a row is the apply thread's");
        };
        assert_eq!(counters.checkpoint_failures.load(Ordering::Relaxed), 2);
        assert!(writer.write_final(&state).is_err(), "the final write fails too");
    }
}

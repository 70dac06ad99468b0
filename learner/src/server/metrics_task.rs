//! The task that writes what the learner counts: a [`MetricsRecord`](super::counters::MetricsRecord) line to `metrics.jsonl` every 2 s (and a
//! last one at shutdown), each also to the start's TensorBoard file with the live evaluations that finished.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use tokio::sync::watch;

use super::board::{EvalReport, StartEvents};
use super::counters::{CaptureMark, Counters};
use super::shutdown::stopped;

/// How often a line goes to `metrics.jsonl`.
const METRICS_EVERY: Duration = Duration::from_secs(2);

/// Where a learner start reports: its `metrics.jsonl`, its TensorBoard event file, and the live evaluation's
/// results to add to both.
pub(super) struct Reports {
    /// The run dir's `metrics.jsonl`.
    pub(super) path: PathBuf,
    /// This start's TensorBoard event file, when TensorBoard is on.
    pub(super) board: Option<StartEvents>,
    /// The live evaluation's reports, when it runs.
    pub(super) evals: Option<std::sync::mpsc::Receiver<EvalReport>>,
}

/// Appends one [`MetricsRecord`](super::counters::MetricsRecord) line to the reports' `metrics.jsonl` every 2 s,
/// and a last one at shutdown; writes each to its TensorBoard file too, with the live evaluations that come
/// (which go into the line as well).
///
/// A line that cannot be written (a full disk, a folder gone) is said at once, counted
/// (`metrics_write_failures`, in the next line that is written) and cut back out, so the file never holds a torn
/// line; the next line tries again, reopening the file. TensorBoard and the live evaluations go on meanwhile.
pub(super) async fn write_metrics(
    reports: Reports,
    counters: std::sync::Arc<Counters>,
    mut shutdown: watch::Receiver<bool>,
) {
    let Reports { path, mut board, evals } = reports;
    let start = Instant::now();
    let mut ticker = tokio::time::interval(METRICS_EVERY);
    let mut mark = CaptureMark::default();
    let mut file = MetricsFile { path, file: None, failing_since: None, last_said: None };
    loop {
        let stop = tokio::select! {
            _ = ticker.tick() => false,
            _ = stopped(&mut shutdown) => true,
        };
        let mut record = counters.record(start.elapsed().as_secs_f64(), &mut mark);
        let reports: Vec<EvalReport> = evals.iter().flat_map(|evals| evals.try_iter()).collect();
        record.evals = reports.iter().filter_map(|report| report.point).collect();
        let line = serde_json::to_string(&record).expect("a metrics record serialises");
        if let Some(writer) = &mut board {
            let written = writer.record(&record).and_then(|()| reports.iter().try_for_each(|r| writer.evaluation(r)));
            if let Err(error) = written {
                // Curves are worth less than training: said once, and the run goes on without them.
                tracing::warn!(%error, path = %writer.path().display(), "cannot write the TensorBoard events; no more are written");
                board = None;
            }
        }
        if let Err(error) = file.append(&line).await {
            counters.metrics_write_failed();
            file.failed(&error);
        }
        if stop {
            break;
        }
    }
}

/// `metrics.jsonl`, opened on first use and again after a failure.
struct MetricsFile {
    path: PathBuf,
    file: Option<tokio::fs::File>,
    /// When the writes began to fail; `None` while they succeed.
    failing_since: Option<Instant>,
    /// When a failure was last said.
    last_said: Option<Instant>,
}

impl MetricsFile {
    /// How often a failure that goes on is said again.
    const SAY_AGAIN: Duration = Duration::from_secs(60);

    /// Appends `line`; on failure the file is cut back to its length before, so no part of the line stays.
    async fn append(&mut self, line: &str) -> std::io::Result<()> {
        use tokio::io::AsyncWriteExt;
        let file = match &mut self.file {
            Some(file) => file,
            None => self.file.insert(tokio::fs::OpenOptions::new().create(true).append(true).open(&self.path).await?),
        };
        let before = file.metadata().await?.len();
        let written = async {
            file.write_all(format!("{line}\n").as_bytes()).await?;
            file.flush().await
        };
        if let Err(error) = written.await {
            let _ = file.set_len(before).await;
            self.file = None;
            return Err(error);
        }
        if let Some(since) = self.failing_since.take() {
            tracing::info!(
                path = %self.path.display(),
                failing_s = since.elapsed().as_secs(),
                "metrics lines are written again"
            );
        }
        Ok(())
    }

    /// Says a failure: at once, then once a minute while it goes on.
    fn failed(&mut self, error: &std::io::Error) {
        self.file = None;
        let now = Instant::now();
        let since = *self.failing_since.get_or_insert(now);
        if self.last_said.is_none_or(|said| now - said >= Self::SAY_AGAIN || since == now) {
            self.last_said = Some(now);
            tracing::error!(
                %error,
                path = %self.path.display(),
                failing_s = (now - since).as_secs(),
                "cannot write a metrics line; training goes on and the next line tries again"
            );
        }
    }
}

//! `learner train`: the main job. A learner in this process and `--actors` actor processes on loopback, talking
//! real gRPC, for `--minutes` or `--updates`; then the final policy against the baselines on held-out seeds.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use tokio::process::{Child, Command};
use vsn_common::a3c::PolicyPrior;
use vsn_common::config::RunConfig;
use vsn_common::eval::PolicySummary;
use vsn_runtime::cli::shutdown_signal;

use super::learner_args::LearnerArgs;
use super::tables::{PolicyName, evaluate_on_pool, resolve_policies, seed_range, write_summaries};
use crate::server::{self, CaptureMark, Counters};
use vsn_artifacts::checkpoint::Checkpoint;

/// Options of `learner train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Run dir for the config, checkpoints, metrics, actor logs and the evaluation; resumed when it holds
    /// checkpoints (unless --fresh).
    #[arg(long, default_value = "runs/latest")]
    pub run_dir: PathBuf,
    /// Train for this many minutes.
    #[arg(long, conflicts_with = "updates")]
    pub minutes: Option<f64>,
    /// Train until this many gradients are used (pushes applied, in however many updates they were averaged).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Actor processes; one per core by default.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub actors: Option<u32>,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Episodes of the final evaluation, on seeds from --eval-seed (training never uses these seeds).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub eval_episodes: u64,
    /// First seed of the final evaluation.
    #[arg(long, default_value_t = 1)]
    pub eval_seed: u64,
    /// The actor binary; the `actor` next to this binary by default.
    #[arg(long)]
    pub actor_bin: Option<PathBuf>,
    /// Prints the final evaluation as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// How often the progress bar's message, or a progress line without a terminal, is refreshed.
const BAR_EVERY: Duration = Duration::from_secs(2);
const LINE_EVERY: Duration = Duration::from_secs(10);
/// How often the supervisor looks at the actors and the stop conditions.
const TICK: Duration = Duration::from_millis(500);
/// How long a stopped actor may take to finish its rollout before it is killed.
const ACTOR_STOP_GRACE: Duration = Duration::from_secs(10);

/// Runs `learner train`; returns the final evaluation.
pub fn run(args: &TrainArgs, out: &mut dyn std::io::Write) -> Result<Vec<PolicySummary>> {
    if args.minutes.is_none() && args.updates.is_none() {
        bail!("give --minutes or --updates");
    }
    if args.minutes.is_some_and(|m| !(m > 0.0 && m.is_finite())) {
        bail!("--minutes must be a positive number");
    }
    let config = args.learner.run_config(&args.run_dir)?;
    let actor_bin = actor_binary(args)?;
    let actors = args.actors.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get() as u32));
    let options = args.learner.serve_options(&args.run_dir, config.clone(), None);
    if options.live_eval.is_on() {
        let live = (options.live_eval.first_seed, options.live_eval.episodes);
        let last = |(first, count): (u64, u64)| first.saturating_add(count - 1);
        if live.0 <= last((args.eval_seed, args.eval_episodes)) && args.eval_seed <= last(live) {
            bail!(
                "the live evaluation's seeds ({}..={}, --live-eval-seed and --live-eval-episodes) overlap the final \
                 evaluation's ({}..={}, --eval-seed and --eval-episodes): choosing a checkpoint from the live curve \
                 would bias the final figure; give ranges apart",
                live.0,
                last(live),
                args.eval_seed,
                last((args.eval_seed, args.eval_episodes))
            );
        }
    }
    let mut options = options;
    if args.learner.reproducible {
        if args.minutes.is_some() {
            bail!("--reproducible trains for --updates, not --minutes: how far minutes get depends on the machine");
        }
        options.reproducible = Some(server::Reproducible { slots: actors, updates: args.updates });
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let trained = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.context("cannot bind loopback")?;
        args.learner.metrics.start().await?;
        let address = listener.local_addr()?.to_string();
        let learner = server::prepare(options)?;
        let counters = learner.counters.clone();
        let (stop_server, server_stopped) = tokio::sync::oneshot::channel::<()>();
        let mut server = tokio::spawn(learner.serve(listener, async move {
            let _ = server_stopped.await;
        }));
        // Counted from before the actors start: --updates are this start's gradients used (pushes applied).
        let start_updates = counters.pushes_applied.load(Ordering::Relaxed);
        tracing::info!(%address, actors, "learner up; starting actors");
        let mut fleet = Fleet { binary: actor_bin, address, args, children: Vec::new() };
        for index in 0..actors {
            let child = fleet.spawn(index)?;
            fleet.children.push(child);
        }
        let start = Instant::now();
        let supervised = supervise(&mut fleet, &counters, start_updates, args, &mut server).await;
        fleet.stop().await;
        let checkpoint = match supervised {
            Ok(Supervised::Done) => {
                let _ = stop_server.send(());
                server.await.context("learner task")??
            }
            Ok(Supervised::LearnerEnded(ended)) => {
                let error = match ended.context("learner task") {
                    Ok(Ok(_)) => anyhow::anyhow!("the learner stopped on its own"),
                    Ok(Err(error)) | Err(error) => error,
                };
                return Err(error.context("the learner stopped before training ended"));
            }
            Err(error) => {
                server.abort();
                return Err(error);
            }
        };
        eprintln!(
            "trained {} gradients in {} updates, {:.0} s ({} agent steps learned from, {} computed); final version {}",
            counters.pushes_applied.load(Ordering::Relaxed),
            counters.updates_applied.load(Ordering::Relaxed),
            start.elapsed().as_secs_f64(),
            counters.agent_steps.load(Ordering::Relaxed),
            counters.agent_steps_computed.load(Ordering::Relaxed),
            checkpoint.version
        );
        anyhow::Ok(checkpoint)
    })?;
    let held_out = HeldOut { run_dir: &args.run_dir, seed: args.eval_seed, episodes: args.eval_episodes };
    let summaries = final_evaluation(&config, trained, held_out, !args.learner.no_tensorboard)?;
    write_summaries(out, &summaries, args.json)?;
    Ok(summaries)
}

/// The `actor` binary: `--actor-bin`, or the one next to this binary.
fn actor_binary(args: &TrainArgs) -> Result<PathBuf> {
    let path = match &args.actor_bin {
        Some(path) => path.clone(),
        None => std::env::current_exe()?.with_file_name(format!("actor{}", std::env::consts::EXE_SUFFIX)),
    };
    if !path.is_file() {
        bail!("actor binary {} not found; build it (cargo build --release) or pass --actor-bin", path.display());
    }
    Ok(path)
}

/// The actor processes of a local run, each logging to `RUN_DIR/actor-N.log`.
struct Fleet<'a> {
    binary: PathBuf,
    /// The learner's `HOST:PORT`.
    address: String,
    args: &'a TrainArgs,
    children: Vec<Child>,
}

impl Fleet<'_> {
    /// Starts actor `index`, with a seed of its own drawn from `--seed`.
    fn spawn(&self, index: u32) -> Result<Child> {
        let log_path = self.args.run_dir.join(format!("actor-{index}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open {}", log_path.display()))?;
        let seed = server::order::actor_seed(self.args.learner.seed, index);
        let mut command = Command::new(&self.binary);
        command
            .arg("--learner")
            .arg(format!("http://{}", self.address))
            .arg("--id")
            .arg(format!("actor-{index}"))
            .arg("--seed")
            .arg(seed.to_string())
            .arg("--codec")
            .arg(self.args.learner.codec.codec.as_flag())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .kill_on_drop(true);
        command.spawn().with_context(|| format!("cannot start {}", self.binary.display()))
    }

    /// Starts again every actor that exited.
    fn restart_exited(&mut self) -> Result<()> {
        for index in 0..self.children.len() {
            if let Ok(Some(status)) = self.children[index].try_wait() {
                tracing::warn!(actor = index, %status, "actor exited; restarting it");
                self.children[index] = self.spawn(index as u32)?;
            }
        }
        Ok(())
    }

    /// SIGTERM to every actor, then waits for each to finish its rollout, killing those that take too long.
    async fn stop(&mut self) {
        for child in &self.children {
            if let Some(pid) = child.id() {
                let pid = nix::unistd::Pid::from_raw(pid as i32);
                let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
            }
        }
        for child in &mut self.children {
            if tokio::time::timeout(ACTOR_STOP_GRACE, child.wait()).await.is_err() {
                let _ = child.kill().await;
            }
        }
    }
}

/// The learner task of `train`: its final state, or why it failed.
type LearnerTask = tokio::task::JoinHandle<Result<Checkpoint>>;

/// How supervision ended.
enum Supervised {
    /// `--minutes` or `--updates` reached, or SIGINT/SIGTERM: the learner is to be stopped.
    Done,
    /// The learner ended by itself (its apply thread failed): how it ended.
    LearnerEnded(Result<Result<Checkpoint>, tokio::task::JoinError>),
}

/// Keeps the actors running and shows progress until `--minutes` or `--updates` is reached, or SIGINT/SIGTERM,
/// or the learner ends by itself (its apply thread failed), which no count of updates would show.
async fn supervise(
    fleet: &mut Fleet<'_>,
    counters: &Counters,
    start_updates: u64,
    args: &TrainArgs,
    learner: &mut LearnerTask,
) -> Result<Supervised> {
    let deadline = args.minutes.map(|m| Duration::from_secs_f64(m * 60.0));
    let mut progress = Progress::new(deadline.map(|d| d.as_secs()).or(args.updates));
    let start = Instant::now();
    let mut interrupted = std::pin::pin!(shutdown_signal());
    loop {
        tokio::select! {
            _ = tokio::time::sleep(TICK) => {}
            _ = &mut interrupted => break,
            ended = &mut *learner => {
                progress.finish();
                return Ok(Supervised::LearnerEnded(ended));
            }
        }
        let elapsed = start.elapsed();
        let done_updates = counters.pushes_applied.load(Ordering::Relaxed) - start_updates;
        fleet.restart_exited()?;
        progress.show(counters, elapsed, if deadline.is_some() { elapsed.as_secs() } else { done_updates });
        if deadline.is_some_and(|d| elapsed >= d) || args.updates.is_some_and(|u| done_updates >= u) {
            break;
        }
    }
    progress.finish();
    Ok(Supervised::Done)
}

/// Progress on stderr: a bar with the latest counters on a terminal, a line every 10 s otherwise.
struct Progress {
    bar: Option<ProgressBar>,
    mark: CaptureMark,
    last_shown: Instant,
}

impl Progress {
    /// A bar of `length` (seconds or updates) when stderr is a terminal.
    fn new(length: Option<u64>) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(length, ProgressDrawTarget::stderr());
            bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {msg}").expect("template"));
            bar
        });
        Self { bar, mark: CaptureMark::default(), last_shown: Instant::now() }
    }

    /// Moves the bar to `position` and refreshes what it says when it is due.
    fn show(&mut self, counters: &Counters, elapsed: Duration, position: u64) {
        let seconds = elapsed.as_secs_f64();
        match &self.bar {
            Some(bar) => {
                bar.set_position(position);
                if self.last_shown.elapsed() >= BAR_EVERY {
                    bar.set_message(progress_line(counters, seconds, &mut self.mark));
                    self.last_shown = Instant::now();
                }
            }
            None if self.last_shown.elapsed() >= LINE_EVERY => {
                eprintln!("[{seconds:>6.0}s] {}", progress_line(counters, seconds, &mut self.mark));
                self.last_shown = Instant::now();
            }
            None => {}
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// One line of progress from the counters.
fn progress_line(counters: &Counters, elapsed_s: f64, mark: &mut CaptureMark) -> String {
    let record = counters.record(elapsed_s, mark);
    let recent = record.recent_capture_pct.map_or_else(|| "-".to_owned(), |p| format!("{p:.1}%"));
    let vitals = record.vitals;
    let per_s = |count: u64| count as f64 / elapsed_s.max(1e-9);
    let wasted: u64 = record.dropped_by_reason.values().sum();
    let noise = vitals.noise_scale.map_or_else(|| "-".to_owned(), |b| format!("{b:.1}"));
    format!(
        "pushes used {} ({:.1}/s) in {} updates (batch {}, noise scale {noise}) | wasted {wasted} | env steps/s {:.0} computed, {:.0} learned | staleness {:.1} | capture {recent} | entropy {:.3} | |g| {:.2} | live g {:.2} | Σ {:.1}",
        record.pushes_applied,
        per_s(record.pushes_applied),
        record.updates,
        vitals.batch_size,
        per_s(record.agent_steps_computed),
        per_s(record.agent_steps),
        vitals.staleness,
        vitals.entropy,
        vitals.grad_norm,
        vitals.live_g_fraction,
        vitals.summed_feature_norm,
    )
}

/// Where a run's final evaluation goes and on which held-out seeds (`--eval-seed`, `--eval-episodes`).
pub(super) struct HeldOut<'a> {
    /// The run dir, for `eval.json` and the TensorBoard table.
    pub(super) run_dir: &'a Path,
    /// The first seed.
    pub(super) seed: u64,
    /// Episodes, one a seed.
    pub(super) episodes: u64,
}

/// The final policy against the baselines on the held-out seeds, written to `RUN_DIR/eval.json` and, with
/// `tensorboard`, as the final table in TensorBoard (a failure there is said and training's result kept).
pub(super) fn final_evaluation(
    config: &RunConfig,
    trained: Checkpoint,
    held_out: HeldOut<'_>,
    tensorboard: bool,
) -> Result<Vec<PolicySummary>> {
    let version = trained.version;
    let prior = PolicyPrior::of(&config.training);
    let policies = resolve_policies(&PolicyName::TABLE_1, Some(Arc::new(trained.params)), prior)?;
    let seeds = seed_range(held_out.seed, held_out.episodes, "--eval-seed + --eval-episodes")?;
    let summaries = evaluate_on_pool(&config.scenario, &policies, &seeds, None, None)?;
    write_json(&held_out.run_dir.join("eval.json"), &summaries)?;
    if tensorboard && let Err(error) = server::board::write_final_evaluation(held_out.run_dir, version, &summaries) {
        tracing::warn!(%error, "cannot write the final evaluation to TensorBoard");
    }
    Ok(summaries)
}

/// Writes `value` as pretty JSON to `path`.
fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(value)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

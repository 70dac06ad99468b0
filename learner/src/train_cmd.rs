//! `learner train`: the main job. A learner in this process and `--actors` actor processes on loopback, talking
//! real gRPC, for `--minutes` or `--updates`; then the final policy against the baselines on held-out seeds.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use tokio::process::{Child, Command};
use vsn_common::eval::PolicySummary;

use crate::eval_cmd::{RL_DETERMINISTIC, RL_STOCHASTIC, evaluate_on_pool, resolve_policies};
use crate::serve_cmd::{CodecArg, LearnerArgs};
use crate::server::{self, Counters};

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
    /// Train for this many applied updates.
    #[arg(long)]
    pub updates: Option<u64>,
    /// Actor processes; one per core by default.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub actors: Option<u32>,
    /// The learner.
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

fn spawn_actor(binary: &PathBuf, address: &str, index: u32, args: &TrainArgs) -> Result<Child> {
    let log_path = args.run_dir.join(format!("actor-{index}.log"));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let mut command = Command::new(binary);
    command
        .arg("--learner")
        .arg(format!("http://{address}"))
        .arg("--id")
        .arg(format!("actor-{index}"))
        .arg("--seed")
        .arg((args.learner.seed.wrapping_mul(1_000_003)).wrapping_add(u64::from(index) + 1).to_string())
        .arg("--codec")
        .arg(match args.learner.codec {
            CodecArg::F32 => "f32",
            CodecArg::Bf16 => "bf16",
        })
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .kill_on_drop(true);
    command.spawn().with_context(|| format!("cannot start {}", binary.display()))
}

fn terminate(child: &Child) {
    if let Some(pid) = child.id() {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGTERM);
    }
}

/// One line of progress from the counters.
fn progress_line(counters: &Counters, elapsed: f64, last: &mut (u64, u64)) -> String {
    let line = server::metrics_line(counters, elapsed, last);
    let updates = line["updates"].as_u64().unwrap_or(0);
    let steps = line["agent_steps"].as_u64().unwrap_or(0);
    let recent = line["recent_capture_pct"].as_f64().map_or_else(|| "-".to_owned(), |p| format!("{p:.1}%"));
    format!(
        "updates {updates} ({:.1}/s) | env steps/s {:.0} | staleness {} | capture {recent} | entropy {:.3} | |g| {:.2} | live g {:.2} | Σ {:.1}",
        updates as f64 / elapsed.max(1e-9),
        steps as f64 / elapsed.max(1e-9),
        line["staleness"],
        line["entropy"].as_f64().unwrap_or(0.0),
        line["grad_norm"].as_f64().unwrap_or(0.0),
        line["live_g_fraction"].as_f64().unwrap_or(0.0),
        line["summed_feature_norm"].as_f64().unwrap_or(0.0),
    )
}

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
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let final_checkpoint = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.context("cannot bind loopback")?;
        crate::serve_cmd::start_metrics(args.learner.metrics.as_deref()).await?;
        let address = listener.local_addr()?.to_string();
        let prepared = server::prepare(options)?;
        let counters = prepared.counters.clone();
        let start_updates = counters.updates_applied.load(Ordering::Relaxed);
        let (stop_server, server_stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(prepared.serve(listener, async move {
            let _ = server_stopped.await;
        }));
        tracing::info!(%address, actors, "learner up; starting actors");
        let mut children = Vec::new();
        for index in 0..actors {
            children.push(spawn_actor(&actor_bin, &address, index, args)?);
        }

        let deadline = args.minutes.map(|m| Duration::from_secs_f64(m * 60.0));
        let bar = if std::io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(
                deadline.map(|d| d.as_secs()).or(args.updates),
                ProgressDrawTarget::stderr(),
            );
            bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {msg}").expect("template"));
            Some(bar)
        } else {
            None
        };
        let start = Instant::now();
        let mut last = (0u64, 0u64);
        let mut last_print = Instant::now();
        let mut interrupted = std::pin::pin!(crate::serve_cmd::shutdown_signal());
        loop {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = &mut interrupted => break,
            }
            let elapsed = start.elapsed();
            let done_updates = counters.updates_applied.load(Ordering::Relaxed) - start_updates;
            for (index, child) in children.iter_mut().enumerate() {
                if let Ok(Some(status)) = child.try_wait() {
                    tracing::warn!(actor = index, %status, "actor exited; restarting it");
                    *child = spawn_actor(&actor_bin, &address, index as u32, args)?;
                }
            }
            if let Some(bar) = &bar {
                bar.set_position(if deadline.is_some() { elapsed.as_secs() } else { done_updates });
                if last_print.elapsed() >= Duration::from_secs(2) {
                    bar.set_message(progress_line(&counters, elapsed.as_secs_f64(), &mut last));
                    last_print = Instant::now();
                }
            } else if last_print.elapsed() >= Duration::from_secs(10) {
                eprintln!(
                    "[{:>6.0}s] {}",
                    elapsed.as_secs_f64(),
                    progress_line(&counters, elapsed.as_secs_f64(), &mut last)
                );
                last_print = Instant::now();
            }
            if deadline.is_some_and(|d| elapsed >= d) || args.updates.is_some_and(|u| done_updates >= u) {
                break;
            }
        }
        if let Some(bar) = &bar {
            bar.finish_and_clear();
        }
        for child in &children {
            terminate(child);
        }
        for child in &mut children {
            if tokio::time::timeout(Duration::from_secs(10), child.wait()).await.is_err() {
                let _ = child.kill().await;
            }
        }
        let _ = stop_server.send(());
        let checkpoint = server.await.context("learner task")??;
        let elapsed = start.elapsed().as_secs_f64();
        eprintln!(
            "trained {} updates in {elapsed:.0} s ({} agent steps); final version {}",
            checkpoint.updates,
            counters.agent_steps.load(Ordering::Relaxed),
            checkpoint.version
        );
        anyhow::Ok(checkpoint)
    })?;

    let names: Vec<String> = [RL_DETERMINISTIC, RL_STOCHASTIC, "random", "random-no-stay", "lawn-mower", "greedy"]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
    let policies = resolve_policies(&names, Some(Arc::new(final_checkpoint.params)))?;
    let last_seed = args.eval_seed.checked_add(args.eval_episodes - 1).context("--eval-seed overflows")?;
    let seeds: Vec<u64> = (args.eval_seed..=last_seed).collect();
    let summaries = evaluate_on_pool(&config.scenario, &policies, &seeds, None, None)?;
    let eval_path = args.run_dir.join("eval.json");
    std::fs::write(&eval_path, serde_json::to_string_pretty(&summaries)?)
        .with_context(|| format!("cannot write {}", eval_path.display()))?;
    crate::eval_cmd::write_summaries(out, &summaries, args.json)?;
    Ok(summaries)
}

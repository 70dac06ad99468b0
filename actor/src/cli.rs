//! The `actor` command line: parses the options, builds the actor's id and seed, starts a small runtime and the
//! signal handlers, and runs [`crate::run`] until SIGTERM, SIGINT or `--max-pushes`.

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Parser;
use vsn_runtime::cli::{ClientTlsArgs, CodecOption, LogOption, MetricsOption, shutdown_signal};

use crate::{ActorOptions, ActorSummary, run};

/// Runs simulators, computes A3C gradients and pushes them to a learner.
#[derive(Debug, Parser)]
#[command(name = "actor", version, about)]
pub struct Args {
    /// The learner's address, e.g. http://127.0.0.1:50051; or its host's relay (`learner relay`) and, after a
    /// comma, where to go while the relay is unreachable (another relay, or the learner itself).
    #[arg(long)]
    pub learner: String,
    /// Environments to simulate (the learner's envs_per_actor by default). Fewer make smaller, more frequent
    /// pushes (for many machines: BENCHMARKS.md "Time to target by machines"); the learner's schedules count
    /// each push's share of envs_per_actor.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=i64::from(vsn_common::config::MAX_ENVS_PER_ACTOR)))]
    pub envs: Option<u32>,
    /// This actor's name in the learner's logs; host name and process id by default.
    #[arg(long)]
    pub id: Option<String>,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub codec: CodecOption,
    /// Seed of episodes and action draws; random by default.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many pushes.
    #[arg(long)]
    pub max_pushes: Option<u64>,
    /// Pushes that may travel unanswered while the next rollout runs (0: wait for each answer first).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=8))]
    pub pushes_in_flight: u32,
    /// File holding the learner's shared secret (see `learner serve --token-file`).
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub metrics: MetricsOption,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub log: LogOption,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub tls: ClientTlsArgs,
}

/// This process's name when `--id` gives none: the host name and the process id. The host name matters in
/// containers, where every actor is pid 1.
fn default_id() -> String {
    let pid = std::process::id();
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    match host.trim() {
        "" => format!("actor-{pid}"),
        host => format!("{host}-{pid}"),
    }
}

/// A seed when `--seed` gives none: the clock and the process id, so that actors started together differ.
fn random_seed() -> u64 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    (nanos as u64) ^ (u64::from(std::process::id()) << 32)
}

impl Args {
    /// The actor's options: ids and seeds filled in, the token read.
    pub fn options(self) -> Result<ActorOptions> {
        let token = self.token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
        Ok(ActorOptions {
            learner: self.learner,
            actor_id: self.id.unwrap_or_else(default_id),
            envs: self.envs,
            codec: self.codec.codec.into(),
            seed: self.seed.unwrap_or_else(random_seed),
            max_pushes: self.max_pushes,
            pushes_in_flight: self.pushes_in_flight as usize,
            token,
            tls: self.tls.into(),
        })
    }
}

/// Runs the actor of `args` on a one-thread runtime until a signal or `--max-pushes`.
pub fn run_actor(args: Args) -> Result<ActorSummary> {
    let metrics = args.metrics.clone();
    let options = args.options()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the runtime")?;
    runtime.block_on(async {
        // Handlers first, then the work: a SIGTERM at any moment stops the actor cleanly.
        let signal = shutdown_signal();
        metrics.start().await?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        tokio::spawn(async move {
            signal.await;
            tracing::info!("stopping after the current rollout");
            flag.store(true, Ordering::Relaxed);
        });
        run(options, stop).await
    })
}

/// Parses the process arguments, runs the actor, and maps errors to a message and a non-zero exit code.
pub fn main() -> ExitCode {
    let args = Args::parse();
    args.log.init();
    let result = run_actor(args).map(|summary| {
        tracing::info!(
            applied = summary.applied,
            dropped = summary.dropped,
            connections = summary.connections,
            "actor stopped"
        );
    });
    vsn_runtime::cli::exit_code(result)
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    use super::*;

    #[test]
    fn the_options_parse_into_the_actor_options() {
        Args::command().debug_assert();
        let args = Args::try_parse_from([
            "actor",
            "--learner",
            "http://h:1",
            "--codec",
            "bf16",
            "--id",
            "a",
            "--seed",
            "7",
            "--metrics",
            "127.0.0.1:0",
        ])
        .unwrap();
        assert_eq!(args.metrics.metrics.as_deref(), Some("127.0.0.1:0"));
        let options = args.options().unwrap();
        assert_eq!((options.actor_id.as_str(), options.seed, options.codec), ("a", 7, vsn_proto::v1::Codec::Bf16Le));
        let refused = Args::try_parse_from(["actor", "--learner", "http://h:1", "--tls-cert", "c.pem"]).unwrap_err();
        assert!(refused.to_string().contains("--tls-key"), "{refused}");
    }
}

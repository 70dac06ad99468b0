//! The `actor` binary: `actor --learner http://ADDR [--envs N]`.

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{Parser, ValueEnum};
use vsn_actor::{ActorOptions, run};
use vsn_proto::v1::Codec;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CodecArg {
    F32,
    Bf16,
}

/// Runs simulators, computes A3C gradients and pushes them to a learner.
#[derive(Debug, Parser)]
#[command(name = "actor", version, about)]
struct Args {
    /// The learner's address, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    learner: String,
    /// Environments to simulate (the learner's envs_per_actor by default).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    envs: Option<u32>,
    /// This actor's name in the learner's logs; host name and process id by default.
    #[arg(long)]
    id: Option<String>,
    /// Codec of gradients and weights; must match the learner's.
    #[arg(long, value_enum, default_value = "f32")]
    codec: CodecArg,
    /// Seed of episodes and action draws; random by default.
    #[arg(long)]
    seed: Option<u64>,
    /// Stop after this many pushes.
    #[arg(long)]
    max_pushes: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let pid = std::process::id();
    let options = ActorOptions {
        learner: args.learner,
        actor_id: args.id.unwrap_or_else(|| format!("actor-{pid}")),
        envs: args.envs,
        codec: match args.codec {
            CodecArg::F32 => Codec::F32Le,
            CodecArg::Bf16 => Codec::Bf16Le,
        },
        seed: args.seed.unwrap_or_else(|| {
            let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
            (nanos as u64) ^ (u64::from(pid) << 32)
        }),
        max_pushes: args.max_pushes,
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build() {
        Ok(runtime) => runtime,
        Err(error) => {
            eprintln!("error: cannot start the runtime: {error}");
            return ExitCode::FAILURE;
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    let result = runtime.block_on(async {
        let flag = stop.clone();
        tokio::spawn(async move {
            use tokio::signal::unix::{SignalKind, signal};
            let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
            let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            tracing::info!("stopping after the current rollout");
            flag.store(true, Ordering::Relaxed);
        });
        run(options, stop.clone()).await
    });
    match result {
        Ok(summary) => {
            tracing::info!(applied = summary.applied, dropped = summary.dropped, "actor stopped");
            ExitCode::SUCCESS
        }
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

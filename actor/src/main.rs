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
    /// File holding the learner's shared secret (see `learner serve --token-file`).
    #[arg(long)]
    token_file: Option<std::path::PathBuf>,
    /// Serve Prometheus metrics over HTTP on this address (e.g. 127.0.0.1:9101; port 0 picks one).
    #[arg(long)]
    metrics: Option<String>,
    /// Log lines as text or as JSON objects (RUST_LOG filters them).
    #[arg(long, value_enum, default_value = "text")]
    log_format: LogFormatArg,
    /// TLS: PEM CA certificate of the learner's certificate (use an https:// address).
    #[arg(long)]
    tls_ca: Option<std::path::PathBuf>,
    /// Mutual TLS: this actor's PEM certificate.
    #[arg(long, requires = "tls_key", requires = "tls_ca")]
    tls_cert: Option<std::path::PathBuf>,
    /// Mutual TLS: this actor's PEM private key.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<std::path::PathBuf>,
    /// TLS: the name to verify in the learner's certificate, when not the address's host.
    #[arg(long)]
    tls_domain: Option<String>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LogFormatArg {
    Text,
    Json,
}

fn main() -> ExitCode {
    let args = Args::parse();
    vsn_common::telemetry::init_logging(match args.log_format {
        LogFormatArg::Text => vsn_common::telemetry::LogFormat::Text,
        LogFormatArg::Json => vsn_common::telemetry::LogFormat::Json,
    });
    let token = match args.token_file.as_deref().map(vsn_proto::transport::read_token).transpose() {
        Ok(token) => token,
        Err(error) => {
            eprintln!("error: {error:#}");
            return ExitCode::FAILURE;
        }
    };
    let pid = std::process::id();
    let options = ActorOptions {
        learner: args.learner,
        // The host name matters in containers, where every actor is pid 1.
        actor_id: args.id.unwrap_or_else(|| {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
            match host.trim() {
                "" => format!("actor-{pid}"),
                host => format!("{host}-{pid}"),
            }
        }),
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
        token,
        tls: vsn_proto::transport::ClientTlsFiles {
            ca: args.tls_ca,
            cert: args.tls_cert,
            key: args.tls_key,
            domain: args.tls_domain,
        },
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
        // Handlers first, then the work: a SIGTERM at any moment stops the actor cleanly.
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
        let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
        if let Some(address) = &args.metrics {
            // On stdout, so that a parent process can learn the port when asked for port 0.
            println!("metrics on {}", vsn_common::telemetry::start_metrics_endpoint(address).await?);
        }
        let flag = stop.clone();
        tokio::spawn(async move {
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            tracing::info!("stopping after the current rollout");
            flag.store(true, Ordering::Relaxed);
        });
        run(options, stop.clone()).await
    });
    match result {
        Ok(summary) => {
            tracing::info!(
                applied = summary.applied,
                dropped = summary.dropped,
                connections = summary.connections,
                "actor stopped"
            );
            ExitCode::SUCCESS
        }
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

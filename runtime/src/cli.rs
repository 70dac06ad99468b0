//! Command-line options and process plumbing that the `learner` and `actor` binaries share: the codec, the log
//! format, the metrics listener, the client TLS files and the shutdown signal. Each option is defined once here,
//! as a small `Args` struct that both command lines flatten in.

use std::path::PathBuf;

use crate::telemetry::{self, LogFormat, TelemetryError};
use clap::{Args, ValueEnum};

use vsn_proto::transport::ClientTlsFiles;
use vsn_proto::v1::Codec;

/// The codec of gradients and weights, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CodecArg {
    /// Little-endian f32.
    F32,
    /// bfloat16, half the bytes.
    Bf16,
}

impl CodecArg {
    /// The value as the command line spells it, for starting another process with the same codec.
    pub fn as_flag(self) -> &'static str {
        match self {
            CodecArg::F32 => "f32",
            CodecArg::Bf16 => "bf16",
        }
    }
}

impl From<CodecArg> for Codec {
    fn from(value: CodecArg) -> Self {
        match value {
            CodecArg::F32 => Codec::F32Le,
            CodecArg::Bf16 => Codec::Bf16Le,
        }
    }
}

/// The log format, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormatArg {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

impl From<LogFormatArg> for LogFormat {
    fn from(value: LogFormatArg) -> Self {
        match value {
            LogFormatArg::Text => LogFormat::Text,
            LogFormatArg::Json => LogFormat::Json,
        }
    }
}

/// `--codec`: how gradients and weights travel. Field names are the flags' (clap's argument ids), so that no two
/// flattened options clash.
#[derive(Debug, Clone, Copy, Args)]
pub struct CodecOption {
    /// Codec of gradients and weights; a learner and its actors must use the same.
    #[arg(long, value_enum, default_value = "f32")]
    pub codec: CodecArg,
}

/// `--log-format`, for every subcommand.
#[derive(Debug, Clone, Copy, Args)]
pub struct LogOption {
    /// Log lines as text or as JSON objects (RUST_LOG filters them).
    #[arg(long, value_enum, global = true, default_value = "text")]
    pub log_format: LogFormatArg,
}

impl LogOption {
    /// Starts logging to stderr in this format.
    pub fn init(self) {
        telemetry::init_logging(self.log_format.into());
    }
}

/// `--metrics`: the Prometheus endpoint.
#[derive(Debug, Clone, Default, Args)]
pub struct MetricsOption {
    /// Serve Prometheus metrics over HTTP on this address (e.g. 127.0.0.1:9100; port 0 picks one).
    #[arg(long)]
    pub metrics: Option<String>,
}

impl MetricsOption {
    /// Starts the endpoint, if asked for, and prints `metrics on ADDR` on stdout, so that a parent process learns
    /// the port it got when it asked for port 0.
    pub async fn start(&self) -> Result<(), TelemetryError> {
        if let Some(address) = &self.metrics {
            let bound = telemetry::start_metrics_endpoint(address).await?;
            println!("metrics on {bound}");
        }
        Ok(())
    }
}

/// The TLS options of a client of the learner (an actor, `learner health`).
#[derive(Debug, Clone, Default, Args)]
pub struct ClientTlsArgs {
    /// TLS: PEM CA certificate of the learner's certificate (use an https:// address).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Mutual TLS: this client's PEM certificate.
    #[arg(long, requires = "tls_key", requires = "tls_ca")]
    pub tls_cert: Option<PathBuf>,
    /// Mutual TLS: this client's PEM private key.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// TLS: the name to verify in the learner's certificate, when not the address's host.
    #[arg(long)]
    pub tls_domain: Option<String>,
}

impl From<ClientTlsArgs> for ClientTlsFiles {
    fn from(args: ClientTlsArgs) -> Self {
        ClientTlsFiles { ca: args.tls_ca, cert: args.tls_cert, key: args.tls_key, domain: args.tls_domain }
    }
}

/// A future that completes on SIGINT or SIGTERM. The handlers are installed when this is called, not when the
/// future is first polled, so that a signal that comes right after startup is not the default one that kills.
///
/// # Panics
/// Outside a tokio runtime, or when the handlers cannot be installed.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
    async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
            _ = int.recv() => tracing::info!("SIGINT: shutting down"),
        }
    }
}

/// The exit status of a command's `result`: success, or the error printed to stderr as `error: …` (with its
/// chain of causes, as anyhow's alternate form gives it) and a failure status. Both binaries end this way.
pub fn exit_code<E: std::fmt::Display>(result: Result<(), E>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

//! `learner relay`: a relay for the actors of one host (see `relay`): they push to it, it sends the learner one
//! sum of their gradients per batch and hands them the weights of its reply.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use vsn_runtime::cli::{ClientTlsArgs, CodecOption, MetricsOption, shutdown_signal};

use crate::relay::{self, RelayOptions, SumRule};
use crate::server::{AggregationRule, PushLimits};

/// Options of `learner relay`.
#[derive(Debug, Args)]
pub struct RelayArgs {
    /// The learner's address, e.g. http://learner:50051.
    #[arg(long)]
    pub learner: String,
    /// Address the host's actors connect to; 127.0.0.1 unless asked otherwise.
    #[arg(long, default_value = "127.0.0.1:50052")]
    pub listen: String,
    /// The relay's own id at the learner, unique among its relays (the learner takes one push an id a batch);
    /// `relay-`, the host name and the process id by default.
    #[arg(long)]
    pub id: Option<String>,
    /// File holding the actors' shared secret: required of the actors that connect to this relay.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// File holding the relays' credential (the learner's --relay-token-file), sent to the learner in place of
    /// the actors' token: only it lets the relay send sums. Give it to relays only, never to actors.
    #[arg(long)]
    pub relay_token_file: PathBuf,
    /// The local address of the connection to the learner, on a host of several (the learner tells relays apart
    /// by their address, or their client certificate).
    #[arg(long)]
    pub upstream_address: Option<std::net::IpAddr>,
    /// PEM certificate (chain) of the relay: serve TLS to the actors (they connect to https://…).
    #[arg(long, requires = "serve_tls_key")]
    pub serve_tls_cert: Option<PathBuf>,
    /// PEM private key of --serve-tls-cert.
    #[arg(long, requires = "serve_tls_cert")]
    pub serve_tls_key: Option<PathBuf>,
    /// PEM CA certificate: require actor certificates it signed (mutual TLS).
    #[arg(long, requires = "serve_tls_cert")]
    pub serve_tls_client_ca: Option<PathBuf>,
    /// The staleness the learner's batches aim at (its --target-staleness): a sum gathers ⌈2k / (s + 1)⌉
    /// gradients for the relay's k actors that push.
    #[arg(long, default_value_t = AggregationRule::default().target_staleness)]
    pub target_staleness: u64,
    /// The longest a sum's first gradient waits for the others, in milliseconds.
    #[arg(long, default_value_t = SumRule::default().max_wait.as_millis() as u64)]
    pub max_sum_wait_ms: u64,
    /// Sums that may travel to the learner unanswered at once.
    #[arg(long, default_value_t = SumRule::default().in_flight as u32, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub sums_in_flight: u32,
    /// Milliseconds every sum waits for its gradients (unless it reaches its target first), instead of the
    /// deadline from the recent push rate.
    #[arg(long)]
    pub sum_wait_ms: Option<u64>,
    /// Pushes per second one actor id may make (0: no limit), as `learner serve`'s.
    #[arg(long, default_value_t = PushLimits::default().max_push_rate)]
    pub max_push_rate: f64,
    /// Gradients with a global norm above this are refused (0: no limit), as `learner serve`'s.
    #[arg(long, default_value_t = PushLimits::default().refuse_norm_above)]
    pub refuse_norm_above: f64,
    /// Pushes per second from one client (0: no limit), as `learner serve`'s.
    #[arg(long, default_value_t = PushLimits::default().max_host_push_rate)]
    pub max_host_push_rate: f64,
    /// Weight messages per second to one client (0: no limit), as `learner serve`'s.
    #[arg(long, default_value_t = PushLimits::default().max_host_weights_rate)]
    pub max_host_weights_rate: f64,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub codec: CodecOption,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub metrics: MetricsOption,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub learner_tls: ClientTlsArgs,
}

/// This relay's id: `relay-`, the host name (in a container, the pod's) and the process id, so that relays of
/// one host (or of containers that all run as pid 1) differ.
fn default_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let pid = std::process::id();
    match host.trim() {
        "" => format!("relay-{pid}"),
        host => format!("relay-{host}-{pid}"),
    }
}

/// Runs `learner relay` until SIGTERM or SIGINT.
pub fn run(args: &RelayArgs) -> Result<()> {
    let token = args.token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
    let relay_token = vsn_proto::transport::read_token(&args.relay_token_file)?;
    anyhow::ensure!(
        token.as_deref() != Some(relay_token.as_str()),
        "the relay token is the actors' token: the relay's credential must be its own (`learner token --out relay-token`)"
    );
    let tls = match (&args.serve_tls_cert, &args.serve_tls_key) {
        (Some(cert), Some(key)) => {
            Some(vsn_proto::transport::server_tls(cert, key, args.serve_tls_client_ca.as_deref())?)
        }
        _ => None,
    };
    anyhow::ensure!(args.max_sum_wait_ms > 0, "--max-sum-wait-ms must be positive");
    let options = RelayOptions {
        learner: args.learner.clone(),
        relay_id: args.id.clone().unwrap_or_else(default_id),
        codec: args.codec.codec.into(),
        token,
        relay_token,
        upstream_address: args.upstream_address,
        tls,
        learner_tls: args.learner_tls.clone().into(),
        limits: PushLimits {
            max_push_rate: args.max_push_rate,
            refuse_norm_above: args.refuse_norm_above,
            max_host_push_rate: args.max_host_push_rate,
            max_host_weights_rate: args.max_host_weights_rate,
        },
        sum: SumRule {
            target_staleness: args.target_staleness,
            max_wait: Duration::from_millis(args.max_sum_wait_ms),
            fixed_wait: args.sum_wait_ms.map(Duration::from_millis),
            in_flight: args.sums_in_flight as usize,
        },
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        let shutdown = shutdown_signal();
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let address = listener.local_addr()?;
        args.metrics.start().await?;
        // One line on stdout, so that a parent process can learn the port when listening on port 0.
        println!("listening on {address}");
        tracing::info!(%address, learner = %options.learner, id = %options.relay_id, "relay starting");
        relay::run(listener, options, shutdown).await?;
        tracing::info!("relay stopped");
        Ok(())
    })
}

//! `learner serve`: the learner alone, for actors on any host.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vsn_runtime::cli::shutdown_signal;

use super::learner_args::LearnerArgs;
use crate::server;

/// Options of `learner serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on; 127.0.0.1 unless asked otherwise.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Run dir for the config, checkpoints and metrics.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// File holding a shared secret; every Learner RPC must then carry it as `authorization: Bearer TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// File holding the relays' credential (made by `learner token`, given only to relays, never to actors): only
    /// a client carrying it may push a relay's sum of its actors' gradients. Without it no relayed sum is taken.
    #[arg(long)]
    pub relay_token_file: Option<PathBuf>,
    /// PEM certificate (chain) of the learner: serve TLS (actors then connect to https://…).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate: require client certificates it signed (mutual TLS).
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Actor slots of a --reproducible run: exactly this many actors take part.
    #[arg(long, requires = "reproducible", value_parser = clap::value_parser!(u32).range(1..))]
    pub actors: Option<u32>,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub learner: LearnerArgs,
}

/// Runs `learner serve`.
pub fn run(args: &ServeArgs) -> Result<()> {
    let config = args.learner.run_config(&args.run_dir)?;
    let token = args.token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
    let mut options = args.learner.serve_options(&args.run_dir, config, token);
    options.relay_token = args.relay_token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
    if args.learner.reproducible {
        let Some(slots) = args.actors else {
            anyhow::bail!("--reproducible needs --actors N: the number of actor slots in the fixed order");
        };
        options.reproducible = Some(server::Reproducible { slots, updates: None });
    }
    if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
        options.tls = Some(vsn_proto::transport::server_tls(cert, key, args.tls_client_ca.as_deref())?);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let address = listener.local_addr()?;
        args.learner.metrics.start().await?;
        let learner = server::prepare(options)?;
        let shutdown = shutdown_signal();
        // One line on stdout, so that a parent process can learn the port when listening on port 0.
        println!("listening on {address}");
        tracing::info!(%address, "learner serving");
        let last = learner.serve(listener, shutdown).await?;
        tracing::info!(version = last.version, "learner stopped");
        Ok(())
    })
}

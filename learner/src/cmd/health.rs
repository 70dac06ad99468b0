//! `learner health`: one gRPC health check, for container health checks in images without a shell.
//!
//! Docker's `HEALTHCHECK` runs a command inside the container; a `FROM scratch` image has no `grpc_health_probe`
//! and no shell, so the learner binary asks its own health service. Kubernetes uses its native gRPC probe instead.

use std::io::Write;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use vsn_proto::cli::ClientTlsArgs;

/// Options of `learner health`.
#[derive(Debug, Args)]
pub struct HealthArgs {
    /// The learner, e.g. http://127.0.0.1:50051.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub address: String,
    /// The service to ask about; empty for the whole server.
    #[arg(long, default_value = crate::server::LEARNER_SERVICE)]
    pub service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
    /// TLS to the learner.
    #[command(flatten)]
    pub tls: ClientTlsArgs,
}

/// Checks once; prints the status and fails unless it is SERVING.
pub fn run(args: &HealthArgs, out: &mut impl Write) -> Result<()> {
    anyhow::ensure!(args.timeout_s > 0.0, "--timeout-s must be positive, got {}", args.timeout_s);
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let status = runtime.block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(args.address.clone())
            .with_context(|| format!("invalid --address {:?}", args.address))?
            .connect_timeout(timeout)
            .timeout(timeout);
        let endpoint = match vsn_proto::transport::client_tls(&args.tls.clone().into())? {
            Some(tls) => endpoint.tls_config(tls).context("invalid TLS settings")?,
            None => endpoint,
        };
        let channel =
            endpoint.connect().await.with_context(|| format!("cannot connect to the learner at {}", args.address))?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest { service: args.service.clone() })
            .await
            .with_context(|| format!("health check of {:?} failed", args.service))?;
        anyhow::Ok(reply.into_inner().status())
    })?;
    writeln!(out, "{}", status.as_str_name())?;
    if status != ServingStatus::Serving {
        bail!("the learner at {} is {}", args.address, status.as_str_name());
    }
    Ok(())
}

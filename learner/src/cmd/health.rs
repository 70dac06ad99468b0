//! `learner health`: one gRPC health check, for container health checks in images without a shell.
//!
//! Docker's `HEALTHCHECK` runs a command inside the container; a `FROM scratch` image has no `grpc_health_probe`
//! and no shell, so the learner binary asks its own health service. Kubernetes uses its native gRPC probe instead.
//! It then asks the learner's `Status` (with `--token-file` where the learner wants one) for what health alone
//! cannot say: a reproducible run waiting for slots whose actors have not pushed.

use std::io::Write;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use vsn_proto::v1::StatusRequest;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_runtime::cli::ClientTlsArgs;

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
    /// File holding the learner's shared secret, for its `Status` (the health service itself needs none).
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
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
        let reply = HealthClient::new(channel.clone())
            .check(HealthCheckRequest { service: args.service.clone() })
            .await
            .with_context(|| format!("health check of {:?} failed", args.service))?;
        let token = args.token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
        let mut learner = LearnerClient::with_interceptor(channel, move |mut request: tonic::Request<()>| {
            if let Some(token) = &token {
                let value = format!("Bearer {token}").parse().map_err(|_| tonic::Status::internal("token"))?;
                request.metadata_mut().insert("authorization", value);
            }
            Ok(request)
        });
        // What health cannot say; a learner that refuses `Status` (a token needed) or predates it says nothing.
        let status = learner.status(StatusRequest {}).await.ok().map(tonic::Response::into_inner);
        anyhow::Ok((reply.into_inner().status(), status))
    })?;
    let (status, details) = status;
    writeln!(out, "{}", status.as_str_name())?;
    if let Some(details) = details.filter(|d| !d.missing_slots.is_empty()) {
        writeln!(
            out,
            "reproducible run waiting {:.0} s for the pushes of slots {:?}: each round needs every slot's push",
            details.missing_slots_s, details.missing_slots
        )?;
    }
    if status != ServingStatus::Serving {
        bail!("the learner at {} is {}", args.address, status.as_str_name());
    }
    Ok(())
}

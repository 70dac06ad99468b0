//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! # Layout
//! - [`run`]: connect (with backoff), register, hold a presence stream, fetch the newest weights, then loop: run a
//!   rollout, push its gradient, take the newest weights from the reply. The push travels while the next rollout
//!   runs (at most `pushes_in_flight` of them at once). Whenever the learner goes away the loop reconnects; the
//!   simulators keep their episodes across reconnects.
//!   `client` holds the connection's pieces (token, backoff, presence, weights), `push` the push loop.
//! - [`cli`]: the `actor` command line and process set-up (ids, seeds, runtime, signals); `main.rs` only calls it.
//!
//! The rollouts run on one blocking thread (burn's flex backend single-threaded: one actor process per core is
//! what scales), the gRPC client on a small tokio runtime.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tonic::transport::Endpoint;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::A3cWorker;
use vsn_common::config::TrainingConfig;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::{Codec, GradientPush, RegisterRequest};

pub mod cli;
mod client;
mod push;

pub use client::Client;
use client::{VersionedWeights, connect, fetch_weights, hold_presence, is_transient};
use push::{Connection, PushIdentity, PushOutcome, push_loop};
pub use vsn_proto::transport::AuthToken;

/// How an actor runs.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The learner's URI, e.g. `http://127.0.0.1:50051`, or several, comma-separated: a relay first, then
    /// where to go while it is unreachable (another relay, the learner). Each connection tries them in order.
    pub learner: String,
    /// This actor's name in the learner's logs.
    pub actor_id: String,
    /// Environments to simulate; the learner's `envs_per_actor` when `None`.
    pub envs: Option<u32>,
    /// Codec of gradients and weights.
    pub codec: Codec,
    /// Seed of the episodes and action draws.
    pub seed: u64,
    /// Stop after this many pushes (for tests and benchmarks).
    pub max_pushes: Option<u64>,
    /// Pushes that may still be travelling to the learner, unanswered, while the next rollout runs; 0 waits for
    /// each answer before the next rollout. Each one in flight makes the next rollout start from weights one push
    /// older, so staleness stays bounded by it.
    pub pushes_in_flight: usize,
    /// The learner's shared secret, sent as `authorization: Bearer TOKEN` on every call.
    pub token: Option<String>,
    /// TLS files; plain HTTP/2 when no CA is given.
    pub tls: vsn_proto::transport::ClientTlsFiles,
}

/// What an actor did before it stopped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ActorSummary {
    /// Gradients the learner applied.
    pub applied: u64,
    /// Gradients the learner dropped as stale.
    pub dropped: u64,
    /// Times the actor connected to the learner.
    pub connections: u64,
}

/// Runs the actor until `stop` is set (SIGTERM in the binary) or `max_pushes` is reached.
///
/// Weights come with the replies to the actor's own pushes (and from `GetWeights` after connecting or a refused
/// push), so the learner sends one weight message per push however many actors there are; a presence-only
/// stream marks the actor as connected. Refusals that retrying cannot fix (a fingerprint mismatch at
/// registration, a wrong token) end the actor with an error; a gradient refused is lost and the actor goes on; an absent or restarting learner is waited for. A
/// gradient whose push failed because the connection broke is sent again after reconnecting, so that the
/// learner, not the actor, decides whether it is too stale to apply. Up to `pushes_in_flight` pushes travel
/// while the next rollout runs, which starts from the newest weights answered so far; on a stop every push sent
/// is answered (or found undeliverable) before `run` returns.
pub async fn run(options: ActorOptions, stop: Arc<AtomicBool>) -> Result<ActorSummary> {
    let tls = vsn_proto::transport::client_tls(&options.tls)?;
    let mut endpoints = Vec::new();
    for address in options.learner.split(',').map(str::trim).filter(|address| !address.is_empty()) {
        let endpoint = Endpoint::from_shared(address.to_owned())
            .with_context(|| format!("invalid learner address {address:?}"))?
            .connect_timeout(Duration::from_secs(2));
        let endpoint = vsn_proto::transport::tune(endpoint);
        endpoints.push(match &tls {
            Some(tls) => endpoint.tls_config(tls.clone()).context("invalid TLS settings")?,
            None => endpoint,
        });
    }
    if endpoints.is_empty() {
        bail!("no learner address in {:?}", options.learner);
    }
    let auth =
        AuthToken::new(options.token.as_deref()).context("the token holds characters not allowed in gRPC metadata")?;
    let mut identity = PushIdentity::new();
    let mut summary = ActorSummary::default();
    let mut worker: Option<A3cWorker> = None;
    let mut pending: Vec<GradientPush> = Vec::new();
    let mut held: Option<Arc<VersionedWeights>> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(mut client) = connect(&endpoints, &auth, &stop).await else { break };
        let register = RegisterRequest {
            actor_id: options.actor_id.clone(),
            fingerprint: Some(fingerprint(options.codec)),
            session: identity.session().to_vec().into(),
        };
        let reply = match client.register(register).await {
            Ok(reply) => reply.into_inner(),
            Err(status) if is_transient(&status) => {
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
            Err(status) => bail!("the learner refused registration: {}", status.message()),
        };
        summary.connections += 1;
        metrics::counter!("vsn_actor_connections_total").increment(1);
        let before = pending.len();
        // The learner restarted (from a checkpoint older than the weights these gradients came from, or at all):
        // those weights are not the learner's any more, and the gradients mean nothing to it. Gradients without
        // a lineage (from a learner of an earlier build) are kept when their version can still be the learner's.
        let lineage = reply.lineage.clone();
        pending
            .retain(|push| push.base_version <= reply.version && (push.lineage.is_empty() || push.lineage == lineage));
        if pending.len() < before {
            tracing::info!(
                learner_version = reply.version,
                dropped = before - pending.len(),
                "the learner restarted; gradients computed from its earlier weights dropped"
            );
        }
        tracing::info!(actor = %options.actor_id, version = reply.version, "registered with the learner");
        if worker.is_none() {
            let scenario = ScenarioConfig::from_toml_str(&reply.scenario_toml).context("the learner's scenario")?;
            let mut training =
                TrainingConfig::from_toml_str(&reply.training_toml).context("the learner's training settings")?;
            let seed = match &reply.reproducible {
                // A reproducible run: the slot's seed and the learner's environment count, whatever this process
                // was told, so that which process took which slot makes no difference.
                Some(slot) => {
                    if options.envs.is_some() {
                        tracing::warn!("--envs is ignored in a reproducible run: every slot simulates envs_per_actor");
                    }
                    tracing::info!(
                        slot = slot.slot,
                        slots = slot.slots,
                        "reproducible run: pushes wait for their turn"
                    );
                    slot.seed
                }
                None => {
                    if let Some(envs) = options.envs {
                        training.envs_per_actor = envs;
                    }
                    options.seed
                }
            };
            worker = Some(A3cWorker::new(scenario, training, seed));
        }
        if held.as_ref().is_some_and(|weights| weights.lineage != reply.lineage) {
            // Weights of an earlier learner start: the same version number may hold other parameters now.
            held = None;
        }
        let presence = tokio::spawn(hold_presence(client.clone(), options.actor_id.clone(), options.codec));
        let weights = match fetch_weights(&mut client, &options.actor_id, options.codec, held.as_ref()).await? {
            Ok(weights) => weights,
            Err(status) if is_transient(&status) => {
                presence.abort();
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
            Err(status) => bail!("the learner refused to send weights: {}", status.message()),
        };
        metrics::gauge!("vsn_actor_connected").set(1.0);
        // In a reproducible run each rollout starts from the weights of the answer to the push before it.
        let pushes_in_flight = if reply.reproducible.is_some() { 0 } else { options.pushes_in_flight };
        let mut connection = Connection { client, presence, weights, pushes_in_flight };
        let outcome =
            push_loop(&options, &mut worker, &mut connection, &stop, &mut summary, &mut pending, &mut identity).await;
        metrics::gauge!("vsn_actor_connected").set(0.0);
        connection.presence.abort();
        held = Some(connection.weights);
        match outcome {
            Ok(PushOutcome::Done) => break,
            Ok(PushOutcome::Reconnect) => continue,
            Err(error) => return Err(error),
        }
    }
    Ok(summary)
}

//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! # Layout
//! - [`run`]: connect (with backoff), register, subscribe to weights, then loop: take the latest weights, run a
//!   rollout, push its gradient. Whenever the learner goes away the loop reconnects; the simulators keep their
//!   episodes across reconnects.
//! - [`proto_stats`]: the one place where `common`'s rollout statistics become the wire type.
//!
//! The rollouts run on one blocking thread (burn's flex backend single-threaded: one actor process per core is
//! what scales), the gRPC client on a small tokio runtime.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tokio::sync::watch;
use tonic::Code;
use tonic::transport::{Channel, Endpoint};
use vsn_common::ScenarioConfig;
use vsn_common::a3c::{A3cWorker, RolloutStats};
use vsn_common::model::{ARCHITECTURE, PARAMETER_COUNT};
use vsn_common::training::TrainingConfig;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush, ModelFingerprint, RegisterRequest, SubscribeRequest};

/// How an actor runs.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The learner's URI, e.g. `http://127.0.0.1:50051`.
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

/// The wire form of rollout statistics.
pub fn proto_stats(stats: &RolloutStats) -> vsn_proto::v1::RolloutStats {
    vsn_proto::v1::RolloutStats {
        agent_steps: stats.agent_steps,
        episodes: stats.episodes,
        captured: stats.captured,
        appeared: stats.appeared,
        entropy: stats.entropy,
        grad_norm: 0.0,
        live_g_fraction: stats.live_g_fraction,
        summed_feature_norm: stats.summed_feature_norm,
        value_loss: stats.value_loss,
    }
}

fn fingerprint(codec: Codec) -> ModelFingerprint {
    ModelFingerprint {
        architecture: ARCHITECTURE.to_owned(),
        parameter_count: PARAMETER_COUNT as u64,
        codec: codec as i32,
    }
}

/// Statuses that mean "the learner is not there right now", as opposed to "the learner refused this".
fn is_transient(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded | Code::Aborted
    )
}

/// The latest weights received: (version, flat parameters).
type Latest = Option<Arc<(u64, Vec<f32>)>>;

async fn connect(endpoint: &Endpoint, stop: &AtomicBool) -> Option<LearnerClient<Channel>> {
    let mut delay = Duration::from_millis(100);
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        match endpoint.connect().await {
            Ok(channel) => {
                return Some(
                    LearnerClient::new(channel)
                        .max_decoding_message_size(MAX_MESSAGE_BYTES)
                        .max_encoding_message_size(MAX_MESSAGE_BYTES),
                );
            }
            Err(error) => {
                tracing::info!(%error, retry_in_ms = delay.as_millis() as u64, "learner unreachable");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
}

/// Forwards the weight stream into `latest` until it ends.
async fn follow_weights(
    mut client: LearnerClient<Channel>,
    actor_id: String,
    codec: Codec,
    latest: watch::Sender<Latest>,
) {
    let request = SubscribeRequest { actor_id, codec: codec as i32 };
    let mut stream = match client.subscribe_weights(request).await {
        Ok(response) => response.into_inner(),
        Err(status) => {
            tracing::warn!(%status, "weight subscription failed");
            return;
        }
    };
    loop {
        match stream.message().await {
            Ok(Some(weights)) => match codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT) {
                Ok(params) => {
                    latest.send_replace(Some(Arc::new((weights.version, params))));
                }
                Err(error) => tracing::warn!(%error, "weights refused"),
            },
            Ok(None) => break,
            Err(status) => {
                tracing::info!(%status, "weight stream broke");
                break;
            }
        }
    }
}

/// Runs the actor until `stop` is set (SIGTERM in the binary) or `max_pushes` is reached.
///
/// Refusals that retrying cannot fix (a fingerprint mismatch, an invalid gradient) end the actor with an error;
/// an absent or restarting learner is waited for.
pub async fn run(options: ActorOptions, stop: Arc<AtomicBool>) -> Result<ActorSummary> {
    let endpoint = Endpoint::from_shared(options.learner.clone())
        .with_context(|| format!("invalid learner address {:?}", options.learner))?
        .connect_timeout(Duration::from_secs(2));
    let endpoint = vsn_proto::transport::tune(endpoint);
    let mut summary = ActorSummary::default();
    let mut worker: Option<A3cWorker> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(mut client) = connect(&endpoint, &stop).await else { break };
        let register =
            RegisterRequest { actor_id: options.actor_id.clone(), fingerprint: Some(fingerprint(options.codec)) };
        let reply = match client.register(register).await {
            Ok(reply) => reply.into_inner(),
            Err(status) if is_transient(&status) => {
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
            Err(status) => bail!("the learner refused registration: {}", status.message()),
        };
        summary.connections += 1;
        tracing::info!(actor = %options.actor_id, version = reply.version, "registered with the learner");
        if worker.is_none() {
            let scenario = ScenarioConfig::from_toml_str(&reply.scenario_toml).context("the learner's scenario")?;
            let mut training: TrainingConfig =
                toml::from_str(&reply.training_toml).context("the learner's training settings")?;
            if let Some(envs) = options.envs {
                training.envs_per_actor = envs;
            }
            training.validate()?;
            worker = Some(A3cWorker::new(scenario, training, options.seed));
        }
        let (latest_tx, mut latest) = watch::channel::<Latest>(None);
        let follower = tokio::spawn(follow_weights(client.clone(), options.actor_id.clone(), options.codec, latest_tx));

        // Wait for the first weights of this connection.
        let first = tokio::select! {
            changed = latest.wait_for(Option::is_some) => changed.is_ok(),
            _ = tokio::time::sleep(Duration::from_secs(10)) => false,
        };
        if !first {
            follower.abort();
            continue;
        }

        let outcome = push_loop(&options, &mut worker, &mut client, &mut latest, &stop, &mut summary).await;
        follower.abort();
        match outcome {
            Ok(PushOutcome::Done) => break,
            Ok(PushOutcome::Reconnect) => continue,
            Err(error) => return Err(error),
        }
    }
    Ok(summary)
}

enum PushOutcome {
    Done,
    Reconnect,
}

async fn push_loop(
    options: &ActorOptions,
    worker_slot: &mut Option<A3cWorker>,
    client: &mut LearnerClient<Channel>,
    latest: &mut watch::Receiver<Latest>,
    stop: &AtomicBool,
    summary: &mut ActorSummary,
) -> Result<PushOutcome> {
    let mut loaded_version = None;
    loop {
        if stop.load(Ordering::Relaxed) || options.max_pushes.is_some_and(|m| summary.applied + summary.dropped >= m) {
            return Ok(PushOutcome::Done);
        }
        let weights = latest.borrow_and_update().clone().expect("weights arrived before the loop");
        let mut worker = worker_slot.take().expect("the worker exists");
        let version = weights.0;
        // The rollout is CPU work: run it off the async threads.
        let (worker, result) = tokio::task::spawn_blocking(move || {
            if loaded_version != Some(version) {
                worker_set(&mut worker, &weights.1);
            }
            let result = worker.rollout();
            (worker, result)
        })
        .await
        .context("the rollout thread panicked")?;
        *worker_slot = Some(worker);
        loaded_version = Some(version);
        let push = GradientPush {
            actor_id: options.actor_id.clone(),
            fingerprint: Some(fingerprint(options.codec)),
            base_version: version,
            gradient: codec::encode(&result.gradient, options.codec).into(),
            stats: Some(proto_stats(&result.stats)),
        };
        match client.push_gradients(push).await {
            Ok(reply) => {
                if reply.into_inner().applied {
                    summary.applied += 1;
                } else {
                    summary.dropped += 1;
                }
            }
            Err(status) if is_transient(&status) => {
                tracing::info!(%status, "push failed; reconnecting");
                return Ok(PushOutcome::Reconnect);
            }
            Err(status) => bail!("the learner refused a gradient: {}", status.message()),
        }
    }
}

fn worker_set(worker: &mut A3cWorker, params: &[f32]) {
    worker.set_weights(params).expect("decoded weights have the model's length");
}

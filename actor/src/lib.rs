//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! # Layout
//! - [`run`]: connect (with backoff), register, subscribe to weights, then loop: take the latest weights, run a
//!   rollout, push its gradient. Whenever the learner goes away the loop reconnects; the simulators keep their
//!   episodes across reconnects.
//! - [`cli`]: the `actor` command line and process set-up (ids, seeds, runtime, signals); `main.rs` only calls it.
//!
//! The rollouts run on one blocking thread (burn's flex backend single-threaded: one actor process per core is
//! what scales), the gRPC client on a small tokio runtime.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tokio::sync::watch;
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use vsn_common::ScenarioConfig;
use vsn_common::a3c::{A3cWorker, RolloutStats};
use vsn_common::config::TrainingConfig;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush, RegisterRequest, SubscribeRequest};

pub mod cli;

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
    /// The learner's shared secret, sent as `authorization: Bearer TOKEN` on every call.
    pub token: Option<String>,
    /// TLS files; plain HTTP/2 when no CA is given.
    pub tls: vsn_proto::transport::ClientTlsFiles,
}

/// Adds the shared-secret token to every request.
#[derive(Debug, Clone)]
pub struct AuthToken(Option<tonic::metadata::AsciiMetadataValue>);

impl AuthToken {
    /// The interceptor for `token`; fails when the token cannot be a metadata value.
    pub fn new(token: Option<&str>) -> Result<Self> {
        let value = token
            .map(|t| format!("Bearer {t}").parse())
            .transpose()
            .context("the token holds characters not allowed in gRPC metadata")?;
        Ok(Self(value))
    }
}

impl tonic::service::Interceptor for AuthToken {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The learner client with the token interceptor.
pub type Client = LearnerClient<InterceptedService<Channel, AuthToken>>;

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

/// Statuses that mean "the learner is not there right now", as opposed to "the learner refused this".
fn is_transient(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded | Code::Aborted
    )
}

/// Weights received from the learner, decoded.
struct VersionedWeights {
    /// The learner's version of them: the base version of the gradient computed from them.
    version: u64,
    /// Flat, in the model's parameter order.
    params: Vec<f32>,
}

/// The latest weights received, if any yet.
type Latest = Option<Arc<VersionedWeights>>;

async fn connect(endpoint: &Endpoint, auth: &AuthToken, stop: &AtomicBool) -> Option<Client> {
    let mut delay = Duration::from_millis(100);
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        match endpoint.connect().await {
            Ok(channel) => {
                return Some(
                    LearnerClient::with_interceptor(channel, auth.clone())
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
async fn follow_weights(mut client: Client, actor_id: String, codec: Codec, latest: watch::Sender<Latest>) {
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
                    latest.send_replace(Some(Arc::new(VersionedWeights { version: weights.version, params })));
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
/// Refusals that retrying cannot fix (a fingerprint mismatch, a wrong token, an invalid gradient) end the actor
/// with an error; an absent or restarting learner is waited for. A gradient whose push failed because the
/// connection broke is sent again after reconnecting, so that the learner, not the actor, decides whether it is
/// too stale to apply.
pub async fn run(options: ActorOptions, stop: Arc<AtomicBool>) -> Result<ActorSummary> {
    let endpoint = Endpoint::from_shared(options.learner.clone())
        .with_context(|| format!("invalid learner address {:?}", options.learner))?
        .connect_timeout(Duration::from_secs(2));
    let endpoint = vsn_proto::transport::tune(endpoint);
    let endpoint = match vsn_proto::transport::client_tls(&options.tls)? {
        Some(tls) => endpoint.tls_config(tls).context("invalid TLS settings")?,
        None => endpoint,
    };
    let auth = AuthToken::new(options.token.as_deref())?;
    let mut summary = ActorSummary::default();
    let mut worker: Option<A3cWorker> = None;
    let mut pending: Option<GradientPush> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(mut client) = connect(&endpoint, &auth, &stop).await else { break };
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
        metrics::counter!("vsn_actor_connections_total").increment(1);
        if pending.as_ref().is_some_and(|push| push.base_version > reply.version) {
            // The learner restarted from a checkpoint older than the weights this gradient came from: those
            // updates are gone, and so is the gradient's meaning.
            tracing::info!(
                learner_version = reply.version,
                "learner went back to an older checkpoint; gradient dropped"
            );
            pending = None;
        }
        tracing::info!(actor = %options.actor_id, version = reply.version, "registered with the learner");
        if worker.is_none() {
            let scenario = ScenarioConfig::from_toml_str(&reply.scenario_toml).context("the learner's scenario")?;
            let mut training =
                TrainingConfig::from_toml_str(&reply.training_toml).context("the learner's training settings")?;
            if let Some(envs) = options.envs {
                training.envs_per_actor = envs;
            }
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
        metrics::gauge!("vsn_actor_connected").set(1.0);
        let mut connection = Connection { client, follower, latest };
        let outcome = push_loop(&options, &mut worker, &mut connection, &stop, &mut summary, &mut pending).await;
        metrics::gauge!("vsn_actor_connected").set(0.0);
        connection.follower.abort();
        match outcome {
            Ok(PushOutcome::Done) => break,
            Ok(PushOutcome::Reconnect) => continue,
            Err(error) => return Err(error),
        }
    }
    Ok(summary)
}

/// One registered connection to the learner: the client, the task that follows the weight stream, and the
/// latest weights it received.
struct Connection {
    client: Client,
    follower: tokio::task::JoinHandle<()>,
    latest: watch::Receiver<Latest>,
}

/// How a connection's push loop ended.
enum PushOutcome {
    /// Stopped or `max_pushes` reached: the actor is done.
    Done,
    /// The learner went away or restarted: register again.
    Reconnect,
}

/// What became of one push.
enum Sent {
    /// The learner answered: applied, dropped, or refused in a way the actor goes on from.
    Answered,
    /// The connection failed, or the learner went back to an older checkpoint: register again; the push is kept
    /// and sent again unless the learner's version is now older than its base (see [`run`]).
    Reconnect,
}

/// Sends one push and counts what the learner did with it.
async fn send(client: &mut Client, push: &GradientPush, summary: &mut ActorSummary) -> Result<Sent> {
    match client.push_gradients(push.clone()).await {
        Ok(reply) => {
            if reply.into_inner().applied {
                summary.applied += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "applied").increment(1);
            } else {
                summary.dropped += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "stale").increment(1);
            }
            Ok(Sent::Answered)
        }
        Err(status) if is_transient(&status) => {
            tracing::info!(%status, "push failed; reconnecting");
            Ok(Sent::Reconnect)
        }
        Err(status) if status.code() == Code::ResourceExhausted => {
            // Over the learner's per-actor push rate: this gradient is lost, the next one waits a little.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "rate_limited").increment(1);
            tracing::warn!(status = %status.message(), "push refused for rate; slowing down");
            tokio::time::sleep(Duration::from_millis(500)).await;
            Ok(Sent::Answered)
        }
        Err(status) if status.code() == Code::FailedPrecondition => {
            // The learner is at an older version than these weights: it restarted from a checkpoint while the
            // channel reconnected underneath. The gradient is meaningless now; resubscribe.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "version_gone").increment(1);
            tracing::info!(status = %status.message(), "learner went back to an older checkpoint; resubscribing");
            Ok(Sent::Reconnect)
        }
        Err(status) if status.code() == Code::OutOfRange => {
            // A gradient norm over the learner's limit: one bad rollout, not a broken actor.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "norm_refused").increment(1);
            tracing::warn!(status = %status.message(), "gradient refused; going on");
            Ok(Sent::Answered)
        }
        Err(status) => bail!("the learner refused a gradient: {}", status.message()),
    }
}

/// Pushes over one registered connection: the gradient left over from a broken connection first, then one
/// rollout after another from the newest weights, until the actor is done or must reconnect.
async fn push_loop(
    options: &ActorOptions,
    worker_slot: &mut Option<A3cWorker>,
    connection: &mut Connection,
    stop: &AtomicBool,
    summary: &mut ActorSummary,
    pending: &mut Option<GradientPush>,
) -> Result<PushOutcome> {
    let Connection { client, follower, latest } = connection;
    if let Some(push) = pending.take()
        && let Sent::Reconnect = send(client, &push, summary).await?
    {
        *pending = Some(push);
        return Ok(PushOutcome::Reconnect);
    }
    let mut loaded_version = None;
    loop {
        if stop.load(Ordering::Relaxed) || options.max_pushes.is_some_and(|m| summary.applied + summary.dropped >= m) {
            return Ok(PushOutcome::Done);
        }
        if follower.is_finished() {
            // The weight stream ended (the learner restarted, say) while pushes may still get through: tonic's
            // channel reconnects on its own, the stream does not. Without fresh weights every gradient would be
            // stale; register and subscribe again.
            tracing::info!("weight stream ended; reconnecting");
            return Ok(PushOutcome::Reconnect);
        }
        let weights = latest.borrow_and_update().clone().expect("weights arrived before the loop");
        let mut worker = worker_slot.take().expect("the worker exists");
        let version = weights.version;
        let started = std::time::Instant::now();
        // The rollout is CPU work: run it off the async threads.
        let (worker, result) = tokio::task::spawn_blocking(move || {
            if loaded_version != Some(version) {
                worker.set_weights(&weights.params).expect("decoded weights have the model's length");
            }
            let result = worker.rollout();
            (worker, result)
        })
        .await
        .context("the rollout thread panicked")?;
        *worker_slot = Some(worker);
        loaded_version = Some(version);
        record_rollout(&result.stats, &result.gradient, started.elapsed());
        let push = GradientPush {
            actor_id: options.actor_id.clone(),
            fingerprint: Some(fingerprint(options.codec)),
            base_version: version,
            gradient: codec::encode(&result.gradient, options.codec).into(),
            stats: Some((&result.stats).into()),
        };
        if let Sent::Reconnect = send(client, &push, summary).await? {
            *pending = Some(push);
            return Ok(PushOutcome::Reconnect);
        }
    }
}

/// Exports one rollout to Prometheus.
fn record_rollout(stats: &RolloutStats, gradient: &[f32], took: Duration) {
    metrics::histogram!("vsn_actor_rollout_seconds").record(took.as_secs_f64());
    metrics::histogram!("vsn_actor_grad_norm").record(vsn_common::optim::global_norm(gradient));
    metrics::counter!("vsn_actor_env_steps_total").increment(stats.agent_steps);
    metrics::counter!("vsn_actor_episodes_total").increment(stats.episodes);
    metrics::counter!("vsn_actor_captured_total").increment(stats.captured);
    metrics::counter!("vsn_actor_appeared_total").increment(stats.appeared);
    if stats.appeared > 0 {
        metrics::gauge!("vsn_actor_capture_ratio").set(stats.captured as f64 / stats.appeared as f64);
    }
}

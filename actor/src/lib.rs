//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! # Layout
//! - [`run`]: connect (with backoff), register, hold a presence stream, fetch the newest weights, then loop: run a
//!   rollout, push its gradient, take the newest weights from the reply. Whenever the learner goes away the loop
//!   reconnects; the simulators keep their episodes across reconnects.
//! - [`cli`]: the `actor` command line and process set-up (ids, seeds, runtime, signals); `main.rs` only calls it.
//!
//! The rollouts run on one blocking thread (burn's flex backend single-threaded: one actor process per core is
//! what scales), the gRPC client on a small tokio runtime.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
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
use vsn_proto::v1::{Codec, GetWeightsRequest, GradientPush, RegisterRequest, SubscribeRequest, Weights};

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

/// Decodes a weights message; a message that does not decode is the learner's fault, not the actor's.
fn decode_weights(weights: &Weights) -> Result<Arc<VersionedWeights>> {
    let params = codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT)
        .with_context(|| format!("the learner sent weights of version {} that do not decode", weights.version))?;
    Ok(Arc::new(VersionedWeights { version: weights.version, params }))
}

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

/// Holds a presence-only weight stream open until it ends: the learner counts this actor as connected while it
/// is open and sends nothing on it. Its end (a learner restart, a cut link) tells the actor to register again.
async fn hold_presence(mut client: Client, actor_id: String, codec: Codec) {
    let request = SubscribeRequest { actor_id, codec: codec as i32, presence_only: true };
    let mut stream = match client.subscribe_weights(request).await {
        Ok(response) => response.into_inner(),
        Err(status) => {
            tracing::warn!(%status, "presence stream refused");
            return;
        }
    };
    loop {
        match stream.message().await {
            // A learner that does not know `presence_only` streams weights; they are not needed here.
            Ok(Some(_)) => {}
            Ok(None) => break,
            Err(status) => {
                tracing::info!(%status, "presence stream broke");
                break;
            }
        }
    }
}

/// The learner's newest weights; `held` when they are still the newest (the learner then sends no parameters).
async fn fetch_weights(
    client: &mut Client,
    options: &ActorOptions,
    held: Option<&Arc<VersionedWeights>>,
) -> Result<Result<Arc<VersionedWeights>, tonic::Status>> {
    let request = GetWeightsRequest {
        actor_id: options.actor_id.clone(),
        codec: options.codec as i32,
        known_version: held.map(|weights| weights.version),
    };
    let reply = match client.get_weights(request).await {
        Ok(reply) => reply.into_inner(),
        Err(status) if status.code() == Code::Unimplemented => {
            bail!("the learner is older than this actor: it has no GetWeights ({})", status.message())
        }
        Err(status) => return Ok(Err(status)),
    };
    match (reply.weights, held) {
        (Some(weights), _) => Ok(Ok(decode_weights(&weights)?)),
        (None, Some(held)) if held.version == reply.version => Ok(Ok(held.clone())),
        (None, _) => bail!("the learner sent no weights for version {}", reply.version),
    }
}

/// Runs the actor until `stop` is set (SIGTERM in the binary) or `max_pushes` is reached.
///
/// Weights come with the replies to the actor's own pushes (and from `GetWeights` after connecting or a refused
/// push), so the learner sends one weight message per push however many actors there are; a presence-only
/// stream marks the actor as connected. Refusals that retrying cannot fix (a fingerprint mismatch, a wrong
/// token, an invalid gradient) end the actor with an error; an absent or restarting learner is waited for. A
/// gradient whose push failed because the connection broke is sent again after reconnecting, so that the
/// learner, not the actor, decides whether it is too stale to apply.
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
    let mut held: Option<Arc<VersionedWeights>> = None;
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
        let presence = tokio::spawn(hold_presence(client.clone(), options.actor_id.clone(), options.codec));
        let weights = match fetch_weights(&mut client, &options, held.as_ref()).await? {
            Ok(weights) => weights,
            Err(status) if is_transient(&status) => {
                presence.abort();
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
            Err(status) => bail!("the learner refused to send weights: {}", status.message()),
        };
        metrics::gauge!("vsn_actor_connected").set(1.0);
        let mut connection = Connection { client, presence, weights };
        let outcome = push_loop(&options, &mut worker, &mut connection, &stop, &mut summary, &mut pending).await;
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

/// One registered connection to the learner: the client, the task that holds the presence stream, and the
/// newest weights the actor has.
struct Connection {
    client: Client,
    presence: tokio::task::JoinHandle<()>,
    weights: Arc<VersionedWeights>,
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
    /// The learner answered: applied, dropped, or refused in a way the actor goes on from; with the newest
    /// weights when the reply carried them.
    Answered(Option<Weights>),
    /// The connection failed, or the learner went back to an older checkpoint: register again; the push is kept
    /// and sent again unless the learner's version is now older than its base (see [`run`]).
    Reconnect,
}

/// Sends one push and counts what the learner did with it.
async fn send(client: &mut Client, push: &GradientPush, summary: &mut ActorSummary) -> Result<Sent> {
    match client.push_gradients(push.clone()).await {
        Ok(reply) => {
            let reply = reply.into_inner();
            if reply.applied {
                summary.applied += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "applied").increment(1);
            } else {
                summary.dropped += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "stale").increment(1);
            }
            Ok(Sent::Answered(reply.weights))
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
            Ok(Sent::Answered(None))
        }
        Err(status) if status.code() == Code::FailedPrecondition => {
            // The learner is at an older version than these weights: it restarted from a checkpoint while the
            // channel reconnected underneath. The gradient is meaningless now; register again.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "version_gone").increment(1);
            tracing::info!(status = %status.message(), "learner went back to an older checkpoint; reconnecting");
            Ok(Sent::Reconnect)
        }
        Err(status) if status.code() == Code::OutOfRange => {
            // A gradient norm over the learner's limit: one bad rollout, not a broken actor.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "norm_refused").increment(1);
            tracing::warn!(status = %status.message(), "gradient refused; going on");
            Ok(Sent::Answered(None))
        }
        Err(status) => bail!("the learner refused a gradient: {}", status.message()),
    }
}

/// Sends `push`; on an answer, moves the connection's weights on to the newest (from the reply, or fetched when
/// the reply carried none). Returns whether the actor must reconnect.
async fn push_and_refresh(
    connection: &mut Connection,
    options: &ActorOptions,
    push: &GradientPush,
    summary: &mut ActorSummary,
) -> Result<bool> {
    match send(&mut connection.client, push, summary).await? {
        Sent::Reconnect => Ok(true),
        Sent::Answered(Some(weights)) => {
            connection.weights = decode_weights(&weights)?;
            Ok(false)
        }
        Sent::Answered(None) => {
            match fetch_weights(&mut connection.client, options, Some(&connection.weights)).await? {
                Ok(weights) => {
                    connection.weights = weights;
                    Ok(false)
                }
                Err(status) if is_transient(&status) => Ok(true),
                Err(status) => bail!("the learner refused to send weights: {}", status.message()),
            }
        }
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
    if let Some(push) = pending.take()
        && push_and_refresh(connection, options, &push, summary).await?
    {
        *pending = Some(push);
        return Ok(PushOutcome::Reconnect);
    }
    let mut loaded_version = None;
    loop {
        if stop.load(Ordering::Relaxed) || options.max_pushes.is_some_and(|m| summary.applied + summary.dropped >= m) {
            return Ok(PushOutcome::Done);
        }
        if connection.presence.is_finished() {
            // The presence stream ended (the learner restarted, say) while pushes may still get through: tonic's
            // channel reconnects on its own, the stream does not. Register again, so the learner counts this
            // actor and any gradient in doubt is settled.
            tracing::info!("presence stream ended; reconnecting");
            return Ok(PushOutcome::Reconnect);
        }
        let weights = connection.weights.clone();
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
            reply_with_weights: true,
        };
        if push_and_refresh(connection, options, &push, summary).await? {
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

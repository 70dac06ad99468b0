//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! # Layout
//! - [`run`]: connect (with backoff), register, hold a presence stream, fetch the newest weights, then loop: run a
//!   rollout, push its gradient, take the newest weights from the reply. The push travels while the next rollout
//!   runs (at most `pushes_in_flight` of them at once). Whenever the learner goes away the loop reconnects; the
//!   simulators keep their episodes across reconnects.
//! - [`cli`]: the `actor` command line and process set-up (ids, seeds, runtime, signals); `main.rs` only calls it.
//!
//! The rollouts run on one blocking thread (burn's flex backend single-threaded: one actor process per core is
//! what scales), the gRPC client on a small tokio runtime.

use std::collections::VecDeque;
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
use vsn_proto::v1::{Codec, GetWeightsRequest, GradientPush, PushId, RegisterRequest, SubscribeRequest, Weights};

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
    /// Pushes that may still be travelling to the learner, unanswered, while the next rollout runs; 0 waits for
    /// each answer before the next rollout. Each one in flight makes the next rollout start from weights one push
    /// older, so staleness stays bounded by it.
    pub pushes_in_flight: usize,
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
    /// Gradients the learner had used when it made them: what the imitation phase counts (a learner of an
    /// earlier build, which applied one push a version, does not say it, and then it is the version).
    gradients_used: u64,
    /// Flat, in the model's parameter order.
    params: Vec<f32>,
    /// The learner start that made them: a gradient computed from them names it.
    lineage: bytes::Bytes,
}

/// Decodes a weights message; a message that does not decode is the learner's fault, not the actor's.
fn decode_weights(weights: &Weights) -> Result<Arc<VersionedWeights>> {
    let params = codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT)
        .with_context(|| format!("the learner sent weights of version {} that do not decode", weights.version))?;
    Ok(Arc::new(VersionedWeights {
        version: weights.version,
        gradients_used: weights.gradients_used.unwrap_or(weights.version),
        params,
        lineage: weights.lineage.clone(),
    }))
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
    actor_id: &str,
    codec: Codec,
    held: Option<&Arc<VersionedWeights>>,
) -> Result<Result<Arc<VersionedWeights>, tonic::Status>> {
    let request = GetWeightsRequest {
        actor_id: actor_id.to_owned(),
        codec: codec as i32,
        known_version: held.map(|weights| weights.version),
    };
    let mut delay = Duration::from_millis(100);
    let reply = loop {
        match client.get_weights(request.clone()).await {
            Ok(reply) => break reply.into_inner(),
            Err(status) if status.code() == Code::Unimplemented => {
                bail!("the learner is older than this actor: it has no GetWeights ({})", status.message())
            }
            // Over the learner's weights rate for this host (many actors starting at once): wait and ask again.
            Err(status) if status.code() == Code::ResourceExhausted => {
                tracing::info!(status = %status.message(), retry_in_ms = delay.as_millis() as u64, "weights request refused for rate");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => return Ok(Err(status)),
        }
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
/// learner, not the actor, decides whether it is too stale to apply. Up to `pushes_in_flight` pushes travel
/// while the next rollout runs, which starts from the newest weights answered so far; on a stop every push sent
/// is answered (or found undeliverable) before `run` returns.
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
    let mut identity = PushIdentity::new();
    let mut summary = ActorSummary::default();
    let mut worker: Option<A3cWorker> = None;
    let mut pending: Vec<GradientPush> = Vec::new();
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

/// The identities of this process's pushes: one session for the process, a sequence number per gradient. A push
/// sent again keeps its identity, so the learner applies it at most once.
struct PushIdentity {
    session: Vec<u8>,
    next: u64,
}

impl PushIdentity {
    /// A session unique to this process.
    fn new() -> Self {
        Self { session: vsn_common::unique_bytes(), next: 0 }
    }

    /// The next push's identity.
    fn next(&mut self) -> PushId {
        self.next += 1;
        PushId { session: self.session.clone().into(), sequence: self.next }
    }
}

/// One registered connection to the learner: the client, the task that holds the presence stream, and the
/// newest weights the actor has.
struct Connection {
    client: Client,
    presence: tokio::task::JoinHandle<()>,
    weights: Arc<VersionedWeights>,
    /// Pushes that may travel unanswered while a rollout runs: [`ActorOptions::pushes_in_flight`], or 0 in a
    /// reproducible run.
    pushes_in_flight: usize,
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

/// Sends one push and counts what the learner did with it in `summary`.
async fn send(client: &mut Client, push: &GradientPush, summary: &mut ActorSummary) -> Result<Sent> {
    match client.push_gradients(push.clone()).await {
        Ok(reply) => {
            let reply = reply.into_inner();
            if reply.duplicate {
                tracing::info!(
                    applied = reply.applied,
                    version = reply.version,
                    "push sent again had been settled already"
                );
            }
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
            tracing::info!(status = %status.message(), "the learner restarted or went back to an older checkpoint; reconnecting");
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

/// What one push, sent and answered, left: its counts, and the newest weights or the push back to resend.
struct Settled {
    /// What the learner did with it (one of `applied`, `dropped`), to add to the actor's summary.
    counts: ActorSummary,
    /// How it ended.
    next: Next,
}

/// How a settled push ended.
enum Next {
    /// Answered; the newest weights the learner gave with the answer (or fetched after it).
    Weights(Arc<VersionedWeights>),
    /// The connection broke: register again and resend this push.
    Resend(Box<GradientPush>),
}

/// Sends `push` and takes the newest weights: from the reply, or fetched when the reply carried none (`held`
/// tells the learner what the actor has, so that an unchanged version costs no parameters). Runs as a task of
/// its own while the next rollout goes on.
async fn push_and_refresh(
    mut client: Client,
    who: (String, Codec),
    push: GradientPush,
    held: Arc<VersionedWeights>,
) -> Result<Settled> {
    let mut counts = ActorSummary::default();
    let next = match send(&mut client, &push, &mut counts).await? {
        Sent::Reconnect => Next::Resend(Box::new(push)),
        Sent::Answered(Some(weights)) => Next::Weights(decode_weights(&weights)?),
        Sent::Answered(None) => match fetch_weights(&mut client, &who.0, who.1, Some(&held)).await? {
            Ok(weights) => Next::Weights(weights),
            Err(status) if is_transient(&status) => Next::Resend(Box::new(push)),
            Err(status) => bail!("the learner refused to send weights: {}", status.message()),
        },
    };
    Ok(Settled { counts, next })
}

/// The pushes of one connection still waiting for their answers, oldest first, at most
/// [`ActorOptions::pushes_in_flight`] of them while a rollout runs.
struct InFlight {
    tasks: VecDeque<tokio::task::JoinHandle<Result<Settled>>>,
    /// Pushes whose connection broke, to send again after registering.
    resend: Vec<GradientPush>,
}

impl InFlight {
    fn new() -> Self {
        Self { tasks: VecDeque::new(), resend: Vec::new() }
    }

    /// Sends `push` over the connection as a task of its own, the newest of those in flight.
    fn send(&mut self, connection: &Connection, who: &(String, Codec), push: GradientPush) {
        let task = push_and_refresh(connection.client.clone(), who.clone(), push, connection.weights.clone());
        self.tasks.push_back(tokio::spawn(task));
    }

    /// Waits for the oldest push and takes what it left: the counts into `summary`, newer weights into the
    /// connection. Returns false when there was none.
    async fn settle_oldest(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<bool> {
        let Some(task) = self.tasks.pop_front() else { return Ok(false) };
        let settled = task.await.context("a push task panicked")??;
        summary.applied += settled.counts.applied;
        summary.dropped += settled.counts.dropped;
        match settled.next {
            // Answers can overtake one another; keep the newest weights.
            Next::Weights(weights) if weights.version >= connection.weights.version => connection.weights = weights,
            Next::Weights(_) => {}
            Next::Resend(push) => self.resend.push(*push),
        }
        Ok(true)
    }

    /// Settles the pushes already answered, without waiting.
    async fn settle_answered(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<()> {
        while self.tasks.front().is_some_and(|task| task.is_finished()) {
            self.settle_oldest(connection, summary).await?;
        }
        Ok(())
    }

    /// Waits for every push; returns the ones to send again.
    async fn drain(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<Vec<GradientPush>> {
        while self.settle_oldest(connection, summary).await? {}
        Ok(std::mem::take(&mut self.resend))
    }
}

/// Pushes over one registered connection: the gradients left over from a broken connection first, then one
/// rollout after another from the newest weights, each rollout running while up to
/// [`ActorOptions::pushes_in_flight`] earlier pushes travel, until the actor is done or must reconnect.
async fn push_loop(
    options: &ActorOptions,
    worker_slot: &mut Option<A3cWorker>,
    connection: &mut Connection,
    stop: &AtomicBool,
    summary: &mut ActorSummary,
    pending: &mut Vec<GradientPush>,
    identity: &mut PushIdentity,
) -> Result<PushOutcome> {
    let who = (options.actor_id.clone(), options.codec);
    let mut in_flight = InFlight::new();
    // Left over from a broken connection: one at a time, in the order they were computed.
    let mut leftover = std::mem::take(pending).into_iter();
    while let Some(push) = leftover.next() {
        in_flight.send(connection, &who, push);
        in_flight.settle_oldest(connection, summary).await?;
        if !in_flight.resend.is_empty() {
            in_flight.resend.extend(leftover);
            *pending = in_flight.resend;
            return Ok(PushOutcome::Reconnect);
        }
    }
    let mut loaded_version = None;
    let outcome = loop {
        let sent = summary.applied + summary.dropped + in_flight.tasks.len() as u64;
        if stop.load(Ordering::Relaxed) || options.max_pushes.is_some_and(|m| sent >= m) {
            break PushOutcome::Done;
        }
        if connection.presence.is_finished() {
            // The presence stream ended (the learner restarted, say) while pushes may still get through: tonic's
            // channel reconnects on its own, the stream does not. Register again, so the learner counts this
            // actor and any gradient in doubt is settled.
            tracing::info!("presence stream ended; reconnecting");
            break PushOutcome::Reconnect;
        }
        if !in_flight.resend.is_empty() {
            break PushOutcome::Reconnect;
        }
        let weights = connection.weights.clone();
        let mut worker = worker_slot.take().expect("the worker exists");
        let (version, gradients_used) = (weights.version, weights.gradients_used);
        let weights_lineage = weights.lineage.clone();
        let started = std::time::Instant::now();
        // The rollout is CPU work: run it off the async threads, while the pushes in flight travel.
        let (worker, result) = tokio::task::spawn_blocking(move || {
            if loaded_version != Some(version) {
                worker.set_weights(&weights.params).expect("decoded weights have the model's length");
            }
            let result = worker.rollout_for(gradients_used);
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
            id: Some(identity.next()),
            lineage: weights_lineage,
        };
        in_flight.settle_answered(connection, summary).await?;
        in_flight.send(connection, &who, push);
        // At most `pushes_in_flight` stay unanswered while the next rollout runs (none: wait for this one).
        while in_flight.tasks.len() > connection.pushes_in_flight {
            in_flight.settle_oldest(connection, summary).await?;
        }
    };
    // Every push sent is settled before the loop ends, so none is lost and the summary counts them all.
    *pending = in_flight.drain(connection, summary).await?;
    Ok(if pending.is_empty() { outcome } else { PushOutcome::Reconnect })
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

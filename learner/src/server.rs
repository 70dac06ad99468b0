//! `learner serve`: the gRPC `vsn.v1.Learner` service over the global parameters.
//!
//! Pushes are validated in the request handlers (fingerprint, codec, length, finite values, version), so a bad
//! message is refused with INVALID_ARGUMENT before it reaches the parameters. Valid gradients go, in order of
//! arrival, to one apply thread that owns the parameters and the optimizer: it drops gradients more than
//! `max_staleness` versions old, clips, applies, bumps the version and publishes the new weights on a
//! `tokio::sync::watch` channel, which gives every subscriber the latest weights without queueing stale ones. It
//! checkpoints every `checkpoint_every` updates and once more at shutdown.

use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use bytes::Bytes;
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::{Request, Response, Status};
use vsn_common::a3c::RolloutStats;
use vsn_common::model::{ARCHITECTURE, PARAMETER_COUNT, RelationalNet};
use vsn_common::training::{OptimizerState, RunConfig, clip_to_norm, global_norm};
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::v1::learner_server::{Learner, LearnerServer};
use vsn_proto::v1::{
    Codec, GradientPush, ModelFingerprint, PushReply, RegisterReply, RegisterRequest, StatusReply, StatusRequest,
    SubscribeRequest, Weights,
};

use subtle::ConstantTimeEq;
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;

use crate::checkpoint::{self, Checkpoint};

/// How long connections may stay open after shutdown before they are cut.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(3);

/// The fingerprint this build's model has with `codec`.
pub fn fingerprint(codec: Codec) -> ModelFingerprint {
    ModelFingerprint {
        architecture: ARCHITECTURE.to_owned(),
        parameter_count: PARAMETER_COUNT as u64,
        codec: codec as i32,
    }
}

/// What differs between two fingerprints, or `None` when they match.
pub fn fingerprint_mismatch(ours: &ModelFingerprint, theirs: Option<&ModelFingerprint>) -> Option<String> {
    let Some(theirs) = theirs else { return Some("no model fingerprint given".to_owned()) };
    let mut differences = Vec::new();
    if theirs.architecture != ours.architecture {
        differences.push(format!("architecture {:?} (learner: {:?})", theirs.architecture, ours.architecture));
    }
    if theirs.parameter_count != ours.parameter_count {
        differences.push(format!("parameter count {} (learner: {})", theirs.parameter_count, ours.parameter_count));
    }
    if theirs.codec != ours.codec {
        let name =
            |c: i32| Codec::try_from(c).map_or_else(|_| format!("unknown ({c})"), |c| c.as_str_name().to_owned());
        differences.push(format!("codec {} (learner: {})", name(theirs.codec), name(ours.codec)));
    }
    (!differences.is_empty()).then(|| format!("model fingerprint mismatch: {}", differences.join("; ")))
}

/// How `learner serve` runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where checkpoints and metrics go.
    pub run_dir: PathBuf,
    /// The scenario and A3C settings handed to actors.
    pub config: RunConfig,
    /// Gradients computed from weights more than this many versions old are dropped.
    pub max_staleness: u64,
    /// Updates between checkpoints.
    pub checkpoint_every: u64,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// The gradient codec the actors must use.
    pub codec: Codec,
    /// Start from fresh weights even when the run dir holds checkpoints.
    pub fresh: bool,
    /// Seed of the initial weights.
    pub seed: u64,
    /// Limits on what one actor may push.
    pub limits: PushLimits,
    /// The shared secret every Learner RPC must carry as `authorization: Bearer TOKEN`; none when `None`.
    pub token: Option<String>,
    /// TLS (and, with a client CA, mutual TLS); plain HTTP/2 when `None`.
    pub tls: Option<tonic::transport::ServerTlsConfig>,
}

/// Limits that bound how much one actor, buggy or poisoned, can move the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushLimits {
    /// Pushes per second one actor id may make, with a burst of as many; 0 for no limit.
    pub max_push_rate: f64,
    /// Gradients whose global norm (before clipping) exceeds this are refused; 0 for no limit.
    pub max_gradient_norm: f64,
}

impl Default for PushLimits {
    fn default() -> Self {
        // Far above what training sends (5–15 pushes/s an actor; pre-clip norms of 0.1–50, and up to 4e4 in the
        // first rollouts of a fresh network), so only a broken or hostile actor meets them. Every applied gradient
        // is clipped to `max_grad_norm` anyway; the norm limit catches garbage, the clip bounds the step.
        Self { max_push_rate: 50.0, max_gradient_norm: 1e6 }
    }
}

/// The counters of a running learner, shared with the train command's progress display.
#[derive(Debug, Default)]
pub struct Counters {
    /// Current weight version.
    pub version: AtomicU64,
    /// Gradients applied.
    pub updates_applied: AtomicU64,
    /// Gradients dropped for staleness.
    pub stale_dropped: AtomicU64,
    /// Messages refused, all reasons.
    pub rejected: AtomicU64,
    /// Open weight streams.
    pub subscribers: AtomicUsize,
    /// Agent steps reported by actors.
    pub agent_steps: AtomicU64,
    /// Episodes reported by actors.
    pub episodes: AtomicU64,
    /// Captures reported by actors.
    pub captured: AtomicU64,
    /// Appearances reported by actors.
    pub appeared: AtomicU64,
    /// Refusals by reason.
    pub rejected_by_reason: Mutex<BTreeMap<&'static str, u64>>,
    /// The latest vital signs.
    pub vitals: Mutex<Vitals>,
}

/// Vital signs of the latest applied gradient.
#[derive(Debug, Clone, Copy, Default)]
pub struct Vitals {
    /// Mean policy entropy.
    pub entropy: f64,
    /// Pre-clip gradient norm.
    pub grad_norm: f64,
    /// Fraction of live g units.
    pub live_g_fraction: f64,
    /// Norm of the summed relation features.
    pub summed_feature_norm: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Staleness of the gradient, in versions.
    pub staleness: u64,
}

impl Counters {
    fn reject(&self, reason: &'static str) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
        *self.rejected_by_reason.lock().expect("counters lock").entry(reason).or_default() += 1;
        metrics::counter!("vsn_learner_rejected_total", "reason" => reason).increment(1);
    }
}

/// Token buckets of push rate, one per actor id.
#[derive(Debug, Default)]
struct RateLimiter {
    buckets: Mutex<std::collections::HashMap<String, (f64, Instant)>>,
}

impl RateLimiter {
    /// Takes one token from `actor`'s bucket; false when it is empty.
    fn admit(&self, actor: &str, rate: f64) -> bool {
        if rate <= 0.0 {
            return true;
        }
        let burst = rate.max(1.0);
        let now = Instant::now();
        let mut buckets = self.buckets.lock().expect("rate limiter lock");
        let (tokens, last) = buckets.entry(actor.to_owned()).or_insert((burst, now));
        *tokens = (*tokens + now.duration_since(*last).as_secs_f64() * rate).min(burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// The weights of one version, encoded once and shared by every subscriber.
struct WeightSnapshot {
    version: u64,
    f32_bytes: Bytes,
    bf16_bytes: OnceLock<Bytes>,
}

impl WeightSnapshot {
    /// Encodes straight from the parameters: the apply thread's hot path copies them once, into the bytes.
    fn new(version: u64, params: &[f32]) -> Self {
        let f32_bytes = Bytes::from(codec::encode(params, Codec::F32Le));
        Self { version, f32_bytes, bf16_bytes: OnceLock::new() }
    }

    fn message(&self, codec: Codec) -> Weights {
        let parameters = match codec {
            Codec::Bf16Le => self
                .bf16_bytes
                .get_or_init(|| {
                    let params = codec::decode(&self.f32_bytes, Codec::F32Le as i32, self.f32_bytes.len() / 4)
                        .expect("the snapshot holds finite f32 values");
                    Bytes::from(codec::encode(&params, Codec::Bf16Le))
                })
                .clone(),
            _ => self.f32_bytes.clone(),
        };
        Weights { version: self.version, codec: codec as i32, parameters }
    }
}

/// What the apply thread receives: gradients, then one stop.
enum ApplyMessage {
    Gradient(ApplyRequest),
    /// Everything queued before this is applied; then the final checkpoint.
    Stop,
}

struct ApplyRequest {
    actor_id: String,
    gradient: Vec<f32>,
    /// Its global norm, taken once by the handler for the norm limit.
    norm: f64,
    base_version: u64,
    stats: RolloutStats,
    reply: oneshot::Sender<PushReply>,
}

struct Service {
    fingerprint: ModelFingerprint,
    limits: PushLimits,
    rate: RateLimiter,
    config_toml: (String, String),
    counters: Arc<Counters>,
    apply: mpsc::Sender<ApplyMessage>,
    weights: watch::Receiver<Arc<WeightSnapshot>>,
    shutdown: watch::Receiver<bool>,
}

/// Completes once the shutdown flag is set (or its sender is gone).
async fn stopped(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|&stop| stop).await;
}

type WeightStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<Weights, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for Service {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let request = request.into_inner();
        if let Some(mismatch) = fingerprint_mismatch(&self.fingerprint, request.fingerprint.as_ref()) {
            self.counters.reject("fingerprint");
            tracing::warn!(actor = %request.actor_id, %mismatch, "registration refused");
            return Err(Status::invalid_argument(mismatch));
        }
        tracing::info!(actor = %request.actor_id, "actor registered");
        Ok(Response::new(RegisterReply {
            version: self.weights.borrow().version,
            scenario_toml: self.config_toml.0.clone(),
            training_toml: self.config_toml.1.clone(),
        }))
    }

    async fn push_gradients(&self, request: Request<GradientPush>) -> Result<Response<PushReply>, Status> {
        let push = request.into_inner();
        if !self.rate.admit(&push.actor_id, self.limits.max_push_rate) {
            self.counters.reject("rate");
            return Err(Status::resource_exhausted(format!(
                "push rate of actor {:?} above the limit of {} pushes/s",
                push.actor_id, self.limits.max_push_rate
            )));
        }
        if let Some(mismatch) = fingerprint_mismatch(&self.fingerprint, push.fingerprint.as_ref()) {
            self.counters.reject("fingerprint");
            return Err(Status::invalid_argument(mismatch));
        }
        let gradient = match codec::decode(&push.gradient, self.fingerprint.codec, PARAMETER_COUNT) {
            Ok(gradient) => gradient,
            Err(error) => {
                self.counters.reject(match error {
                    codec::DecodeError::WrongLength { .. } => "length",
                    codec::DecodeError::NotFinite { .. } => "not_finite",
                    codec::DecodeError::UnsupportedCodec(_) => "codec",
                });
                return Err(Status::invalid_argument(format!("gradient refused: {error}")));
            }
        };
        let norm = global_norm(&gradient);
        if self.limits.max_gradient_norm > 0.0 && norm > self.limits.max_gradient_norm {
            self.counters.reject("norm");
            return Err(Status::out_of_range(format!(
                "gradient refused: global norm {norm:.4e} above the limit {:.4e}",
                self.limits.max_gradient_norm
            )));
        }
        let current = self.weights.borrow().version;
        if push.base_version > current {
            self.counters.reject("future_version");
            // FAILED_PRECONDITION, not INVALID_ARGUMENT: the gradient may be fine, but the learner restarted from an
            // older checkpoint than the weights it came from; the actor drops it and resubscribes.
            return Err(Status::failed_precondition(format!(
                "gradient refused: base version {} is newer than the learner's {current}",
                push.base_version
            )));
        }
        let stats = push.stats.unwrap_or_default();
        let stats = RolloutStats {
            agent_steps: stats.agent_steps,
            episodes: stats.episodes,
            captured: stats.captured,
            appeared: stats.appeared,
            entropy: stats.entropy,
            live_g_fraction: stats.live_g_fraction,
            summed_feature_norm: stats.summed_feature_norm,
            value_loss: stats.value_loss,
        };
        if stats.captured > stats.appeared {
            self.counters.reject("stats");
            return Err(Status::invalid_argument("rollout stats refused: more captures than appearances"));
        }
        let (reply, answer) = oneshot::channel();
        self.apply
            .send(ApplyMessage::Gradient(ApplyRequest {
                actor_id: push.actor_id,
                gradient,
                norm,
                base_version: push.base_version,
                stats,
                reply,
            }))
            .await
            .map_err(|_| Status::unavailable("the learner is shutting down"))?;
        let reply = answer.await.map_err(|_| Status::unavailable("the learner is shutting down"))?;
        Ok(Response::new(reply))
    }

    type SubscribeWeightsStream = WeightStream;

    async fn subscribe_weights(
        &self,
        request: Request<SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let request = request.into_inner();
        let codec = match Codec::try_from(request.codec) {
            Ok(Codec::Unspecified) => Codec::F32Le,
            Ok(codec) => codec,
            Err(_) => {
                self.counters.reject("codec");
                return Err(Status::invalid_argument(format!("unknown codec {}", request.codec)));
            }
        };
        let mut weights = self.weights.clone();
        let mut shutdown = self.shutdown.clone();
        let counters = self.counters.clone();
        // One slot: while a slow subscriber has not taken the last message, newer versions replace each other in
        // the watch channel instead of queueing.
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(async move {
            let connected = counters.subscribers.fetch_add(1, Ordering::Relaxed) + 1;
            metrics::gauge!("vsn_learner_actors_connected").set(connected as f64);
            weights.mark_changed();
            loop {
                tokio::select! {
                    changed = weights.changed() => {
                        if changed.is_err() { break; }
                        let message = weights.borrow_and_update().message(codec);
                        tokio::select! {
                            sent = tx.send(Ok(message)) => if sent.is_err() { break },
                            _ = stopped(&mut shutdown) => break,
                        }
                    }
                    _ = stopped(&mut shutdown) => break,
                }
            }
            let connected = counters.subscribers.fetch_sub(1, Ordering::Relaxed) - 1;
            metrics::gauge!("vsn_learner_actors_connected").set(connected as f64);
            tracing::debug!(actor = %request.actor_id, "weight stream ended");
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn status(&self, _request: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
        let c = &self.counters;
        Ok(Response::new(StatusReply {
            version: c.version.load(Ordering::Relaxed),
            updates_applied: c.updates_applied.load(Ordering::Relaxed),
            stale_dropped: c.stale_dropped.load(Ordering::Relaxed),
            rejected: c.rejected.load(Ordering::Relaxed),
            actors_connected: c.subscribers.load(Ordering::Relaxed) as u32,
            agent_steps: c.agent_steps.load(Ordering::Relaxed),
            episodes: c.episodes.load(Ordering::Relaxed),
            captured: c.captured.load(Ordering::Relaxed),
            appeared: c.appeared.load(Ordering::Relaxed),
        }))
    }
}

/// The state the apply thread owns.
struct Global {
    checkpoint: Checkpoint,
}

/// Loads the newest valid checkpoint of the run dir, or fresh weights when there is none (or `fresh`).
///
/// Checkpoints that exist but none of which reads back are an error, never a silent fresh start.
fn initial_state(options: &ServeOptions) -> Result<Checkpoint> {
    let dir = options.run_dir.join("checkpoints");
    let kind = options.config.training.optimizer;
    let fresh = || {
        let device = burn::tensor::Device::flex();
        device.seed(options.seed);
        Checkpoint {
            version: 0,
            updates: 0,
            params: RelationalNet::new(&device).to_flat(),
            optimizer: OptimizerState::new(kind, PARAMETER_COUNT),
        }
    };
    if options.fresh {
        tracing::info!("starting from fresh weights (--fresh)");
        return Ok(fresh());
    }
    let (found, refused) = checkpoint::load_newest_valid(&dir)?;
    for error in &refused {
        tracing::warn!(%error, "checkpoint refused");
    }
    match found {
        Some((path, checkpoint)) => {
            if checkpoint.optimizer.kind() != kind {
                bail!(
                    "{} holds {:?} optimizer state but the config asks for {:?}; use --fresh to start over",
                    path.display(),
                    checkpoint.optimizer.kind(),
                    kind
                );
            }
            tracing::info!(path = %path.display(), version = checkpoint.version, "resumed from checkpoint");
            Ok(checkpoint)
        }
        None if refused.is_empty() => Ok(fresh()),
        None => bail!(
            "{} holds checkpoints but none is readable (newest: {}); use --fresh to start over",
            dir.display(),
            refused[0]
        ),
    }
}

/// Applies gradients one at a time until `Stop`; then writes the final checkpoint.
fn apply_loop(
    mut global: Global,
    options: ServeOptions,
    mut requests: mpsc::Receiver<ApplyMessage>,
    publish: watch::Sender<Arc<WeightSnapshot>>,
    counters: Arc<Counters>,
) -> Result<Checkpoint> {
    let training = options.config.training.clone();
    let dir = options.run_dir.join("checkpoints");
    let mut last_saved = global.checkpoint.version;
    // Connection tasks may outlive the server and keep senders alive, so the loop ends on `Stop`, not on the
    // channel closing.
    while let Some(ApplyMessage::Gradient(mut request)) = requests.blocking_recv() {
        let state = &mut global.checkpoint;
        let staleness = state.version - request.base_version.min(state.version);
        metrics::histogram!("vsn_learner_staleness").record(staleness as f64);
        if staleness > options.max_staleness {
            counters.stale_dropped.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("vsn_learner_stale_dropped_total").increment(1);
            tracing::info!(actor = %request.actor_id, staleness, max = options.max_staleness, "stale gradient dropped");
            let _ = request.reply.send(PushReply { applied: false, version: state.version });
            continue;
        }
        let norm = request.norm;
        clip_to_norm(&mut request.gradient, norm, training.max_grad_norm);
        let lr = training.lr_at(state.updates);
        state.optimizer.apply(&training, lr, &mut state.params, &request.gradient);
        state.version += 1;
        state.updates += 1;
        publish.send_replace(Arc::new(WeightSnapshot::new(state.version, &state.params)));

        let s = request.stats;
        counters.version.store(state.version, Ordering::Relaxed);
        counters.updates_applied.fetch_add(1, Ordering::Relaxed);
        counters.agent_steps.fetch_add(s.agent_steps, Ordering::Relaxed);
        counters.episodes.fetch_add(s.episodes, Ordering::Relaxed);
        counters.captured.fetch_add(s.captured, Ordering::Relaxed);
        let appeared = counters.appeared.fetch_add(s.appeared, Ordering::Relaxed) + s.appeared;
        record_update(&s, norm, state.version, counters.captured.load(Ordering::Relaxed), appeared);
        *counters.vitals.lock().expect("vitals lock") = Vitals {
            entropy: s.entropy,
            grad_norm: norm,
            live_g_fraction: s.live_g_fraction,
            summed_feature_norm: s.summed_feature_norm,
            value_loss: s.value_loss,
            staleness,
        };
        let _ = request.reply.send(PushReply { applied: true, version: state.version });

        if options.checkpoint_every > 0 && state.version - last_saved >= options.checkpoint_every {
            checkpoint::save(&dir, state, options.keep_checkpoints)?;
            last_saved = state.version;
        }
    }
    if global.checkpoint.version != last_saved || checkpoint::list(&dir)?.is_empty() {
        let path = checkpoint::save(&dir, &global.checkpoint, options.keep_checkpoints)?;
        tracing::info!(path = %path.display(), version = global.checkpoint.version, "final checkpoint written");
    }
    Ok(global.checkpoint)
}

/// Exports one applied update to Prometheus.
fn record_update(stats: &RolloutStats, norm: f64, version: u64, captured: u64, appeared: u64) {
    metrics::counter!("vsn_learner_updates_applied_total").increment(1);
    metrics::gauge!("vsn_learner_weight_version").set(version as f64);
    metrics::counter!("vsn_learner_env_steps_total").increment(stats.agent_steps);
    metrics::counter!("vsn_learner_episodes_total").increment(stats.episodes);
    metrics::counter!("vsn_learner_captured_total").increment(stats.captured);
    metrics::counter!("vsn_learner_appeared_total").increment(stats.appeared);
    if appeared > 0 {
        metrics::gauge!("vsn_learner_capture_ratio").set(captured as f64 / appeared as f64);
    }
    metrics::histogram!("vsn_learner_grad_norm").record(norm);
    metrics::gauge!("vsn_learner_policy_entropy").set(stats.entropy);
    metrics::gauge!("vsn_learner_live_g_fraction").set(stats.live_g_fraction);
}

/// Appends one JSON line of counters to `metrics.jsonl` every `every` until shutdown.
async fn write_metrics(path: PathBuf, counters: Arc<Counters>, mut shutdown: watch::Receiver<bool>) {
    use tokio::io::AsyncWriteExt;
    let Ok(mut file) = tokio::fs::OpenOptions::new().create(true).append(true).open(&path).await else {
        tracing::warn!(path = %path.display(), "cannot open the metrics file");
        return;
    };
    let start = Instant::now();
    let mut ticker = tokio::time::interval(std::time::Duration::from_secs(2));
    let mut last = (0u64, 0u64);
    loop {
        let stop = tokio::select! {
            _ = ticker.tick() => false,
            _ = stopped(&mut shutdown) => true,
        };
        let line = metrics_line(&counters, start.elapsed().as_secs_f64(), &mut last);
        if file.write_all(format!("{line}\n").as_bytes()).await.is_err() || stop {
            let _ = file.flush().await;
            break;
        }
    }
}

/// One metrics record; `last` holds (captured, appeared) at the previous record for the recent capture ratio.
pub fn metrics_line(counters: &Counters, elapsed_s: f64, last: &mut (u64, u64)) -> serde_json::Value {
    let captured = counters.captured.load(Ordering::Relaxed);
    let appeared = counters.appeared.load(Ordering::Relaxed);
    let recent =
        if appeared > last.1 { Some(100.0 * (captured - last.0) as f64 / (appeared - last.1) as f64) } else { None };
    *last = (captured, appeared);
    let vitals = *counters.vitals.lock().expect("vitals lock");
    serde_json::json!({
        "elapsed_s": elapsed_s,
        "version": counters.version.load(Ordering::Relaxed),
        "updates": counters.updates_applied.load(Ordering::Relaxed),
        "stale_dropped": counters.stale_dropped.load(Ordering::Relaxed),
        "rejected": counters.rejected.load(Ordering::Relaxed),
        "actors_connected": counters.subscribers.load(Ordering::Relaxed),
        "agent_steps": counters.agent_steps.load(Ordering::Relaxed),
        "episodes": counters.episodes.load(Ordering::Relaxed),
        "captured": captured,
        "appeared": appeared,
        "recent_capture_pct": recent,
        "entropy": vitals.entropy,
        "grad_norm": vitals.grad_norm,
        "live_g_fraction": vitals.live_g_fraction,
        "summed_feature_norm": vitals.summed_feature_norm,
        "value_loss": vitals.value_loss,
        "staleness": vitals.staleness,
    })
}

/// The gRPC name of the learner service, as the health service reports it.
pub const LEARNER_SERVICE: &str = "vsn.v1.Learner";

/// Requires `authorization: Bearer TOKEN` on every Learner RPC when a token is set; the health service stays open
/// for probes.
#[derive(Clone)]
struct TokenCheck {
    /// `Bearer TOKEN`, the whole expected header value.
    expected: Option<Arc<[u8]>>,
    counters: Arc<Counters>,
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        let given = request.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        // Constant time, so that the time of a refusal tells nothing of how much of the token was right.
        if bool::from(given.ct_eq(expected)) {
            Ok(request)
        } else {
            self.counters.reject("token");
            Err(Status::unauthenticated(if given.is_empty() {
                "missing authorization token (the learner runs with --token-file)"
            } else {
                "wrong authorization token"
            }))
        }
    }
}

/// The refusal reason of a response tonic made before any handler saw the message: one above the decode limit
/// (`oversized`) or bytes that are no protobuf message (`malformed`).
fn codec_refusal<B>(response: &http::Response<B>) -> Option<&'static str> {
    let headers = response.headers();
    let code = headers.get("grpc-status")?.as_bytes();
    // grpc-message is percent-encoded; spaces are all these messages need decoded.
    let message = String::from_utf8_lossy(headers.get("grpc-message")?.as_bytes()).replace("%20", " ");
    match code {
        b"11" if message.contains("decoded message length too large") => Some("oversized"),
        b"13" if message.contains("failed to decode Protobuf message") => Some("malformed"),
        _ => None,
    }
}

/// A learner that has been set up and is ready to serve.
pub struct Prepared {
    service: Service,
    token: Option<String>,
    tls: Option<tonic::transport::ServerTlsConfig>,
    apply_thread: std::thread::JoinHandle<Result<Checkpoint>>,
    apply_stop: mpsc::Sender<ApplyMessage>,
    shutdown_tx: watch::Sender<bool>,
    metrics_path: PathBuf,
    /// The counters, for progress displays.
    pub counters: Arc<Counters>,
}

/// Loads or creates the global state, writes the run dir's config, and starts the apply thread.
pub fn prepare(options: ServeOptions) -> Result<Prepared> {
    std::fs::create_dir_all(&options.run_dir)
        .with_context(|| format!("cannot create run dir {}", options.run_dir.display()))?;
    let config_path = options.run_dir.join("config.toml");
    std::fs::write(&config_path, options.config.to_toml_string())
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    let initial = initial_state(&options)?;
    let counters = Arc::new(Counters::default());
    counters.version.store(initial.version, Ordering::Relaxed);
    let (publish, weights) = watch::channel(Arc::new(WeightSnapshot::new(initial.version, &initial.params)));
    let (apply_tx, apply_rx) = mpsc::channel(64);
    let (shutdown_tx, shutdown) = watch::channel(false);
    let config_toml = (
        toml::to_string(&options.config.scenario).expect("scenario serialises"),
        toml::to_string(&options.config.training).expect("training serialises"),
    );
    let fingerprint = fingerprint(options.codec);
    let limits = options.limits;
    let token = options.token.clone();
    let tls = options.tls.clone();
    let metrics_path = options.run_dir.join("metrics.jsonl");
    let thread_counters = counters.clone();
    let apply_thread = std::thread::Builder::new()
        .name("apply".into())
        .spawn(move || apply_loop(Global { checkpoint: initial }, options, apply_rx, publish, thread_counters))
        .context("cannot start the apply thread")?;
    let apply_stop = apply_tx.clone();
    let service = Service {
        fingerprint,
        limits,
        rate: RateLimiter::default(),
        config_toml,
        counters: counters.clone(),
        apply: apply_tx,
        weights,
        shutdown,
    };
    Ok(Prepared { service, token, tls, apply_thread, apply_stop, shutdown_tx, metrics_path, counters })
}

impl Prepared {
    /// Serves on `listener` until `shutdown` completes; then ends the weight streams, drains the apply queue and
    /// writes the final checkpoint, which it returns.
    pub async fn serve(self, listener: TcpListener, shutdown: impl Future<Output = ()> + Send) -> Result<Checkpoint> {
        let Prepared { service, token, tls, apply_thread, apply_stop, shutdown_tx, metrics_path, counters } = self;
        let metrics = tokio::spawn(write_metrics(metrics_path, counters.clone(), shutdown_tx.subscribe()));
        let expected = token.map(|t| Arc::from(format!("Bearer {t}").into_bytes()));
        let server = LearnerServer::new(service)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let server = InterceptedService::new(server, TokenCheck { expected, counters: counters.clone() });
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_service_status(LEARNER_SERVICE, ServingStatus::Serving).await;
        let stop_streams = shutdown_tx.clone();
        let mut fired = shutdown_tx.subscribe();
        let signal = async move {
            shutdown.await;
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_service_status(LEARNER_SERVICE, ServingStatus::NotServing).await;
            // Weight streams would keep the server from returning: end them first.
            let _ = stop_streams.send(true);
        };
        let mut builder = vsn_proto::transport::server();
        if let Some(tls) = tls {
            builder = builder.tls_config(tls).context("invalid TLS certificate or key")?;
        }
        let serving = builder
            .layer(tower::util::MapResponseLayer::new(move |response: http::Response<tonic::body::Body>| {
                if let Some(reason) = codec_refusal(&response) {
                    counters.reject(reason);
                }
                response
            }))
            .add_service(health_service)
            .add_service(server)
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), signal);
        // Graceful shutdown waits for clients to close their connections; one that never does must not keep the
        // learner (and its final checkpoint) from stopping.
        tokio::select! {
            served = serving => served.context("the gRPC server failed")?,
            _ = async { stopped(&mut fired).await; tokio::time::sleep(SHUTDOWN_GRACE).await } => {
                tracing::warn!("clients still connected {} s after shutdown; closing them", SHUTDOWN_GRACE.as_secs());
            }
        }
        let _ = shutdown_tx.send(true);
        let _ = metrics.await;
        let _ = apply_stop.send(ApplyMessage::Stop).await;
        tokio::task::spawn_blocking(move || apply_thread.join())
            .await
            .context("apply thread join")?
            .map_err(|_| anyhow::anyhow!("the apply thread panicked"))?
    }
}

/// Runs a learner on `listener` until `shutdown`; the entry point of `learner serve` and of tests.
pub async fn run(
    listener: TcpListener,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<Checkpoint> {
    prepare(options)?.serve(listener, shutdown).await
}

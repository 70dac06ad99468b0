//! The relay's connection to the learner: its registration (the run's settings, bounds and lineage), and the
//! newest version and weights it has seen, which the relay hands its actors.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tonic::Status;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use vsn_common::ScenarioConfig;
use vsn_common::config::{RunConfig, TrainingConfig};
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::convert::fingerprint;
use vsn_proto::transport::AuthToken;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{ModelFingerprint, RegisterReply, RegisterRequest, Weights};

use super::RelayOptions;
use crate::server::validate::StatsBounds;

/// The learner client with the token interceptor.
pub(super) type Client = LearnerClient<InterceptedService<Channel, AuthToken>>;

/// What the learner said when the relay (or one of its actors) last registered.
#[derive(Debug)]
pub(super) struct Session {
    /// The learner start's lineage: gradients of another are refused at the relay already.
    pub(super) lineage: bytes::Bytes,
    /// What one rollout of the run can report (the learner's own bounds).
    pub(super) bounds: StatsBounds,
    /// The run's clip, applied by the relay to each gradient before it joins a sum.
    pub(super) max_grad_norm: f64,
}

/// The connection to the learner and what the relay knows of it.
pub(super) struct Upstream {
    client: Client,
    pub(super) relay_id: String,
    pub(super) fingerprint: ModelFingerprint,
    session: RwLock<Arc<Session>>,
    /// The newest version seen: no actor of this relay holds weights newer than it.
    version: AtomicU64,
    /// The newest weights seen, of the session's lineage.
    weights: RwLock<Option<Weights>>,
}

/// Statuses that mean the learner is not there right now (it restarts, the link is down).
pub(super) fn is_transient(status: &Status) -> bool {
    use tonic::Code;
    matches!(
        status.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded | Code::Aborted
    )
}

impl Upstream {
    /// Connects to the learner of `options` (waiting for it while it is away) and registers the relay.
    pub(super) async fn connect(options: &RelayOptions) -> Result<Arc<Self>> {
        let endpoint = Endpoint::from_shared(options.learner.clone())
            .with_context(|| format!("invalid learner address {:?}", options.learner))?
            .connect_timeout(Duration::from_secs(2));
        let endpoint = vsn_proto::transport::tune(endpoint);
        let endpoint = match vsn_proto::transport::client_tls(&options.learner_tls)? {
            Some(tls) => endpoint.tls_config(tls).context("invalid TLS settings")?,
            None => endpoint,
        };
        let endpoint = endpoint.local_address(options.upstream_address);
        // The relay's own credential, never the actors' token: the learner takes sums only from a relay's.
        let auth = AuthToken::new(Some(&options.relay_token))
            .context("the relay token holds characters not allowed in gRPC metadata")?;
        // A lazy channel connects again by itself after the learner went away.
        let client = LearnerClient::with_interceptor(endpoint.connect_lazy(), auth)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let mut delay = Duration::from_millis(100);
        let fingerprint = fingerprint(options.codec);
        let request = RegisterRequest {
            actor_id: options.relay_id.clone(),
            fingerprint: Some(fingerprint.clone()),
            session: bytes::Bytes::new(),
        };
        let reply = loop {
            match client.clone().register(request.clone()).await {
                Ok(reply) => break reply.into_inner(),
                Err(status) if is_transient(&status) => {
                    tracing::info!(learner = %options.learner, status = %status.message(), retry_in_ms = delay.as_millis() as u64, "learner unreachable");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(5));
                }
                Err(status) => bail!("the learner refused the relay's registration: {}", status.message()),
            }
        };
        if reply.reproducible.is_some() {
            bail!("the learner runs reproducibly (--reproducible): its actors must connect to it directly");
        }
        let session = session_of(&reply).map_err(|status| anyhow::anyhow!("{}", status.message()))?;
        tracing::info!(learner = %options.learner, version = reply.version, "relay registered with the learner");
        Ok(Arc::new(Self {
            client,
            relay_id: options.relay_id.clone(),
            fingerprint,
            session: RwLock::new(Arc::new(session)),
            version: AtomicU64::new(reply.version),
            weights: RwLock::new(None),
        }))
    }

    /// A client of the learner (cheap: the connection is shared).
    pub(super) fn client(&self) -> Client {
        self.client.clone()
    }

    /// The learner start the relay serves now.
    pub(super) fn session(&self) -> Arc<Session> {
        self.session.read().expect("session lock").clone()
    }

    /// The newest version the relay has seen.
    pub(super) fn version(&self) -> u64 {
        self.version.load(Ordering::SeqCst)
    }

    /// Takes what a registration (the relay's or an actor's) said: a new lineage means the learner started
    /// again, and every version and weight seen before belongs to the earlier start.
    pub(super) fn adopt(&self, reply: &RegisterReply) -> Result<(), Status> {
        let mut session = self.session.write().expect("session lock");
        if session.lineage == reply.lineage {
            self.saw_version(reply.version);
            return Ok(());
        }
        *session = Arc::new(session_of(reply)?);
        self.version.store(reply.version, Ordering::SeqCst);
        *self.weights.write().expect("weights lock") = None;
        tracing::info!(version = reply.version, "the learner started again: the relay follows its new lineage");
        Ok(())
    }

    /// Registers the relay again (after the learner refused a sum's lineage: it restarted).
    pub(super) async fn register_again(&self) -> Result<(), Status> {
        let request = RegisterRequest {
            actor_id: self.relay_id.clone(),
            fingerprint: Some(self.fingerprint.clone()),
            session: bytes::Bytes::new(),
        };
        let reply = self.client().register(request).await?.into_inner();
        self.adopt(&reply)
    }

    /// Notes that the learner is at `version` at least.
    pub(super) fn saw_version(&self, version: u64) {
        self.version.fetch_max(version, Ordering::SeqCst);
    }

    /// Keeps `weights` when they are the newest of the current lineage.
    pub(super) fn offer_weights(&self, weights: &Weights) {
        if weights.lineage != self.session().lineage {
            return;
        }
        let mut held = self.weights.write().expect("weights lock");
        if held.as_ref().is_none_or(|held| weights.version > held.version) {
            *held = Some(weights.clone());
        }
        self.saw_version(weights.version);
    }

    /// The newest weights the relay holds (a cheap copy: the parameters are shared).
    pub(super) fn weights(&self) -> Option<Weights> {
        self.weights.read().expect("weights lock").clone()
    }
}

/// The session a registration reply describes; its settings are the learner's, so an error is the learner's.
fn session_of(reply: &RegisterReply) -> Result<Session, Status> {
    let scenario = ScenarioConfig::from_toml_str(&reply.scenario_toml)
        .map_err(|error| Status::internal(format!("the learner's scenario: {error}")))?;
    let training = TrainingConfig::from_toml_str(&reply.training_toml)
        .map_err(|error| Status::internal(format!("the learner's training settings: {error}")))?;
    let max_grad_norm = training.max_grad_norm;
    let bounds = StatsBounds::for_run(&RunConfig { scenario, training });
    if !bounds.relayed_sums {
        return Err(Status::failed_precondition(
            "the learner's batch_lr_scaling needs every gradient's own squares, which a relayed sum does not carry: \
             connect the actors straight to the learner",
        ));
    }
    Ok(Session { lineage: reply.lineage.clone(), bounds, max_grad_norm })
}

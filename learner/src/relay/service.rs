//! The relay's `vsn.v1.Learner` handlers: what the learner checks is checked here too (token, ids, rates,
//! fingerprint, lineage, gradient, statistics), then pushes go to the sum task and the rest is forwarded.

use std::sync::Arc;

use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use vsn_common::optim::clip_to_norm;
use vsn_proto::v1::learner_server::Learner;
use vsn_proto::v1::{
    Codec, GetWeightsReply, GetWeightsRequest, GradientPush, ModelFingerprint, PushReply, RegisterReply,
    RegisterRequest, StatusReply, StatusRequest, SubscribeRequest, Weights,
};

use super::RelayOptions;
use super::sum::Gradient;
use super::upstream::Upstream;
use crate::server::rate::{RateLimiter, StreamSlots};
use crate::server::service::{admit_actor, admit_client, client_identity, requested_codec};
use crate::server::validate::{Reason, check_actor_id, validate};
use crate::server::{Counters, PushLimits, WEIGHTS_BURST_SECONDS};

/// The state every handler shares.
pub(super) struct RelayService {
    upstream: Arc<Upstream>,
    fingerprint: ModelFingerprint,
    limits: PushLimits,
    rate: RateLimiter,
    host_rate: RateLimiter,
    weights_rate: RateLimiter,
    /// The calls forwarded to the learner (`Register`, `Status`, `GetWeights`), per client: no client of the
    /// host spends the relay's budget at the learner for the others.
    calls_rate: RateLimiter,
    /// Weight streams open, per client, as the learner bounds them.
    streams: Arc<StreamSlots>,
    /// The refusals made here, by reason (the learner's counters, of this process).
    counters: Arc<Counters>,
    sums: mpsc::Sender<Gradient>,
    shutdown: watch::Receiver<bool>,
}

impl RelayService {
    pub(super) fn new(
        upstream: Arc<Upstream>,
        options: &RelayOptions,
        counters: Arc<Counters>,
        sums: mpsc::Sender<Gradient>,
        shutdown: watch::Receiver<bool>,
    ) -> Self {
        Self {
            fingerprint: upstream.fingerprint.clone(),
            upstream,
            limits: options.limits,
            rate: RateLimiter::default(),
            host_rate: RateLimiter::default(),
            weights_rate: RateLimiter::default(),
            calls_rate: RateLimiter::default(),
            streams: Arc::default(),
            counters,
            sums,
            shutdown,
        }
    }

    fn checked_id(&self, id: &str) -> Result<(), Status> {
        check_actor_id(id).inspect_err(|_| self.counters.reject(Reason::ActorId))
    }

    /// The learner's per-client and per-actor push limits, here.
    fn admit(&self, client: Option<&str>, actor: &str) -> Result<(), Status> {
        admit_client(&self.host_rate, &self.limits, &self.counters, client)?;
        admit_actor(&self.rate, &self.limits, &self.counters, actor)
    }

    /// The per-client limit on calls forwarded to the learner: the weight-request rate of `limits`, with its
    /// burst (every actor of the host starting at once).
    fn admit_call(&self, client: Option<&str>, call: &str) -> Result<(), Status> {
        let rate = self.limits.max_host_weights_rate;
        let Some(client) = client else { return Ok(()) };
        if self.calls_rate.admit_burst(client, rate, rate * WEIGHTS_BURST_SECONDS).is_err() {
            self.counters.reject(Reason::WeightsRate);
            return Err(Status::resource_exhausted(format!(
                "{call} calls from {client} above the relay's limit of {rate} a second for one client"
            )));
        }
        Ok(())
    }

    fn stopped(&self) -> Status {
        Status::unavailable("the relay is stopping")
    }
}

#[tonic::async_trait]
impl Learner for RelayService {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let client = client_identity(&request);
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        self.admit_call(client.as_deref(), "Register")?;
        if let Err(mismatch) = self.fingerprint.check(request.fingerprint.as_ref()) {
            self.counters.reject(Reason::Fingerprint);
            return Err(Status::invalid_argument(mismatch.to_string()));
        }
        let reply = self.upstream.client().register(request).await?.into_inner();
        if reply.reproducible.is_some() {
            return Err(Status::failed_precondition(
                "the learner runs reproducibly: its actors must connect to it directly, not through a relay",
            ));
        }
        self.upstream.adopt(&reply)?;
        Ok(Response::new(reply))
    }

    async fn push_gradients(&self, request: Request<GradientPush>) -> Result<Response<PushReply>, Status> {
        let client = client_identity(&request);
        let push = request.into_inner();
        self.checked_id(&push.actor_id)?;
        self.admit(client.as_deref(), &push.actor_id)?;
        if push.relayed.is_some() {
            self.counters.reject(Reason::Relayed);
            return Err(Status::invalid_argument("a relay takes actors' own pushes, not another relay's sums"));
        }
        let with_weights = push.reply_with_weights;
        let session = self.upstream.session();
        let current = self.upstream.version();
        let mut accepted = validate(push, &self.fingerprint, &self.limits, &session.bounds, &session.lineage, current)
            .map_err(|refusal| {
                self.counters.reject(refusal.reason());
                refusal.status()
            })?;
        clip_to_norm(&mut accepted.gradient, accepted.norm, session.max_grad_norm);
        let (reply, answer) = oneshot::channel();
        let gradient = Gradient { accepted, lineage: session.lineage.clone(), with_weights, reply };
        self.sums.send(gradient).await.map_err(|_| self.stopped())?;
        let reply = answer.await.map_err(|_| self.stopped())??;
        Ok(Response::new(reply))
    }

    async fn get_weights(&self, request: Request<GetWeightsRequest>) -> Result<Response<GetWeightsReply>, Status> {
        let client = client_identity(&request);
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        self.admit_call(client.as_deref(), "GetWeights")?;
        let ours = Codec::try_from(self.fingerprint.codec).unwrap_or(Codec::F32Le);
        let codec = requested_codec(request.codec).inspect_err(|_| self.counters.reject(Reason::Codec))?;
        if codec != ours {
            // Not the codec the relay keeps: the learner answers it.
            return self.upstream.client().get_weights(request).await;
        }
        // The learner sends parameters only when they are newer than the relay's.
        let held = self.upstream.weights();
        let ask = GetWeightsRequest {
            actor_id: request.actor_id.clone(),
            codec: codec as i32,
            known_version: held.as_ref().map(|weights| weights.version),
        };
        let reply = self.upstream.client().get_weights(ask).await?.into_inner();
        if let Some(weights) = &reply.weights {
            self.upstream.offer_weights(weights);
        }
        let newest: Option<Weights> = self.upstream.weights().filter(|weights| weights.version >= reply.version);
        let Some(newest) = newest else {
            return Err(Status::unavailable(
                "the relay holds no weights of the learner's newest version yet; ask again",
            ));
        };
        let send = request.known_version != Some(newest.version);
        let rate = self.limits.max_host_weights_rate;
        if send
            && let Some(client) = &client
            && self.weights_rate.admit_burst(client, rate, rate * WEIGHTS_BURST_SECONDS).is_err()
        {
            self.counters.reject(Reason::WeightsRate);
            return Err(Status::resource_exhausted(format!(
                "weight requests from {client} above the limit of {rate} a second for one client"
            )));
        }
        Ok(Response::new(GetWeightsReply { version: newest.version, weights: send.then_some(newest) }))
    }

    type SubscribeWeightsStream = ReceiverStream<Result<Weights, Status>>;

    /// Forwarded stream for stream: the learner counts each actor's presence as its own, and a stream's end
    /// (the learner restarted) reaches the actor, which registers again.
    async fn subscribe_weights(
        &self,
        request: Request<SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let client = client_identity(&request).unwrap_or_default();
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        let slot = self.streams.take(&client, !request.presence_only).map_err(|bound| {
            self.counters.reject(Reason::Streams);
            Status::resource_exhausted(format!("{client} holds {bound} weight streams of this kind open at the relay"))
        })?;
        let mut upstream = self.upstream.client().subscribe_weights(request).await?.into_inner();
        let (sender, receiver) = mpsc::channel(2);
        let mut shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            // Held while the stream is open.
            let _slot = slot;
            loop {
                tokio::select! {
                    message = upstream.message() => match message {
                        Ok(Some(weights)) => {
                            if sender.send(Ok(weights)).await.is_err() {
                                break;
                            }
                        }
                        Ok(None) => break,
                        Err(status) => {
                            let _ = sender.send(Err(status)).await;
                            break;
                        }
                    },
                    () = sender.closed() => break,
                    () = async { let _ = shutdown.wait_for(|stopped| *stopped).await; } => break,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(receiver)))
    }

    async fn status(&self, request: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
        self.admit_call(client_identity(&request).as_deref(), "Status")?;
        self.upstream.client().status(request.into_inner()).await
    }
}

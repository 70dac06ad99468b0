//! The `vsn.v1.Learner` service: each RPC handler checks what it can, hands accepted gradients to the apply
//! thread and answers from the shared state.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use tokio::sync::{mpsc, oneshot, watch};
use tonic::{Request, Response, Status};
use vsn_proto::v1::learner_server::Learner;
use vsn_proto::v1::{
    Codec, GetWeightsReply, GetWeightsRequest, GradientPush, MemberConflict, MemberRefusal, ModelFingerprint,
    PushReply, RegisterReply, RegisterRequest, StatusReply, StatusRequest, SubscribeRequest,
};

use super::apply::ApplyMessage;
use super::auth::Role;
use super::counters::Counters;
use super::options::PushLimits;
use super::order::SlotTable;
use super::rate::{MAX_TRACKED_ACTORS, RateLimiter, RateRefusal};
use super::registrations::Registrations;
use super::validate::{Accepted, Reason, Refusal, check_actor_id, validate};
use super::weights::{self, WeightSnapshot, WeightStream};

/// The run config as the learner hands it to every actor that registers.
#[derive(Debug, Clone)]
pub(super) struct ConfigToml {
    /// The `[scenario]` table's keys.
    pub(super) scenario: String,
    /// The `[training]` table's keys.
    pub(super) training: String,
}

/// The state every handler shares.
pub(super) struct Service {
    pub(super) fingerprint: ModelFingerprint,
    pub(super) limits: PushLimits,
    pub(super) bounds: super::validate::StatsBounds,
    /// This learner start's lineage (see `RegisterReply.lineage`).
    pub(super) lineage: bytes::Bytes,
    pub(super) rate: RateLimiter,
    /// The same per client: the certificate's subject under mutual TLS, else the peer address.
    pub(super) host_rate: RateLimiter,
    /// Weight messages sent by `GetWeights`, per client.
    pub(super) weights_rate: RateLimiter,
    /// Weight streams open, per client.
    pub(super) streams: Arc<super::rate::StreamSlots>,
    /// The reproducible mode's actor slots; `None` when pushes are applied in order of arrival.
    pub(super) slots: Option<SlotTable>,
    pub(super) config_toml: ConfigToml,
    pub(super) counters: Arc<Counters>,
    pub(super) apply: mpsc::Sender<ApplyMessage>,
    /// Set when the apply thread ended with an error or a panic (not at a shutdown).
    pub(super) apply_failed: Arc<std::sync::atomic::AtomicBool>,
    pub(super) weights: watch::Receiver<Arc<WeightSnapshot>>,
    pub(super) shutdown: watch::Receiver<bool>,
    /// Which actors (and sessions) registered through which client: what a relay may speak for.
    pub(super) registrations: std::sync::Mutex<Registrations>,
    /// The clients told of already in the log, per kind of refusal: a refusal is logged once per client.
    pub(super) said: Said,
}

/// Clients whose refusal of one kind was logged already, so that a flood is logged once, not once a push.
#[derive(Debug, Default)]
pub(super) struct Said(std::sync::Mutex<std::collections::HashSet<(Reason, String)>>);

impl Said {
    /// Clients remembered; past them every refusal is logged again at debug level only.
    const MAX: usize = 4096;

    /// Whether `client`'s refusal for `reason` is the first logged (and so to log at warning level).
    pub(super) fn first(&self, reason: Reason, client: &str) -> bool {
        let mut said = self.0.lock().expect("said lock");
        said.len() < Self::MAX && said.insert((reason, client.to_owned()))
    }
}

/// The gRPC name of the learner service, as the health service reports it.
pub const LEARNER_SERVICE: &str = "vsn.v1.Learner";

/// What a push gets when the apply thread has stopped taking gradients: at a shutdown, or because it failed.
fn apply_stopped(failed: &std::sync::atomic::AtomicBool) -> Status {
    if !failed.load(std::sync::atomic::Ordering::SeqCst) {
        Status::unavailable("the learner is shutting down")
    } else {
        Status::unavailable(
            "the learner can no longer apply updates: its apply thread stopped (the learner's log says why) and \
             the learner is exiting",
        )
    }
}

/// Who sent `request`, as far as the client cannot choose it: the key of the per-client push limit and of a
/// client's share of the duplicate table. Under mutual TLS, the certificate's identity
/// ([`certificate_identity`]); else the peer's address ([`address_identity`]). A shared token names no one: every
/// actor of a run holds the same one.
pub(crate) fn client_identity<T>(request: &Request<T>) -> Option<String> {
    let certificate = request.peer_certs().and_then(|chain| chain.first().and_then(|leaf| certificate_identity(leaf)));
    certificate.or_else(|| request.remote_addr().map(|address| address_identity(address.ip())))
}

/// A client certificate's identity: its subject; for an empty subject, its subject alternative names; for
/// neither, its issuer and serial number (unique per issuing CA). An empty subject is said once, since a fleet
/// whose certificates share a subject also shares one push budget.
pub(super) fn certificate_identity(der: &[u8]) -> Option<String> {
    let (_, certificate) = x509_parser::parse_x509_certificate(der).ok()?;
    let subject = certificate.subject().to_string();
    if !subject.is_empty() {
        return Some(format!("certificate subject {subject:?}"));
    }
    static SAID: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    if !SAID.swap(true, Ordering::Relaxed) {
        tracing::warn!(
            "a client certificate has an empty subject: clients are told apart by their subject alternative names, \
             else by issuer and serial number; give each actor host a certificate subject of its own"
        );
    }
    let names = certificate
        .subject_alternative_name()
        .ok()
        .flatten()
        .map(|san| san.value.general_names.iter().map(|name| name.to_string()).collect::<Vec<_>>().join(", "));
    Some(match names.filter(|names| !names.is_empty()) {
        Some(names) => format!("certificate names {names:?}"),
        None => format!(
            "certificate serial {} of {:?}",
            certificate.raw_serial_as_string(),
            certificate.issuer().to_string()
        ),
    })
}

/// A peer address's identity: the IPv4 address, or the IPv6 /64 network (one host or site holds a whole /64, so
/// addresses rotated within it are one client). An IPv4 address mapped into IPv6 is the IPv4 address.
pub(super) fn address_identity(ip: std::net::IpAddr) -> String {
    match ip {
        std::net::IpAddr::V4(v4) => format!("host {v4}"),
        std::net::IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => format!("host {v4}"),
            None => {
                let network = std::net::Ipv6Addr::from(u128::from(v6) & !((1u128 << 64) - 1));
                format!("network {network}/64")
            }
        },
    }
}

/// The codec a weights request asks for (unset: f32), or its refusal.
pub(crate) fn requested_codec(codec: i32) -> Result<Codec, Status> {
    match Codec::try_from(codec) {
        Ok(Codec::Unspecified) => Ok(Codec::F32Le),
        Ok(codec) => Ok(codec),
        Err(_) => Err(Status::invalid_argument(format!("unknown codec {codec}"))),
    }
}

impl Service {
    /// `requested_codec`, counting a refusal.
    fn codec(&self, codec: i32) -> Result<Codec, Status> {
        requested_codec(codec).inspect_err(|_| self.counters.reject(Reason::Codec))
    }

    /// The weights of `snapshot` in `codec`, counted as sent.
    fn send_weights(&self, snapshot: &WeightSnapshot, codec: Codec) -> vsn_proto::v1::Weights {
        let message = snapshot.message(codec);
        self.counters.weights_sent(message.parameters.len());
        message
    }

    /// Refuses (and counts) an actor id over the length limit.
    fn checked_id(&self, id: &str) -> Result<(), Status> {
        check_actor_id(id).inspect_err(|_| self.counters.reject(Reason::ActorId))
    }

    /// The per-actor rate limit for `actor`.
    fn admit_actor(&self, actor: &str) -> Result<(), Status> {
        admit_actor(&self.rate, &self.limits, &self.counters, actor)
    }

    /// Counts a refusal and turns it into the actor's status.
    fn refuse(&self, refusal: &Refusal) -> Status {
        self.counters.reject(refusal.reason());
        refusal.status()
    }

    /// The refusal of a relayed sum from a client without the relay credential: counted, logged once per client.
    fn refuse_sum_role(&self, client: &str) -> Status {
        self.counters.reject(Reason::RelayRole);
        let why = "a relayed sum needs the relay credential (the learner's --relay-token-file, given only to \
                   relays): this client's credential is an actor's, which may push only its own gradients";
        if self.said.first(Reason::RelayRole, client) {
            tracing::warn!(%client, "relayed sum refused: the client holds no relay credential");
        } else {
            tracing::debug!(%client, "relayed sum refused: the client holds no relay credential");
        }
        Status::permission_denied(why)
    }

    /// A relayed sum none of which is applied because of the members `refused` (each counted already, with the
    /// status its own push would have had): the relay answers those and sends the others again.
    fn refuse_members(&self, client: &str, refused: Vec<(u32, Status)>, current: u64) -> PushReply {
        let first = refused.first().map(|(_, status)| status.message().to_owned()).unwrap_or_default();
        if self.said.first(Reason::NotRegistered, client) {
            tracing::warn!(%client, refused = refused.len(), %first, "relayed sum sent back: members refused on their own");
        } else {
            tracing::debug!(%client, refused = refused.len(), %first, "relayed sum sent back: members refused on their own");
        }
        let conflicts = refused
            .into_iter()
            .map(|(member, status)| MemberConflict {
                member,
                refused: Some(MemberRefusal { code: status.code() as i32, message: status.message().to_owned() }),
                ..MemberConflict::default()
            })
            .collect();
        PushReply { applied: false, version: current, conflicts, ..PushReply::default() }
    }

    /// What the relay `client` may speak for: every member registered through it with its session, then each at
    /// its actor's push rate. `None` when every member passes; else the reply that sends the sum back with the
    /// members refused (a rate is spent only once every member is known).
    fn admit_members(&self, client: &str, accepted: &mut Accepted, current: u64) -> Option<PushReply> {
        let now = std::time::Instant::now();
        let mut refused = Vec::new();
        {
            let mut registrations = self.registrations.lock().expect("registrations lock");
            for (index, member) in accepted.relayed.iter().enumerate() {
                let session = member.id.as_ref().map_or(&[][..], |id| &id.session);
                if let Err(unknown) = registrations.member(client, &member.actor_id, session, now) {
                    self.counters.reject(Reason::NotRegistered);
                    refused.push((index as u32, Status::permission_denied(unknown.to_string())));
                }
            }
        }
        if refused.is_empty() {
            for (index, member) in accepted.relayed.iter().enumerate() {
                if let Err(status) = self.admit_actor(&member.actor_id) {
                    refused.push((index as u32, status));
                }
            }
        }
        (!refused.is_empty()).then(|| self.refuse_members(client, refused, current))
    }

    /// Keys the push's identities (and its members') by `client`, the identity that made them, with the other
    /// paths their sessions registered through.
    fn key_identities(&self, client: &str, accepted: &mut Accepted) {
        accepted.client = client.to_owned();
        let registrations = self.registrations.lock().expect("registrations lock");
        if let Some(id) = &mut accepted.id {
            id.client = client.to_owned();
            // A relay's sum has a session of the relay's own, which registered nowhere.
            if accepted.relayed.is_empty() {
                accepted.paths = registrations.other_paths(&id.session, client);
            }
        }
        for member in &mut accepted.relayed {
            if let Some(id) = &mut member.id {
                id.client = client.to_owned();
                member.paths = registrations.other_paths(&id.session, client);
            }
        }
    }
}

#[tonic::async_trait]
impl Learner for Service {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let client = client_identity(&request).unwrap_or_default();
        let role = Role::of(&request);
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        if request.session.len() > super::dedup::MAX_SESSION_BYTES {
            self.counters.reject(Reason::PushId);
            return Err(Refusal::PushId(request.session.len()).status());
        }
        if let Err(mismatch) = self.fingerprint.check(request.fingerprint.as_ref()) {
            self.counters.reject(Reason::Fingerprint);
            tracing::warn!(actor = %request.actor_id, %mismatch, "registration refused");
            return Err(Status::invalid_argument(mismatch.to_string()));
        }
        let reproducible = match &self.slots {
            Some(table) => Some(table.assign(&request.actor_id).map_err(|taken| {
                tracing::warn!(actor = %request.actor_id, %taken, "registration refused");
                Status::failed_precondition(taken.to_string())
            })?),
            None => None,
        };
        let relay = role == Role::Relay;
        self.registrations.lock().expect("registrations lock").register(
            &client,
            relay,
            &request.actor_id,
            &request.session,
            std::time::Instant::now(),
        );
        tracing::info!(actor = %request.actor_id, %client, relay, slot = reproducible.as_ref().map(|r| r.slot), "actor registered");
        Ok(Response::new(RegisterReply {
            version: self.weights.borrow().version,
            scenario_toml: self.config_toml.scenario.clone(),
            training_toml: self.config_toml.training.clone(),
            lineage: self.lineage.clone(),
            reproducible,
        }))
    }

    async fn push_gradients(&self, request: Request<GradientPush>) -> Result<Response<PushReply>, Status> {
        let client = client_identity(&request);
        let role = Role::of(&request);
        let push = request.into_inner();
        let with_weights = push.reply_with_weights;
        let relayed = push.relayed.is_some();
        self.checked_id(&push.actor_id)?;
        admit_client(&self.host_rate, &self.limits, &self.counters, client.as_deref())?;
        if relayed && self.slots.is_some() {
            self.counters.reject(Reason::Relayed);
            return Err(Status::failed_precondition(
                "a reproducible run takes each slot's pushes in turn, not relayed sums: connect its actors straight \
                 to the learner",
            ));
        }
        let client = client.unwrap_or_default();
        if relayed && role != Role::Relay {
            return Err(self.refuse_sum_role(&client));
        }
        let slot = match &self.slots {
            // The order itself holds each slot to its turn, and a rate refusal would put the actor out of step.
            Some(table) => Some(table.slot_of(&push.actor_id).ok_or_else(|| {
                Status::failed_precondition(format!(
                    "actor {:?} has no slot in this reproducible run: register first",
                    push.actor_id
                ))
            })?),
            // A relay's sum is limited by its members, each at its actor's rate.
            None if relayed => None,
            None => {
                self.admit_actor(&push.actor_id)?;
                None
            }
        };
        let current = self.weights.borrow().version;
        let bytes = push.gradient.len();
        let mut accepted = match validate(push, &self.fingerprint, &self.limits, &self.bounds, &self.lineage, current) {
            Ok(accepted) => accepted,
            Err(Refusal::Members(refused)) => {
                let refused = refused.into_iter().map(|(index, refusal)| (index, self.refuse(&refusal))).collect();
                return Ok(Response::new(self.refuse_members(&client, refused, current)));
            }
            Err(refusal) => return Err(self.refuse(&refusal)),
        };
        if relayed && let Some(reply) = self.admit_members(&client, &mut accepted, current) {
            return Ok(Response::new(reply));
        }
        self.counters.gradient_bytes(bytes);
        accepted.slot = slot;
        self.key_identities(&client, &mut accepted);
        let (reply, answer) = oneshot::channel();
        hand_over(&self.apply, &self.counters, ApplyMessage::Gradient(accepted, reply))
            .await
            .map_err(|_| apply_stopped(&self.apply_failed))?;
        let outcome = answer.await.map_err(|_| apply_stopped(&self.apply_failed))??;
        let mut reply = outcome.reply;
        if with_weights {
            // The learner's codec: the fingerprint check made it the actor's too.
            let codec = Codec::try_from(self.fingerprint.codec).unwrap_or(Codec::F32Le);
            reply.weights = Some(self.send_weights(&outcome.snapshot, codec));
        }
        Ok(Response::new(reply))
    }

    async fn get_weights(&self, request: Request<GetWeightsRequest>) -> Result<Response<GetWeightsReply>, Status> {
        let client = client_identity(&request);
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        let codec = self.codec(request.codec)?;
        let snapshot = self.weights.borrow().clone();
        let send = request.known_version != Some(snapshot.version);
        let rate = self.limits.max_host_weights_rate;
        if send
            && let Some(client) = &client
            && self.weights_rate.admit_burst(client, rate, rate * super::WEIGHTS_BURST_SECONDS).is_err()
        {
            self.counters.reject(Reason::WeightsRate);
            return Err(Status::resource_exhausted(format!(
                "weight requests from {client} above the limit of {rate} a second for one client"
            )));
        }
        let weights = send.then(|| self.send_weights(&snapshot, codec));
        Ok(Response::new(GetWeightsReply { version: snapshot.version, weights }))
    }

    type SubscribeWeightsStream = WeightStream;

    async fn subscribe_weights(
        &self,
        request: Request<SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        let client = client_identity(&request).unwrap_or_default();
        let request = request.into_inner();
        self.checked_id(&request.actor_id)?;
        let codec = self.codec(request.codec)?;
        let slot = self.streams.take(&client, !request.presence_only).map_err(|bound| {
            self.counters.reject(Reason::Streams);
            let kind = if request.presence_only { "presence-only" } else { "full" };
            Status::resource_exhausted(format!(
                "{client} holds {bound} {kind} weight streams open, as many as one client may"
            ))
        })?;
        let stream = weights::subscribe(
            slot,
            self.weights.clone(),
            codec,
            request.presence_only,
            request.actor_id,
            self.counters.clone(),
            self.shutdown.clone(),
        );
        Ok(Response::new(stream))
    }

    async fn status(&self, _request: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
        let counters = &self.counters;
        let (missing_slots, missing_slots_s) = counters.missing_slots.lock().expect("counters lock").clone();
        Ok(Response::new(StatusReply {
            version: counters.version.load(Ordering::Relaxed),
            updates_applied: counters.updates_applied.load(Ordering::Relaxed),
            stale_dropped: counters.stale_dropped.load(Ordering::Relaxed),
            rejected: counters.rejected.load(Ordering::Relaxed),
            actors_connected: counters.presence_streams.load(Ordering::Relaxed) as u32,
            actors_pushing: counters.actors_pushing.load(Ordering::Relaxed) as u32,
            batch_target: counters.batch_target.load(Ordering::Relaxed) as u32,
            agent_steps: counters.agent_steps.load(Ordering::Relaxed),
            episodes: counters.episodes.load(Ordering::Relaxed),
            captured: counters.captured.load(Ordering::Relaxed),
            appeared: counters.appeared.load(Ordering::Relaxed),
            pushes_applied: counters.pushes_applied.load(Ordering::Relaxed),
            pushes_received: counters.pushes_received.load(Ordering::Relaxed),
            gradients_dropped: counters.gradients_dropped(),
            missing_slots,
            missing_slots_s,
        }))
    }
}

/// The per-client push limit of `limits` on `host_rate` for `client` (when known), a refusal counted: what the
/// learner and a relay check first of every push.
pub(crate) fn admit_client(
    host_rate: &RateLimiter,
    limits: &PushLimits,
    counters: &Counters,
    client: Option<&str>,
) -> Result<(), Status> {
    let Some(client) = client else { return Ok(()) };
    if host_rate.admit(client, limits.max_host_push_rate).is_err() {
        counters.reject(Reason::HostRate);
        return Err(Status::resource_exhausted(format!(
            "pushes from {client} above the limit of {} pushes/s for one client",
            limits.max_host_push_rate
        )));
    }
    Ok(())
}

/// The per-actor push limit of `limits` on `rate` for `actor`, a refusal counted (the learner's and a relay's).
pub(crate) fn admit_actor(
    rate: &RateLimiter,
    limits: &PushLimits,
    counters: &Counters,
    actor: &str,
) -> Result<(), Status> {
    match rate.admit(actor, limits.max_push_rate) {
        Ok(()) => Ok(()),
        Err(RateRefusal::OverRate) => {
            counters.reject(Reason::Rate);
            Err(Status::resource_exhausted(format!(
                "push rate of actor {actor:?} above the limit of {} pushes/s",
                limits.max_push_rate
            )))
        }
        Err(RateRefusal::TooManyActors) => {
            counters.reject(Reason::TooManyActors);
            Err(Status::resource_exhausted(format!(
                "{MAX_TRACKED_ACTORS} other actors pushed within the last second; try again"
            )))
        }
    }
}

/// Hands `message` (a push) to the apply thread, counted in `pushes_queued` while it is handed or waits in the
/// queue. The count is made before the send, so that the pushes the apply thread took are never more than those
/// counted, and undone when the send does not complete: a handler cancelled while the queue is full (its
/// client's deadline, a disconnect) drops the send with its message, which the apply thread never sees, so a
/// count left behind would leave `pushes_waiting` above 0 for good and the watchdog would call an idle learner
/// stalled.
pub(super) async fn hand_over(
    apply: &mpsc::Sender<ApplyMessage>,
    counters: &Counters,
    message: ApplyMessage,
) -> Result<(), mpsc::error::SendError<ApplyMessage>> {
    /// Undoes the count unless the send completed.
    struct Handing<'a> {
        queued: &'a std::sync::atomic::AtomicU64,
        handed: bool,
    }
    impl Drop for Handing<'_> {
        fn drop(&mut self) {
            if !self.handed {
                self.queued.fetch_sub(1, Ordering::SeqCst);
            }
        }
    }
    let mut handing = Handing { queued: &counters.pushes_queued, handed: false };
    counters.pushes_queued.fetch_add(1, Ordering::SeqCst);
    apply.send(message).await?;
    handing.handed = true;
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicBool;
    use std::time::Duration;

    use super::*;
    use vsn_common::a3c::RolloutStats;

    #[test]
    fn ipv6_peers_are_one_client_per_64_network_and_ipv4_ones_per_address() {
        let ip = |text: &str| text.parse::<std::net::IpAddr>().unwrap();
        assert_eq!(address_identity(ip("192.0.2.7")), "host 192.0.2.7");
        assert_eq!(address_identity(ip("::ffff:192.0.2.7")), "host 192.0.2.7");
        let network = "network 2001:db8:1:2::/64";
        assert_eq!(address_identity(ip("2001:db8:1:2::1")), network);
        assert_eq!(address_identity(ip("2001:db8:1:2:ffff:1234:5678:9abc")), network, "rotated within the /64");
        assert_ne!(address_identity(ip("2001:db8:1:3::1")), network);
    }

    #[test]
    fn a_push_refused_because_the_apply_thread_failed_says_so() {
        let failed = apply_stopped(&AtomicBool::new(true));
        assert_eq!(failed.code(), tonic::Code::Unavailable);
        assert!(failed.message().contains("can no longer apply updates"), "{failed:?}");
        let stopping = apply_stopped(&AtomicBool::new(false));
        assert_eq!((stopping.code(), stopping.message()), (tonic::Code::Unavailable, "the learner is shutting down"));
    }

    #[tokio::test]
    async fn handlers_cancelled_against_a_full_queue_leave_no_push_counted_as_waiting() {
        let counters = Counters::default();
        let (apply, mut queue) = mpsc::channel(1);
        hand_over(&apply, &counters, ApplyMessage::Stop).await.unwrap();
        assert_eq!(counters.pushes_waiting(), 1, "one in the queue");
        // The queue is full and nothing takes from it, so each send waits until its handler is cancelled (a
        // client's deadline): whatever the machine's speed, none of them completes.
        for _ in 0..5 {
            let send = hand_over(&apply, &counters, ApplyMessage::Stop);
            assert!(tokio::time::timeout(Duration::from_millis(20), send).await.is_err(), "the queue is full");
        }
        assert_eq!(counters.pushes_waiting(), 1, "the cancelled hand-overs are not counted");
        // The apply thread takes the one in the queue: nothing waits, so the watchdog sees an idle learner.
        assert!(matches!(queue.recv().await, Some(ApplyMessage::Stop)));
        counters.taken();
        counters.received(&RolloutStats::default());
        assert_eq!(counters.pushes_waiting(), 0);
        // A send to a thread that is gone is not counted either.
        drop(queue);
        assert!(hand_over(&apply, &counters, ApplyMessage::Stop).await.is_err());
        assert_eq!(counters.pushes_waiting(), 0);
    }
}

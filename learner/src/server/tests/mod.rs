//! The server in this process on port 0, driven over real gRPC: what needs no separate process. This module holds
//! the helpers; `serving` the paths of a healthy run (register, push, weights, duplicates, rate limits),
//! `batches` how pushes become updates, `failures` what the learner does when something breaks, `trust` what a
//! relay may speak for.

use tokio::sync::oneshot;
use tonic::transport::Endpoint;
use vsn_common::config::RunConfig;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::Codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{GradientPush, RegisterRequest, StatusRequest, SubscribeRequest};

use super::watchdog::StallWatch;
use super::*;
use std::time::Duration;

mod batches;
mod failures;
mod serving;
mod trust;

/// The relays' credential of [`options`].
pub(super) const RELAY_TOKEN: &str = "relay-secret";

pub(super) fn options(run_dir: &std::path::Path) -> ServeOptions {
    ServeOptions {
        run_dir: run_dir.to_owned(),
        config: RunConfig::default(),
        aggregation: AggregationRule { max_staleness: 1, ..AggregationRule::default() },
        checkpoint_every: 0,
        keep_checkpoints: 3,
        max_checkpoint_failures: 10,
        apply_stall_limit: Duration::from_secs(30),
        codec: Codec::F32Le,
        fresh: false,
        seed: 0,
        limits: PushLimits::default(),
        token: Some("secret".into()),
        relay_token: Some(RELAY_TOKEN.into()),
        tls: None,
        reproducible: None,
        tensorboard: true,
        live_eval: LiveEval { every: None, render_every: None, episodes: 1, first_seed: 1 },
    }
}

pub(super) fn push(base_version: u64) -> GradientPush {
    push_of("in-process", base_version, 0.01)
}

/// A push of `actor` from `base_version` with a gradient of `value` in every parameter.
pub(super) fn push_of(actor: &str, base_version: u64, value: f32) -> GradientPush {
    GradientPush {
        actor_id: actor.into(),
        fingerprint: Some(fingerprint(Codec::F32Le)),
        base_version,
        gradient: codec::encode(&vec![value; PARAMETER_COUNT], Codec::F32Le).into(),
        stats: Some(vsn_proto::v1::RolloutStats { agent_steps: 160, ..Default::default() }),
        reply_with_weights: false,
        id: None,
        lineage: Default::default(),
        relayed: None,
    }
}

/// Polls `done` until it holds, at most 60 s.
pub(super) async fn eventually(what: &str, done: impl Fn() -> bool) {
    let start = std::time::Instant::now();
    while !done() {
        assert!(start.elapsed() < std::time::Duration::from_secs(60), "timed out waiting for {what}");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

/// Waits (at most 60 s) until the health watch says `wanted`.
pub(super) async fn health_turns(
    watch: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>,
    wanted: tonic_health::pb::health_check_response::ServingStatus,
) {
    let turned = async { while watch.message().await.unwrap().expect("the watch goes on").status() != wanted {} };
    tokio::time::timeout(std::time::Duration::from_secs(60), turned).await.expect("the health status turns");
}

/// A learner on port 0 as the tests hold it: its address, a client, its counters, its stop and task, and the
/// actors' presence streams.
pub(super) type LearnerUnderTest = (
    std::net::SocketAddr,
    LearnerClient<tonic::transport::Channel>,
    Arc<Counters>,
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<Checkpoint>>,
    Vec<tonic::Streaming<vsn_proto::v1::Weights>>,
);

/// A learner of `aggregation` on port 0 with `actors` presence streams open; its client, counters, stop and
/// task, and the streams.
pub(super) async fn learner_with_actors(
    dir: &std::path::Path,
    aggregation: AggregationRule,
    actors: usize,
) -> (
    LearnerClient<tonic::transport::Channel>,
    Arc<Counters>,
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<Checkpoint>>,
    Vec<tonic::Streaming<vsn_proto::v1::Weights>>,
) {
    let (_, client, counters, stop, server, presence) = learner_at(dir, aggregation, actors).await;
    (client, counters, stop, server, presence)
}

/// [`learner_with_actors`], and the learner's address first.
pub(super) async fn learner_at(dir: &std::path::Path, aggregation: AggregationRule, actors: usize) -> LearnerUnderTest {
    learner_with(ServeOptions { token: None, aggregation, ..options(dir) }, actors).await
}

/// [`learner_at`] with `options`.
pub(super) async fn learner_with(options: ServeOptions, actors: usize) -> LearnerUnderTest {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let learner = prepare(options).unwrap();
    let counters = learner.counters.clone();
    let server = tokio::spawn(learner.serve(listener, async {
        let _ = stop_signal.await;
    }));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let client = LearnerClient::new(channel);
    let mut presence = Vec::new();
    for n in 0..actors {
        let request =
            SubscribeRequest { actor_id: format!("actor-{n}"), codec: Codec::F32Le as i32, presence_only: true };
        presence.push(client.clone().subscribe_weights(request).await.unwrap().into_inner());
    }
    eventually("the actors connected", || counters.presence_streams.load(Ordering::Relaxed) == actors).await;
    (address, client, counters, stop, server, presence)
}

/// A client that may carry a token.
pub(super) type TokenClient = LearnerClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, vsn_proto::transport::AuthToken>,
>;

/// A client of the learner at `address` carrying `token`, connected from loopback address `from` (127.0.0.2, …:
/// the learner tells clients apart by their address).
pub(super) async fn client_from(address: std::net::SocketAddr, from: &str, token: Option<&str>) -> TokenClient {
    let endpoint = Endpoint::from_shared(format!("http://{address}")).unwrap();
    let channel = endpoint.local_address(Some(from.parse().unwrap())).connect().await.unwrap();
    LearnerClient::with_interceptor(channel, vsn_proto::transport::AuthToken::new(token).unwrap())
}

/// A client holding the relay credential ([`RELAY_TOKEN`]), connected from `from`.
pub(super) async fn relay_client(address: std::net::SocketAddr, from: &str) -> TokenClient {
    client_from(address, from, Some(RELAY_TOKEN)).await
}

/// Registers `actor` with push session `session` through `client` (a relay's, when it holds the credential).
pub(super) async fn register_through(client: &mut TokenClient, actor: &str, session: &[u8]) {
    let request = RegisterRequest {
        actor_id: actor.into(),
        fingerprint: Some(fingerprint(Codec::F32Le)),
        session: session.to_vec().into(),
    };
    client.register(request).await.unwrap();
}

/// Sends `push` through `client` (asking for the weights) as a task of its own.
pub(super) fn send_from(
    client: &TokenClient,
    push: GradientPush,
) -> tokio::task::JoinHandle<std::result::Result<tonic::Response<vsn_proto::v1::PushReply>, tonic::Status>> {
    let mut client = client.clone();
    tokio::spawn(async move { client.push_gradients(GradientPush { reply_with_weights: true, ..push }).await })
}

/// Sends `push` (asking for the weights) as a task of its own.
pub(super) fn send(
    client: &LearnerClient<tonic::transport::Channel>,
    push: GradientPush,
) -> tokio::task::JoinHandle<std::result::Result<tonic::Response<vsn_proto::v1::PushReply>, tonic::Status>> {
    let mut client = client.clone();
    tokio::spawn(async move { client.push_gradients(GradientPush { reply_with_weights: true, ..push }).await })
}

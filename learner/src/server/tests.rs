//! The server in this process on port 0, driven over real gRPC: what needs no separate process.

use tokio::sync::oneshot;
use tonic::transport::Endpoint;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{GradientPush, RegisterRequest, StatusRequest, SubscribeRequest};

use super::run_files::config_changes;
use super::watchdog::StallWatch;
use super::*;
use std::time::Duration;

fn options(run_dir: &std::path::Path) -> ServeOptions {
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
        tls: None,
        reproducible: None,
        tensorboard: true,
        live_eval: LiveEval { every: None, render_every: None, episodes: 1, first_seed: 1 },
    }
}

fn push(base_version: u64) -> GradientPush {
    push_of("in-process", base_version, 0.01)
}

/// A push of `actor` from `base_version` with a gradient of `value` in every parameter.
fn push_of(actor: &str, base_version: u64, value: f32) -> GradientPush {
    GradientPush {
        actor_id: actor.into(),
        fingerprint: Some(fingerprint(Codec::F32Le)),
        base_version,
        gradient: codec::encode(&vec![value; PARAMETER_COUNT], Codec::F32Le).into(),
        stats: Some(vsn_proto::v1::RolloutStats { agent_steps: 160, ..Default::default() }),
        reply_with_weights: false,
        id: None,
        lineage: Default::default(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_on_port_0_registers_applies_streams_drops_stale_and_checkpoints_at_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let server = tokio::spawn(run(listener, options(dir.path()), async {
        let _ = stop_signal.await;
    }));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();

    let mut anonymous = LearnerClient::new(channel.clone());
    let refused = anonymous.status(StatusRequest {}).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unauthenticated, "{refused:?}");

    let mut client = LearnerClient::with_interceptor(channel, |mut request: tonic::Request<()>| {
        request.metadata_mut().insert("authorization", "Bearer secret".parse().unwrap());
        Ok(request)
    });
    let register = RegisterRequest { actor_id: "in-process".into(), fingerprint: Some(fingerprint(Codec::F32Le)) };
    let registered = client.register(register).await.unwrap().into_inner();
    assert_eq!(registered.version, 0);
    assert_eq!(vsn_common::ScenarioConfig::from_toml_str(&registered.scenario_toml).unwrap(), Default::default());

    let subscribe =
        SubscribeRequest { actor_id: "in-process".into(), codec: Codec::F32Le as i32, presence_only: false };
    let mut stream = client.subscribe_weights(subscribe).await.unwrap().into_inner();
    assert_eq!(stream.message().await.unwrap().unwrap().version, 0);

    let reply = client.push_gradients(push(0)).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 1));
    let weights = stream.message().await.unwrap().unwrap();
    assert_eq!(weights.version, 1, "the new version is streamed");
    assert_eq!(codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).unwrap().len(), PARAMETER_COUNT);
    let reply = client.push_gradients(push(0)).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 2), "1 version old is within --max-staleness 1");
    let reply = client.push_gradients(push(0)).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (false, 2), "2 versions old is dropped");
    let refused = client.push_gradients(push(3)).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::FailedPrecondition, "{refused:?}");

    let status = client.status(StatusRequest {}).await.unwrap().into_inner();
    assert_eq!((status.version, status.updates_applied, status.stale_dropped), (2, 2, 1));
    assert_eq!((status.rejected, status.actors_connected), (2, 1), "the missing token and the future version");

    // Connections still open would hold the graceful shutdown for its grace period.
    drop((stream, client, anonymous));
    stop.send(()).unwrap();
    let last = server.await.unwrap().unwrap();
    assert_eq!(last.version, 2);
    let saved = checkpoint::list(&dir.path().join("checkpoints")).unwrap();
    assert_eq!(saved.iter().map(|(version, _)| *version).collect::<Vec<_>>(), [2], "the final checkpoint");
    assert_eq!(checkpoint::load(&saved[0].1).unwrap(), last);
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    let record: MetricsRecord = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!((record.updates, record.stale_dropped, record.rejected), (2, 1, 2));
    let by_reason: Vec<(&str, u64)> = record.rejected_by_reason.iter().map(|(r, n)| (r.as_str(), *n)).collect();
    assert_eq!(by_reason, [("future_version", 1), ("token", 1)]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weights_come_with_push_replies_and_get_weights_and_are_counted() {
    use vsn_proto::v1::GetWeightsRequest;
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let options = ServeOptions { token: None, ..options(dir.path()) };
    let server = tokio::spawn(run(listener, options, async {
        let _ = stop_signal.await;
    }));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel);

    // A presence-only stream counts the actor and sends nothing, however many versions pass.
    let presence = SubscribeRequest { actor_id: "in-process".into(), codec: Codec::F32Le as i32, presence_only: true };
    let mut stream = client.subscribe_weights(presence).await.unwrap().into_inner();

    let fetched = client.get_weights(GetWeightsRequest { known_version: None, ..Default::default() }).await;
    let fetched = fetched.unwrap().into_inner();
    assert_eq!((fetched.version, fetched.weights.as_ref().map(|w| w.version)), (0, Some(0)));
    let unchanged = client.get_weights(GetWeightsRequest { known_version: Some(0), ..Default::default() }).await;
    assert_eq!(unchanged.unwrap().into_inner().weights, None, "no parameters for the version the caller holds");

    let reply = client.push_gradients(GradientPush { reply_with_weights: true, ..push(0) }).await.unwrap();
    let reply = reply.into_inner();
    let weights = reply.weights.expect("the reply carries the weights");
    assert_eq!((reply.applied, reply.version, weights.version), (true, 1, 1));
    let params = codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).unwrap();
    assert_ne!(
        params,
        codec::decode(&fetched.weights.unwrap().parameters, Codec::F32Le as i32, PARAMETER_COUNT).unwrap()
    );
    let reply = client.push_gradients(push(1)).await.unwrap().into_inner();
    assert_eq!((reply.version, reply.weights), (2, None), "no weights unless asked for");
    let dropped = client.push_gradients(GradientPush { reply_with_weights: true, ..push(0) }).await.unwrap();
    let dropped = dropped.into_inner();
    assert!(!dropped.applied);
    assert_eq!(dropped.weights.map(|w| w.version), Some(2), "a dropped push gets the newest weights too");

    let status = client.status(StatusRequest {}).await.unwrap().into_inner();
    assert_eq!(status.actors_connected, 1, "the presence stream counts");
    let nothing = tokio::time::timeout(std::time::Duration::from_millis(200), stream.message()).await;
    assert!(nothing.is_err(), "the presence stream sent {nothing:?}");

    drop((stream, client));
    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    let record: MetricsRecord = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    // GetWeights once with parameters, two push replies: three messages of the whole f32 vector.
    assert_eq!(record.weight_messages_sent, 3);
    assert_eq!(record.weight_bytes_sent, 3 * 4 * PARAMETER_COUNT as u64);
}

/// Polls `done` until it holds, at most 60 s.
async fn eventually(what: &str, done: impl Fn() -> bool) {
    let start = std::time::Instant::now();
    while !done() {
        assert!(start.elapsed() < std::time::Duration::from_secs(60), "timed out waiting for {what}");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

/// Waits (at most 60 s) until the health watch says `wanted`.
async fn health_turns(
    watch: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>,
    wanted: tonic_health::pb::health_check_response::ServingStatus,
) {
    let turned = async { while watch.message().await.unwrap().expect("the watch goes on").status() != wanted {} };
    tokio::time::timeout(std::time::Duration::from_secs(60), turned).await.expect("the health status turns");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_update_that_turns_the_optimizer_state_non_finite_is_never_published_and_stops_the_learner() {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_check_response::ServingStatus as Health;
    use tonic_health::pb::health_client::HealthClient;

    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    // No clip and no norm limit: a finite gradient of 1e20 passes validation, and its square overflows f32.
    let mut config = RunConfig::default();
    config.training.max_grad_norm = 0.0;
    let limits = PushLimits { max_gradient_norm: 0.0, ..PushLimits::default() };
    let prepared = prepare(ServeOptions { token: None, config, limits, ..options(dir.path()) }).unwrap();
    let weights = prepared.service.weights.clone();
    let server = tokio::spawn(prepared.serve(listener, std::future::pending()));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    let mut liveness = health.watch(HealthCheckRequest { service: String::new() }).await.unwrap().into_inner();
    health_turns(&mut liveness, Health::Serving).await;
    let mut client = LearnerClient::new(channel);
    assert!(client.push_gradients(push(0)).await.unwrap().into_inner().applied);

    let refused = client.push_gradients(push_of("in-process", 1, 1e20)).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    assert!(refused.message().contains("can no longer apply updates"), "{refused:?}");
    assert_eq!(weights.borrow().version, 1, "the non-finite update is never published");
    // Liveness turns NOT_SERVING and the server stops with the reason.
    health_turns(&mut liveness, Health::NotServing).await;
    let ended = tokio::time::timeout(std::time::Duration::from_secs(30), server).await.expect("the server stops");
    let error = ended.unwrap().expect_err("a failed apply thread is an error");
    assert!(format!("{error:#}").contains("made the optimizer state non-finite"), "{error:#}");
    assert!(checkpoint::list(&dir.path().join("checkpoints")).unwrap().is_empty(), "nothing non-finite is saved");
}

#[test]
fn the_watchdog_sees_a_stall_only_while_pushes_wait_and_nothing_moves() {
    let t0 = std::time::Instant::now();
    let at = |ms: u64| t0 + Duration::from_millis(ms);
    let mut watch = StallWatch::new(Duration::from_secs(1), (0, 0), t0);
    // Nothing waits: never a stall, however long nothing moves.
    assert_eq!(watch.observe((0, 0), 0, at(5_000)), None);
    // Pushes wait and nothing moves: a stall once the limit has passed, said once.
    assert_eq!(watch.observe((0, 0), 3, at(5_500)), None);
    assert_eq!(watch.observe((0, 0), 3, at(6_100)), Some(true));
    assert_eq!(watch.observe((0, 0), 3, at(9_000)), None);
    // The thread takes a push: SERVING again, said once.
    assert_eq!(watch.observe((1, 0), 2, at(9_100)), Some(false));
    assert_eq!(watch.observe((1, 0), 2, at(9_200)), None);
    // Progress that goes on keeps it serving.
    for step in 0..20 {
        assert_eq!(watch.observe((2 + step, step), 2, at(9_300 + step * 900)), None);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_that_cannot_be_written_is_counted_and_retried_while_training_goes_on() {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_check_response::ServingStatus as Health;
    use tonic_health::pb::health_client::HealthClient;

    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let options = ServeOptions { checkpoint_every: 2, token: None, ..options(dir.path()) };
    let prepared = prepare(options).unwrap();
    let counters = prepared.counters.clone();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let server = tokio::spawn(prepared.serve(listener, async {
        let _ = stop_signal.await;
    }));
    // A file stands where the checkpoint folder goes: every write fails until it is gone.
    let checkpoints = dir.path().join("checkpoints");
    std::fs::write(&checkpoints, b"not a folder").unwrap();
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel.clone());
    for version in 0..6 {
        let reply = client.push_gradients(push(version)).await.unwrap().into_inner();
        assert_eq!((reply.applied, reply.version), (true, version + 1), "training goes on");
    }
    // Each reply goes out before its version's checkpoint is tried: wait for the third try (versions 2, 4, 6).
    let failures = || counters.checkpoint_failures.load(Ordering::Relaxed);
    eventually("three failed checkpoint writes", || failures() == 3).await;
    let status = HealthClient::new(channel).check(HealthCheckRequest { service: String::new() }).await.unwrap();
    assert_eq!(status.into_inner().status(), Health::Serving);
    // Space again: the next interval writes it.
    std::fs::remove_file(&checkpoints).unwrap();
    for version in 6..8 {
        assert!(client.push_gradients(push(version)).await.unwrap().into_inner().applied);
    }
    let newest = || vsn_artifacts::checkpoint::list(&checkpoints).unwrap().first().map(|(v, _)| *v);
    eventually("the checkpoint of version 8", || newest() == Some(8)).await;
    assert_eq!(failures(), 3);
    let _ = stop.send(());
    assert_eq!(server.await.unwrap().unwrap().version, 8);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_sent_twice_is_applied_once_and_answered_with_its_first_outcome() {
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let aggregation = AggregationRule { max_staleness: 0, ..AggregationRule::default() };
    let options = ServeOptions { token: None, aggregation, ..options(dir.path()) };
    let server = tokio::spawn(run(listener, options, async {
        let _ = stop_signal.await;
    }));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel);
    let with_id = |base: u64, sequence: u64| GradientPush {
        id: Some(vsn_proto::v1::PushId { session: b"s".to_vec().into(), sequence }),
        ..push(base)
    };
    let first = client.push_gradients(with_id(0, 1)).await.unwrap().into_inner();
    assert_eq!((first.applied, first.version, first.duplicate), (true, 1, false));
    let again = client.push_gradients(with_id(0, 1)).await.unwrap().into_inner();
    assert_eq!((again.applied, again.version, again.duplicate), (true, 1, true), "its first outcome");
    // A dropped push is remembered as dropped.
    let stale = client.push_gradients(with_id(0, 2)).await.unwrap().into_inner();
    assert_eq!((stale.applied, stale.duplicate), (false, false));
    let stale_again = client.push_gradients(with_id(0, 2)).await.unwrap().into_inner();
    assert_eq!((stale_again.applied, stale_again.version, stale_again.duplicate), (false, 1, true));
    // Pushes without an id are applied as they come.
    assert!(client.push_gradients(push(1)).await.unwrap().into_inner().applied);
    let status = client.status(StatusRequest {}).await.unwrap().into_inner();
    assert_eq!((status.version, status.updates_applied, status.stale_dropped), (2, 2, 1));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// A learner of `aggregation` on port 0 with `actors` presence streams open; its address, counters, stop and
/// task, and the streams.
async fn learner_with_actors(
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
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let prepared = prepare(ServeOptions { token: None, aggregation, ..options(dir) }).unwrap();
    let counters = prepared.counters.clone();
    let server = tokio::spawn(prepared.serve(listener, async {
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
    eventually("the actors connected", || counters.subscribers.load(Ordering::Relaxed) == actors).await;
    (client, counters, stop, server, presence)
}

/// Sends `push` (asking for the weights) as a task of its own.
fn send(
    client: &LearnerClient<tonic::transport::Channel>,
    push: GradientPush,
) -> tokio::task::JoinHandle<std::result::Result<tonic::Response<vsn_proto::v1::PushReply>, tonic::Status>> {
    let mut client = client.clone();
    tokio::spawn(async move { client.push_gradients(GradientPush { reply_with_weights: true, ..push }).await })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pushes_for_one_update_are_averaged_with_one_push_per_actor_and_stale_ones_down_weighted() {
    let dir = tempfile::tempdir().unwrap();
    // No deadline within the test: an update happens when its quorum is in, whatever the machine's speed.
    let aggregation = AggregationRule { quorum_wait: Some(Duration::from_secs(3600)), ..AggregationRule::default() };
    // Eight connected actors: an update averages ⌈2·8 / 4⌉ = 4 pushes.
    let (client, counters, stop, server, mut presence) = learner_with_actors(dir.path(), aggregation, 8).await;
    let initial = client.clone().get_weights(vsn_proto::v1::GetWeightsRequest::default()).await.unwrap();
    let initial = initial.into_inner().weights.unwrap();
    let initial = codec::decode(&initial.parameters, initial.codec, PARAMETER_COUNT).unwrap();
    let received = |n: u64| {
        let counters = counters.clone();
        move || counters.pushes_received.load(Ordering::Relaxed) == n
    };

    // Four actors push, "actor-0" twice: its second push waits for the next update.
    let mut first = vec![send(&client, push_of("actor-0", 0, 0.01))];
    eventually("the first push", received(1)).await;
    first.push(send(&client, push_of("actor-0", 0, 0.01)));
    eventually("actor-0's second push", received(2)).await;
    for n in 1..4 {
        first.push(send(&client, push_of(&format!("actor-{n}"), 0, 0.01 * (n + 1) as f32)));
    }
    eventually("every push", received(5)).await;
    // A push from version 1 is refused as from the future until version 1 exists.
    eventually("the first update", || counters.version.load(Ordering::Relaxed) == 1).await;
    let mut second = Vec::new();
    for n in 1..4 {
        second.push(send(&client, push_of(&format!("actor-{n}"), 1, 0.01)));
    }
    let mut versions = Vec::new();
    for reply in first.into_iter().chain(second) {
        let reply = reply.await.unwrap().unwrap().into_inner();
        assert!(reply.applied);
        versions.push((reply.version, reply.weights));
    }
    let numbers: Vec<u64> = versions.iter().map(|(v, _)| *v).collect();
    assert_eq!(numbers, [1, 2, 1, 1, 1, 2, 2, 2], "actor-0's second push is in the second update");
    // The first update is one RMSProp step from zero state with the mean gradient g = (1 + 2 + 3 + 4) / 4 · 0.01
    // in every parameter, the running mean decayed once per push: Δθ = lr_for_batch · g / √((1 − α⁴) g² + ε)
    // (the default rule, `sqrt`, is at √1 at the start of its warm-up).
    let after = versions[0].1.as_ref().unwrap();
    let after = codec::decode(&after.parameters, after.codec, PARAMETER_COUNT).unwrap();
    let training = vsn_common::config::TrainingConfig::default();
    let mean = 0.025f64;
    let lr = training.lr_for_batch(0, 4);
    let decay = 1.0 - training.rmsprop_alpha.powi(4);
    let step = lr * mean / (decay * mean * mean + training.rmsprop_eps).sqrt();
    let moved = f64::from(initial[7] - after[7]);
    assert!((moved - step).abs() < 1e-3 * step, "moved {moved}, one step of the mean is {step}");
    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.updates, record.pushes_applied, record.pushes_received), (2, 8, 8));
    assert_eq!((record.agent_steps_computed, record.agent_steps, record.vitals.batch_size), (1280, 1280, 4));

    // One actor left: one push an update. A gradient older than the tolerance (8 versions) is used with less
    // weight, not dropped.
    presence.truncate(1);
    eventually("one actor connected", || counters.subscribers.load(Ordering::Relaxed) == 1).await;
    for version in 2..12 {
        let reply = send(&client, push_of("actor-1", version, 0.01)).await.unwrap().unwrap().into_inner();
        assert_eq!(reply.version, version + 1);
    }
    let old = send(&client, push_of("actor-2", 1, 0.01)).await.unwrap().unwrap().into_inner();
    assert!(old.applied, "11 versions old is within --max-staleness");
    assert_eq!((counters.downweighted.load(Ordering::Relaxed), counters.gradients_dropped()), (1, 0));

    drop((presence, client));
    let _ = stop.send(());
    let last = server.await.unwrap().unwrap();
    assert_eq!((last.version, last.updates), (13, 19), "13 updates used 19 gradients");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_without_its_quorum_is_applied_at_the_deadline() {
    let dir = tempfile::tempdir().unwrap();
    // The deadline from the push rate, as served: eight actors ask for 4 pushes an update, and one comes.
    let (client, counters, stop, server, presence) =
        learner_with_actors(dir.path(), AggregationRule::default(), 8).await;
    let reply = send(&client, push_of("actor-0", 0, 0.01)).await.unwrap().unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 1));
    assert_eq!(counters.record(1.0, &mut CaptureMark::default()).vitals.batch_size, 1);
    drop((presence, client));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[test]
fn a_changed_run_config_is_said_and_the_recorded_one_kept() {
    let dir = tempfile::tempdir().unwrap();
    let first = RunConfig::default();
    record_config_change(dir.path(), &first.to_toml_string()).unwrap();
    assert!(!dir.path().join("config-previous-1.toml").exists(), "nothing recorded before: nothing kept");
    std::fs::write(dir.path().join("config.toml"), first.to_toml_string()).unwrap();
    record_config_change(dir.path(), &first.to_toml_string()).unwrap();
    assert!(!dir.path().join("config-previous-1.toml").exists(), "the same config: nothing kept");
    let mut second = first.clone();
    second.training.lr = 1e-3;
    second.scenario.sensors.count = vsn_common::config::Span::new(3, 3);
    let changes = config_changes(&first.to_toml_string(), &second.to_toml_string());
    assert_eq!(changes.len(), 2, "{changes:?}");
    assert!(changes.iter().any(|c| c.starts_with("training.lr: 0.0007 → 0.001")), "{changes:?}");
    assert!(changes.iter().any(|c| c.starts_with("scenario.sensors.count:")), "{changes:?}");
    record_config_change(dir.path(), &second.to_toml_string()).unwrap();
    let kept = std::fs::read_to_string(dir.path().join("config-previous-1.toml")).unwrap();
    assert_eq!(RunConfig::from_toml_str(&kept).unwrap(), first, "the recorded one is kept whole");
    assert_eq!(config_changes("not [toml", &first.to_toml_string()), ["the recorded config.toml does not parse"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weights_for_one_client_are_rate_limited_and_its_streams_bounded() {
    use vsn_proto::v1::GetWeightsRequest;
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let limits = PushLimits { max_host_weights_rate: 2.0, ..PushLimits::default() };
    let prepared = prepare(ServeOptions { token: None, limits, ..options(dir.path()) }).unwrap();
    let counters = prepared.counters.clone();
    let server = tokio::spawn(prepared.serve(listener, std::future::pending()));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel).max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES);
    let ask = |known_version| GetWeightsRequest { actor_id: "w".into(), codec: Codec::F32Le as i32, known_version };
    // A burst of 15 s at 2/s: 30 replies with parameters, then refusals.
    let mut sent = 0;
    for _ in 0..40 {
        match client.get_weights(ask(None)).await {
            Ok(reply) => sent += usize::from(reply.into_inner().weights.is_some()),
            Err(status) => {
                assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                assert!(status.message().contains("weight requests from host 127.0.0.1"), "{status:?}");
            }
        }
    }
    assert_eq!(sent, 30);
    assert_eq!(counters.rejected_by_reason.lock().unwrap().get(&validate::Reason::WeightsRate), Some(&10));
    // Asking whether the held version is still the newest sends no parameters and is not limited.
    assert!(client.get_weights(ask(Some(0))).await.unwrap().into_inner().weights.is_none());
    // Full weight streams: 8 for one client, the 9th refused until one closes.
    let subscribe = || SubscribeRequest { actor_id: "s".into(), codec: Codec::F32Le as i32, presence_only: false };
    let mut streams = Vec::new();
    for _ in 0..rate::MAX_FULL_STREAMS_PER_CLIENT {
        let mut stream = client.subscribe_weights(subscribe()).await.unwrap().into_inner();
        // Read, so that the connection's flow-control window stays open for the next calls.
        assert_eq!(stream.message().await.unwrap().unwrap().version, 0);
        streams.push(stream);
    }
    let refused = client.subscribe_weights(subscribe()).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::ResourceExhausted, "{refused:?}");
    drop(streams.pop());
    // The slot is given back once the stream's task sees it closed.
    let start = std::time::Instant::now();
    while client.subscribe_weights(subscribe()).await.map(|s| streams.push(s.into_inner())).is_err() {
        assert!(start.elapsed() < Duration::from_secs(60), "a closed stream's slot is given back");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.abort();
}

#[test]
fn the_run_dir_records_its_cpu_model() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(CPU_FILE), "Some Other CPU\n").unwrap();
    record_cpu(dir.path(), false, true).unwrap();
    assert_eq!(std::fs::read_to_string(dir.path().join(CPU_FILE)).unwrap().trim(), cpu_model());
    assert!(!cpu_model().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reproducible_round_says_which_slots_it_waits_for_and_health_shows_them() {
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let reproducible = Some(Reproducible { slots: 2, updates: None });
    let options =
        ServeOptions { token: None, reproducible, apply_stall_limit: Duration::from_secs(1), ..options(dir.path()) };
    let server = tokio::spawn(run(listener, options, std::future::pending()));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel);
    for actor in ["slot-0", "slot-1"] {
        let register = RegisterRequest { actor_id: actor.into(), fingerprint: Some(fingerprint(Codec::F32Le)) };
        client.register(register).await.unwrap();
    }
    // Only slot 0 pushes: its push waits for its round, which waits for slot 1.
    let mut pusher = client.clone();
    let waiting = tokio::spawn(async move { pusher.push_gradients(push_of("slot-0", 0, 0.01)).await });
    let start = std::time::Instant::now();
    let missing = loop {
        let status = client.status(StatusRequest {}).await.unwrap().into_inner();
        if !status.missing_slots.is_empty() {
            break status;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the missing slot is said");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(missing.missing_slots, [1]);
    assert!(missing.missing_slots_s >= 1.0, "{missing:?}");
    let args = crate::cmd::health::HealthArgs {
        address: format!("http://{address}"),
        service: LEARNER_SERVICE.into(),
        timeout_s: 10.0,
        tls: Default::default(),
        token_file: None,
    };
    let said = tokio::task::spawn_blocking(move || {
        let mut out = Vec::new();
        crate::cmd::health::run(&args, &mut out).map(|()| String::from_utf8(out).unwrap())
    });
    let said = said.await.unwrap().unwrap();
    assert!(said.starts_with("SERVING\n") && said.contains("for the pushes of slots [1]"), "{said}");
    // Slot 1 pushes: the round is applied and nothing is missing any more.
    assert!(client.push_gradients(push_of("slot-1", 0, 0.01)).await.unwrap().into_inner().applied);
    assert!(waiting.await.unwrap().unwrap().into_inner().applied);
    let start = std::time::Instant::now();
    while !client.status(StatusRequest {}).await.unwrap().into_inner().missing_slots.is_empty() {
        assert!(start.elapsed() < Duration::from_secs(60), "cleared once the round moves");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.abort();
}

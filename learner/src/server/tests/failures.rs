//! What breaks: a non-finite update, a stalled apply thread, a checkpoint that cannot be written, a reproducible
//! round waiting for slots.

use super::*;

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
    let limits = PushLimits { refuse_norm_above: 0.0, ..PushLimits::default() };
    let learner = prepare(ServeOptions { token: None, config, limits, ..options(dir.path()) }).unwrap();
    let weights = learner.service.weights.clone();
    let server = tokio::spawn(learner.serve(listener, std::future::pending()));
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
    let learner = prepare(options).unwrap();
    let counters = learner.counters.clone();
    let (stop, stop_signal) = oneshot::channel::<()>();
    let server = tokio::spawn(learner.serve(listener, async {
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
        let register = RegisterRequest {
            actor_id: actor.into(),
            fingerprint: Some(fingerprint(Codec::F32Le)),
            ..Default::default()
        };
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

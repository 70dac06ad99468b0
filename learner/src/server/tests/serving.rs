//! A healthy run: registering, pushing, weights in replies and streams, a push sent twice, rate limits.

use super::*;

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
    let register = RegisterRequest {
        actor_id: "in-process".into(),
        fingerprint: Some(fingerprint(Codec::F32Le)),
        ..Default::default()
    };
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
    assert_eq!(
        (status.rejected, status.actors_connected),
        (2, 0),
        "the missing token and the future version; an observer's full stream is no actor"
    );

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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weights_for_one_client_are_rate_limited_and_its_streams_bounded() {
    use vsn_proto::v1::GetWeightsRequest;
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let limits = PushLimits { max_host_weights_rate: 2.0, ..PushLimits::default() };
    let learner = prepare(ServeOptions { token: None, limits, ..options(dir.path()) }).unwrap();
    let counters = learner.counters.clone();
    let server = tokio::spawn(learner.serve(listener, std::future::pending()));
    let channel = Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut client = LearnerClient::new(channel).max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES);
    let ask = |known_version| GetWeightsRequest { actor_id: "w".into(), codec: Codec::F32Le as i32, known_version };
    // A burst of 15 s at 2/s: 30 replies with parameters, then refusals, and one more for each half second the
    // 40 requests took (the bucket refills as they go: on a slow machine they take longer than 0.5 s).
    let (mut sent, start) = (0, std::time::Instant::now());
    for _ in 0..40 {
        match client.get_weights(ask(None)).await {
            Ok(reply) => sent += usize::from(reply.into_inner().weights.is_some()),
            Err(status) => {
                assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                assert!(status.message().contains("weight requests from host 127.0.0.1"), "{status:?}");
            }
        }
    }
    let refilled = (2.0 * start.elapsed().as_secs_f64()).ceil() as usize;
    assert!((30..=30 + refilled).contains(&sent), "{sent} replies in {:?}", start.elapsed());
    let refused = counters.rejected_by_reason.lock().unwrap().get(&validate::Reason::WeightsRate).copied();
    assert_eq!(refused, Some(40 - sent as u64), "every request past the bucket is refused and counted");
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

//! Hostile or careless clients: malformed messages, huge ids, weights of an earlier start, rotating ids, floods.

use super::*;

#[test]
fn hostile_messages_are_refused_precisely_counted_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--metrics", "127.0.0.1:0", "--refuse-norm-above", "1000"]);
    refused_and_counted(&learner, &learner.address, || learner.scrape());
}

#[test]
fn hostile_messages_through_a_relay_are_refused_there_as_at_the_learner() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--metrics", "127.0.0.1:0"]);
    let relay = vsn_tests::RelayProcess::start(dir.path(), &learner.uri(), &["--refuse-norm-above", "1000"]);
    refused_and_counted(&learner, &relay.address, || relay.scrape());
    // The relay refused them all: none reached the learner.
    assert_eq!(learner.status().rejected, 0, "{}", learner.log_text());
    assert_eq!(learner.status().pushes_received, 0);
}

/// Sends hostile pushes to the service at `address` (the learner itself, or a relay in front of it) and checks
/// each refusal's status, that `scrape` (that service's metrics) counted each by reason, and that the learner's
/// parameters did not change.
fn refused_and_counted(learner: &LearnerProcess, address: &str, scrape: impl Fn() -> String) {
    // Forwards half a push's bytes (4 a parameter) of a connection, then cuts it: in the middle of the push.
    let proxy = CutProxy::start_limited(address, Some(2 * PARAMETER_COUNT as u64));
    let uri = format!("http://{address}");
    runtime().block_on(async {
        let mut weights = learner.client().await;
        let CurrentWeights { version, digest: before, .. } = current_weights(&mut weights).await;
        let channel = tonic::transport::Endpoint::from_shared(uri.clone()).unwrap().connect().await.unwrap();
        let mut client = LearnerClient::new(channel).max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES);
        let client = &mut client;
        let mut nan = vec![0.01f32; PARAMETER_COUNT];
        nan[7] = f32::NAN;
        let mut inf = vec![0.01f32; PARAMETER_COUNT];
        inf[8] = f32::NEG_INFINITY;
        let good = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
        let huge = codec::encode(&vec![10.0; PARAMETER_COUNT], Codec::F32Le); // norm 4,171
        let mut wrong = gradient_push("test", version, good.clone());
        wrong.fingerprint.as_mut().unwrap().parameter_count = 99;
        let cases: Vec<(GradientPush, Code, &str)> = vec![
            (wrong, Code::InvalidArgument, "parameter count 99"),
            (gradient_push("test", version, good[4..].to_vec()), Code::InvalidArgument, "does not hold 173958 values"),
            (
                gradient_push("test", version, codec::encode(&nan, Codec::F32Le)),
                Code::InvalidArgument,
                "value 7 is not finite",
            ),
            (
                gradient_push("test", version, codec::encode(&inf, Codec::F32Le)),
                Code::InvalidArgument,
                "value 8 is not finite",
            ),
            (gradient_push("test", version, huge), Code::OutOfRange, "above the limit 1.0000e3"),
            (
                gradient_push("test", version, vec![0x5a; 17 * 1024 * 1024]),
                Code::OutOfRange,
                "message length too large",
            ),
        ];
        // The client must be allowed to send what the learner refuses.
        let mut loud = client.clone().max_encoding_message_size(64 * 1024 * 1024);
        for (message, code, expected) in cases {
            let status = loud.push_gradients(message).await.unwrap_err();
            assert_eq!(status.code(), code, "{status:?}");
            assert!(status.message().contains(expected), "expected {expected:?} in {:?}", status.message());
        }
        // Garbage that is not even a protobuf message.
        let garbage = tonic::Request::new(vec![0xffu8; 64]);
        let raw = raw_push(&uri, garbage).await;
        assert!(matches!(raw, Code::Internal | Code::InvalidArgument), "{raw:?}");
        // A push whose connection is cut in the middle of the message.
        let endpoint = tonic::transport::Endpoint::from_shared(proxy.uri()).unwrap();
        let mut through = LearnerClient::new(endpoint.connect().await.unwrap());
        let gradient = codec::encode(&vec![0.02; PARAMETER_COUNT], Codec::F32Le);
        let cut = through.push_gradients(gradient_push("test", version, gradient)).await.unwrap_err();
        assert!(matches!(cut.code(), Code::Unavailable | Code::Unknown | Code::Internal), "{cut:?}");

        let after = current_weights(&mut weights).await;
        assert_eq!((after.version, after.digest), (version, before), "refused messages changed the parameters");
    });
    let text = scrape();
    for reason in ["fingerprint", "length", "not_finite", "norm", "oversized", "malformed"] {
        let count = metric(&text, &format!("vsn_learner_rejected_total{{reason=\"{reason}\"}}"));
        assert!(count.is_some_and(|c| c >= 1.0), "no {reason} refusal counted:\n{text}");
    }
    assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"not_finite\"}"), Some(2.0));
}

/// Sends raw bytes as a PushGradients request body; the status code of the answer.
async fn raw_push(uri: &str, body: tonic::Request<Vec<u8>>) -> Code {
    let channel = tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/vsn.v1.Learner/PushGradients");
    let result: Result<tonic::Response<Vec<u8>>, tonic::Status> = grpc.unary(body, path, RawCodec).await;
    result.map_or_else(|status| status.code(), |_| Code::Ok)
}

/// Bytes in, bytes out: a codec that lets a test send what no protobuf encoder would.
#[derive(Debug, Clone, Copy, Default)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }
    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes::Buf;
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

/// The resident memory of process `pid`, in bytes.
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb = status.lines().find_map(|l| l.strip_prefix("VmRSS:")).expect("VmRSS line");
    kb.trim().trim_end_matches("kB").trim().parse::<u64>().unwrap() * 1024
}

#[test]
fn a_thousand_pushes_with_unique_huge_ids_leave_the_learners_memory_where_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--metrics", "127.0.0.1:0"]);
    huge_ids_leave_memory_where_it_was(&learner.uri(), learner.child.id(), || learner.scrape());
}

#[test]
fn a_thousand_pushes_with_unique_huge_ids_leave_a_relays_memory_where_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &[]);
    let relay = vsn_tests::RelayProcess::start(dir.path(), &learner.uri(), &[]);
    huge_ids_leave_memory_where_it_was(&relay.uri(), relay.child.id(), || relay.scrape());
}

/// Pushes with 1,000 unique 1 MiB actor ids to `uri`, served by process `pid`: each refused, and its resident
/// memory grows by less than 8 MiB, and `scrape` (its metrics) counts every refusal.
fn huge_ids_leave_memory_where_it_was(uri: &str, pid: u32, scrape: impl Fn() -> String) {
    runtime().block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap().connect().await.unwrap();
        let mut client = LearnerClient::new(channel);
        let refuse = |reply: Result<tonic::Response<vsn_proto::v1::PushReply>, tonic::Status>| {
            let status = reply.unwrap_err();
            assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
            assert!(status.message().contains("actor id of 1048576 bytes refused"), "{status:?}");
        };
        // Warm up the allocator with a few of the same size first.
        for n in 0..20 {
            let id = format!("{n:08}").repeat(1 << 17);
            refuse(client.push_gradients(gradient_push(&id, 0, Vec::new())).await);
        }
        let before = rss_bytes(pid);
        for n in 20..1020 {
            let id = format!("{n:08}").repeat(1 << 17); // 1 MiB, each unique
            refuse(client.push_gradients(gradient_push(&id, 0, Vec::new())).await);
        }
        let after = rss_bytes(pid);
        let grown = after.saturating_sub(before);
        assert!(grown < 8 << 20, "the RSS grew by {} KiB over 1,000 unique 1 MiB ids", grown >> 10);
    });
    let text = scrape();
    assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"actor_id\"}"), Some(1020.0), "{text}");
}

#[test]
fn a_gradient_from_weights_of_an_earlier_learner_start_is_refused_even_at_a_matching_version() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str()];
    let register = |learner: &LearnerProcess| {
        runtime().block_on(async {
            let mut client = learner.client().await;
            let request = vsn_proto::v1::RegisterRequest {
                actor_id: "test".into(),
                fingerprint: Some(vsn_proto::convert::fingerprint(Codec::F32Le)),
                ..Default::default()
            };
            client.register(request).await.unwrap().into_inner()
        })
    };
    let mut first = LearnerProcess::start(&run_dir, &args);
    let old = register(&first);
    assert!(!old.lineage.is_empty());
    assert_eq!(push_updates(&first, 3), 3);
    assert!(first.terminate());
    // The same run dir, resumed at version 3: a gradient computed from the first start's weights of version 3
    // (the same number, other weights for all the new start knows) is refused, and changes nothing.
    let restarted = LearnerProcess::start(&run_dir, &args);
    let new = register(&restarted);
    assert_eq!(new.version, 3);
    assert_ne!(new.lineage, old.lineage, "every start has its own lineage");
    let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
    runtime().block_on(async {
        let mut client = restarted.client().await;
        let CurrentWeights { digest: before, .. } = current_weights(&mut client).await;
        let stale = GradientPush { lineage: old.lineage.clone(), ..gradient_push("test", 3, gradient.clone()) };
        let refused = client.push_gradients(stale).await.unwrap_err();
        assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
        assert!(refused.message().contains("another learner start"), "{refused:?}");
        let CurrentWeights { version, digest: after, .. } = current_weights(&mut client).await;
        assert_eq!((version, after), (3, before), "the parameters are untouched");
        let fresh = GradientPush { lineage: new.lineage.clone(), ..gradient_push("test", 3, gradient) };
        assert!(client.push_gradients(fresh).await.unwrap().into_inner().applied);
    });
}

#[test]
fn rotating_actor_ids_from_one_host_get_no_more_than_the_clients_limit() {
    let dir = tempfile::tempdir().unwrap();
    // One push per 100 s from one address, a burst of one; no per-id limit.
    let limits = ["--max-push-rate", "0", "--max-host-push-rate", "0.01"];
    let learner = LearnerProcess::start(dir.path(), &[&limits[..], &["--metrics", "127.0.0.1:0"]].concat());
    rotating_ids_meet_the_clients_limit(&learner.uri(), || learner.scrape());
}

#[test]
fn rotating_actor_ids_from_one_host_get_no_more_than_the_clients_limit_at_a_relay() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &[]);
    let limits = ["--max-push-rate", "0", "--max-host-push-rate", "0.01"];
    let relay = vsn_tests::RelayProcess::start(dir.path(), &learner.uri(), &limits);
    rotating_ids_meet_the_clients_limit(&relay.uri(), || relay.scrape());
}

/// 20 pushes of 20 ids from this host to `uri` (a learner or a relay limited to one push per 100 s a client):
/// one gets past the client's limit, the others are refused and counted in `scrape`.
fn rotating_ids_meet_the_clients_limit(uri: &str, scrape: impl Fn() -> String) {
    let refusals: Vec<tonic::Status> = runtime().block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap().connect().await.unwrap();
        let mut client = LearnerClient::new(channel);
        let mut refusals = Vec::new();
        for n in 0..20 {
            // An empty gradient: refused for its length once past the rate limits.
            refusals.push(client.push_gradients(gradient_push(&format!("id-{n}"), 0, Vec::new())).await.unwrap_err());
        }
        refusals
    });
    let over_rate = refusals.iter().filter(|s| s.code() == Code::ResourceExhausted).count();
    assert_eq!(over_rate, 19, "one push got past the host's limit, whatever its id: {refusals:?}");
    assert!(refusals[1].message().contains("from host 127.0.0.1 above"), "{:?}", refusals[1]);
    assert_eq!(metric(&scrape(), "vsn_learner_rejected_total{reason=\"host_rate\"}"), Some(19.0));
}

#[test]
fn a_flood_of_cheap_pushes_from_another_client_neither_starves_the_actors_nor_fills_the_updates() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    // No per-id push limit: the flood rotates ids anyway, and the tiny scenario's actors push faster than 50/s.
    let args = ["--config", config.as_str(), "--metrics", "127.0.0.1:0", "--max-push-rate", "0"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    let mut actors: Vec<_> =
        ["a", "b"].iter().map(|id| start_actor(&learner.uri(), &["--id", id, "--seed", "3"])).collect();
    // The actors are pushing (a client that pushes alone is entitled to every update).
    learner.wait_for("the actors pushing", MINUTE, |s| s.actors_connected == 2 && s.updates_applied >= 20);
    // The flood: another client (127.0.0.2), zero gradients computed from the newest version, a new actor id
    // for every push, eight in flight, as fast as the learner answers.
    let (stop, flood_used) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    let started = std::time::Instant::now();
    let flood = {
        let (uri, stop, used) = (learner.uri(), stop.clone(), flood_used.clone());
        std::thread::spawn(move || {
            runtime().block_on(async move {
                let channel = tonic::transport::Endpoint::from_shared(uri)
                    .unwrap()
                    .local_address(Some("127.0.0.2".parse().unwrap()))
                    .connect()
                    .await
                    .unwrap();
                let client = LearnerClient::new(channel).max_encoding_message_size(usize::MAX);
                let gradient = codec::encode(&vec![0.0; PARAMETER_COUNT], Codec::F32Le);
                let (version, next_id) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
                let tasks: Vec<_> = (0..8)
                    .map(|_| {
                        let (mut client, gradient) = (client.clone(), gradient.clone());
                        let (stop, used, version, next_id) =
                            (stop.clone(), used.clone(), version.clone(), next_id.clone());
                        tokio::spawn(async move {
                            while !stop.load(Ordering::Relaxed) {
                                let id = format!("flood-{}", next_id.fetch_add(1, Ordering::Relaxed));
                                let push = gradient_push(&id, version.load(Ordering::Relaxed), gradient.clone());
                                if let Ok(reply) = client.push_gradients(push).await {
                                    let reply = reply.into_inner();
                                    version.fetch_max(reply.version, Ordering::Relaxed);
                                    used.fetch_add(u64::from(reply.applied), Ordering::Relaxed);
                                }
                            }
                        })
                    })
                    .collect();
                for task in tasks {
                    task.await.unwrap();
                }
            })
        })
    };
    // 300 more gradients used beside the flood, then the flood stops and the learner's counts are taken.
    learner.wait_for("training beside the flood", 5 * MINUTE, |s| s.pushes_applied >= 320);
    stop.store(true, Ordering::Relaxed);
    flood.join().unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let (flood_used, scraped) = (flood_used.load(Ordering::Relaxed), learner.scrape());
    let (mut applied, mut dropped) = (0, 0);
    for actor in &mut actors {
        signal(actor, Signal::SIGTERM);
        let status = wait_with_timeout(actor, MINUTE).expect("the actors stop on SIGTERM");
        let log = actor_log(actor);
        assert!(status.success(), "{log}");
        (applied, dropped) = (applied + field(&log, "applied="), dropped + field(&log, "dropped="));
    }
    let used = metric(&scraped, "vsn_learner_gradients_used_total").unwrap();
    // The actors' gradients are used, and at full weight: the flood did not churn the version (updates came at
    // the actors' pace), so gradients stayed within the staleness tolerance (8).
    assert!(dropped * 50 <= applied + dropped, "actors: {applied} used, {dropped} not");
    let updates = metric(&scraped, "vsn_learner_updates_applied_total").unwrap();
    assert!(updates <= 1.25 * (used - flood_used as f64), "{updates} updates for the actors' {used} - {flood_used}");
    let fresh = metric(&scraped, "vsn_learner_staleness_bucket{le=\"8\"}").unwrap();
    assert!(fresh >= 0.9 * used, "{fresh} of {used} gradients used within the tolerance");
    // The flood got its client's share of the gradients used (an eighth of an actor's weight, as it holds no
    // weight stream, beside 2 connected actors, and one more in every window of 64), and the few that waited
    // their longest (4 a second at most): not the updates.
    let bound = used * (0.125f64 / 2.125 * 64.0 + 1.0).ceil() / 64.0 + 4.0 * (seconds + 1.0);
    assert!((flood_used as f64) <= bound, "flood {flood_used} of {used} used in {seconds:.1} s: more than {bound:.0}");
    assert!(flood_used > 0, "a client beside others still gets its share");
}

#[test]
fn the_batch_follows_the_actors_that_push_whatever_streams_or_ids_another_client_holds() {
    use vsn_tests::hostile::{Behaviour, Hostile};
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--metrics", "127.0.0.1:0", "--max-push-rate", "0"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    let mut actors: Vec<_> = (0..4)
        .map(|n| start_actor(&learner.uri(), &["--id", &format!("real-{n}"), "--seed", "3", "--envs", "2"]))
        .collect();
    // Four actors push: an update aims at ⌈2·4 / 4⌉ = 2 pushes.
    learner.wait_for("four actors pushing", MINUTE, |s| s.actors_pushing == 4 && s.batch_target == 2);
    let other: std::net::IpAddr = "127.0.0.2".parse().unwrap();
    // Over a few seconds beside `hostile`: the real actors' gradients used a second (the flood's own taken off)
    // and the share of updates applied at their deadline rather than their quorum; the batch rule's inputs at
    // the end, never raised by the other client.
    let phase = |hostile: Option<&Hostile>| {
        const SECONDS: f64 = 3.0;
        let deadlines = || metric(&learner.scrape(), "vsn_learner_batches_at_deadline_total").unwrap_or(0.0);
        let (before, flood_before, cut_before) = (learner.status(), hostile.map_or(0, Hostile::used), deadlines());
        std::thread::sleep(Duration::from_secs_f64(SECONDS));
        let (after, flood_after, cut_after) = (learner.status(), hostile.map_or(0, Hostile::used), deadlines());
        assert!(after.actors_pushing <= 4 && after.batch_target <= 2, "raised by the other client: {after:?}");
        let real = (after.pushes_applied - before.pushes_applied) - (flood_after - flood_before);
        let updates = (after.updates_applied - before.updates_applied).max(1) as f64;
        (real as f64 / SECONDS, (cut_after - cut_before) / updates)
    };
    // The rate moves with the machine's load and as the policy learns, so each phase beside the other client is
    // compared with the phases alone just before and after it. The drill of the same name in
    // `examples/presence_drill.rs` measures the 10% of the issue on a quiet machine (BENCHMARKS.md); here the
    // bounds are what the old rule broke by far: it cut the rate 25- to 80-fold, applied nearly every update at its
    // deadline, and held the actors at their share for 10 s after a flood stopped.
    let mut alone = phase(None);
    let mut phases = vec![("alone", alone)];
    for (name, behaviour) in [
        ("5 idle presence streams", Behaviour::IdlePresence(5)),
        ("200 idle presence streams", Behaviour::IdlePresence(200)),
        ("8 observers' full streams", Behaviour::Observers(8)),
        ("zero gradients from rotating ids, 50/s", Behaviour::ZeroFlood(50.0)),
    ] {
        let hostile = Hostile::start(&learner.uri(), other, behaviour);
        if let Behaviour::IdlePresence(n) | Behaviour::Observers(n) = behaviour {
            wait_until("the other client's streams open", MINUTE, || hostile.streams_open() == n as u64);
        }
        let beside = phase(Some(&hostile));
        learner.wait_for("the batch rule on the real actors", MINUTE, |s| s.actors_pushing == 4 && s.batch_target == 2);
        let flood_used = hostile.stop();
        if let Behaviour::ZeroFlood(_) = behaviour {
            assert!(flood_used > 0, "a client beside others still gets its share");
        }
        // A client that stopped competes for the updates a few of its gaps longer (share::MIN_ACTIVE).
        std::thread::sleep(Duration::from_millis(500));
        let after = phase(None);
        phases.extend([(name, beside), ("alone", after)]);
        let neighbours = (alone.0 + after.0) / 2.0;
        assert!(beside.0 >= 0.5 * neighbours, "beside {name}: {beside:?} against {neighbours:.1}/s alone ({phases:?})");
        assert!(
            beside.1 <= 0.5,
            "beside {name}: {:.0}% of the updates at their deadline ({phases:?})",
            100.0 * beside.1
        );
        assert!(after.0 >= 0.5 * alone.0, "after {name} stopped: {after:?} against {alone:?} before ({phases:?})");
        alone = after;
    }
    eprintln!("(real actors' gradients used a second, share of updates at the deadline): {phases:?}");
    let status = learner.status();
    assert_eq!(status.actors_connected, 4, "the real actors' presence streams, after the others closed");
    for actor in &mut actors {
        signal(actor, Signal::SIGTERM);
        assert!(wait_with_timeout(actor, MINUTE).expect("the actors stop on SIGTERM").success());
    }
}

//! `learner relay` between actors and the learner, as real processes over real gRPC: relays beside a direct
//! actor, a relay killed with a sum in flight, a relay whose learner restarts, a sum whose reply is lost.

use std::time::Duration;

use nix::sys::signal::Signal;
use tonic::Code;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GetWeightsRequest, GradientPush, PushId, RegisterRequest};
use vsn_tests::{
    CutProxy, DelayProxy, LearnerProcess, RelayProcess, current_weights, gradient_push, hash, metric, runtime, signal,
    small_run_config, start_actor, wait_with_timeout,
};

const MINUTE: Duration = Duration::from_secs(60);

/// A client of `uri` with the project's message limits.
async fn client(uri: &str) -> LearnerClient<tonic::transport::Channel> {
    let endpoint = vsn_proto::transport::tune(tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap());
    LearnerClient::new(endpoint.connect().await.unwrap())
        .max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(vsn_proto::MAX_MESSAGE_BYTES)
}

fn stderr(child: &mut std::process::Child) -> String {
    let mut text = String::new();
    if let Some(stderr) = child.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(stderr, &mut text);
    }
    text
}

/// Waits for every actor to stop by itself (`--max-pushes`), successfully.
fn wait_for_actors(actors: &mut [std::process::Child]) {
    for actor in actors {
        let status = wait_with_timeout(actor, 2 * MINUTE).expect("the actor finishes its pushes");
        assert!(status.success(), "{}", stderr(actor));
    }
}

/// The value of `series` in a relay's metrics, 0 when absent.
fn relay_metric(relay: &RelayProcess, series: &str) -> f64 {
    metric(&relay.scrape(), series).unwrap_or(0.0)
}

#[test]
fn two_relays_and_a_direct_actor_use_every_gradient_once_counted_as_the_actors_pushes() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--max-push-rate", "0", "--metrics", "127.0.0.1:0"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    // The second relay waits a second for the gradients of each sum, whatever arrives (its target is above its
    // actors' count: only the wait sends a sum), so that its sums hold several.
    let relays = [
        RelayProcess::start(&dir.path().join("relay-0"), &learner.uri(), &["--id", "relay-0", "--max-push-rate", "0"]),
        RelayProcess::start(
            &dir.path().join("relay-1"),
            &learner.uri(),
            &["--id", "relay-1", "--max-push-rate", "0", "--target-staleness", "0", "--sum-wait-ms", "1000"],
        ),
    ];
    const PUSHES: u64 = 12;
    let pushes = PUSHES.to_string();
    let mut actors = Vec::new();
    for (r, relay) in relays.iter().enumerate() {
        for a in 0..3 {
            let (id, seed) = (format!("relay-{r}-actor-{a}"), (10 + 3 * r + a).to_string());
            actors.push(start_actor(&relay.uri(), &["--id", &id, "--seed", &seed, "--max-pushes", &pushes]));
        }
    }
    actors.push(start_actor(&learner.uri(), &["--id", "direct", "--seed", "9", "--max-pushes", &pushes]));
    wait_for_actors(&mut actors);

    let status = learner.status();
    // The actors' pushes, not the relays': each gradient counted once, used or dropped.
    assert_eq!(status.pushes_received, 7 * PUSHES, "{status:?}\n{}", learner.log_text());
    assert_eq!(status.pushes_applied + status.gradients_dropped, status.pushes_received, "{status:?}");
    assert_eq!(status.rejected, 0, "{}", learner.log_text());
    let text = learner.scrape();
    assert_eq!(metric(&text, "vsn_learner_duplicate_pushes_total").unwrap_or(0.0), 0.0);
    for relay in &relays {
        assert_eq!(relay_metric(relay, "vsn_relay_gradients_received_total"), (3 * PUSHES) as f64);
    }
    let sums = relay_metric(&relays[1], "vsn_relay_sums_sent_total");
    assert!(sums <= (3 * PUSHES / 2) as f64, "the waiting relay's sums held 2 gradients or more on average: {sums}");
    // One push a sum reached the learner: its bytes of gradients are the direct actor's pushes and the sums.
    let all_sums: f64 = relays.iter().map(|r| relay_metric(r, "vsn_relay_sums_sent_total")).sum();
    let bytes = metric(&text, "vsn_learner_gradient_bytes_received_total").unwrap();
    assert_eq!(bytes, (PUSHES as f64 + all_sums) * (4 * PARAMETER_COUNT) as f64, "{all_sums} sums");

    // What the actors train from is the learner's: each relay hands out the learner's newest weights.
    runtime().block_on(async {
        let newest = current_weights(&mut learner.client().await).await;
        for relay in &relays {
            let mut through = client(&relay.uri()).await;
            let request =
                GetWeightsRequest { actor_id: "check".into(), codec: Codec::F32Le as i32, known_version: None };
            let reply = through.get_weights(request).await.unwrap().into_inner();
            let weights = reply.weights.expect("the relay sends the weights");
            assert_eq!((weights.version, hash(&weights.parameters)), (newest.version, newest.digest));
        }
    });
}

/// bf16 rounds every value of a sum by up to 2⁻⁸ of itself, which can make the sum a little longer than its
/// members' clipped norms add up to: the learner's triangle check allows for the codec, so an honest relay's bf16
/// sums are all taken.
#[test]
fn a_bf16_relays_honest_sums_are_all_taken() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--max-push-rate", "0", "--metrics", "127.0.0.1:0", "--codec", "bf16"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    let relay_args = ["--codec", "bf16", "--max-push-rate", "0", "--target-staleness", "0", "--sum-wait-ms", "1000"];
    let relay = RelayProcess::start(&dir.path().join("relay"), &learner.uri(), &relay_args);
    const PUSHES: u64 = 12;
    let pushes = PUSHES.to_string();
    let mut actors: Vec<_> = (0..3)
        .map(|a| {
            let (id, seed) = (format!("bf16-actor-{a}"), (20 + a).to_string());
            start_actor(&relay.uri(), &["--id", &id, "--seed", &seed, "--max-pushes", &pushes, "--codec", "bf16"])
        })
        .collect();
    wait_for_actors(&mut actors);

    let status = learner.status();
    assert_eq!(status.pushes_received, 3 * PUSHES, "{status:?}\n{}", learner.log_text());
    assert_eq!(status.rejected, 0, "{}", learner.log_text());
    let text = learner.scrape();
    assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"relayed\"}").unwrap_or(0.0), 0.0, "{text}");
    let sums = relay_metric(&relay, "vsn_relay_sums_sent_total");
    assert!(sums <= (3 * PUSHES / 2) as f64, "the relay's sums held 2 gradients or more on average: {sums}");
    assert_eq!(relay_metric(&relay, "vsn_relay_sum_conflicts_total"), 0.0);
}

#[test]
fn a_relay_killed_with_a_sum_in_flight_costs_nothing_twice_and_its_actors_go_on_to_the_learner() {
    relay_killed_with_a_sum_in_flight(false);
}

#[test]
fn a_relay_killed_with_a_sum_in_flight_costs_nothing_twice_and_its_actors_go_on_through_a_new_relay() {
    relay_killed_with_a_sum_in_flight(true);
}

/// Three actors push through a relay a second away from the learner; the relay is killed as soon as the learner
/// counts its first sum (whose reply is still on its way back). The actors send what was unanswered again: to
/// the learner, their fallback, or (`replace`) to a new relay on the same address.
fn relay_killed_with_a_sum_in_flight(replace: bool) {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--max-push-rate", "0", "--metrics", "127.0.0.1:0"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    // A second each way between the relay and the learner: a sum the learner has applied is a second from
    // the relay, so a relay killed as soon as the learner counts it never sees the reply.
    let far = DelayProxy::start(&learner.address, Duration::from_secs(1));
    let mut relay = RelayProcess::start(&dir.path().join("first"), &far.uri(), &["--max-push-rate", "0"]);
    const PUSHES: u64 = 8;
    let pushes = PUSHES.to_string();
    // The relay first, then the learner while the relay is unreachable.
    let addresses = if replace { relay.uri() } else { format!("{},{}", relay.uri(), learner.uri()) };
    let mut actors: Vec<_> = (0..3)
        .map(|a| {
            let (id, seed) = (format!("actor-{a}"), (20 + a).to_string());
            start_actor(&addresses, &["--id", &id, "--seed", &seed, "--max-pushes", &pushes])
        })
        .collect();
    let first = learner.wait_for("a relayed sum at the learner", MINUTE, |s| s.pushes_received > 0);
    relay.child.kill().unwrap();
    relay.child.wait().unwrap();
    assert!(first.pushes_received < 3 * PUSHES);
    let second = replace.then(|| {
        RelayProcess::start_on(&relay.address, &dir.path().join("second"), &learner.uri(), &["--max-push-rate", "0"])
    });
    wait_for_actors(&mut actors);

    let status = learner.status();
    // Every gradient reached the learner once: the sum's by the relay, then (sent again by their actors) found
    // settled; nothing lost, nothing applied twice.
    assert_eq!(status.pushes_received, 3 * PUSHES, "{status:?}\n{}", learner.log_text());
    assert_eq!(status.pushes_applied + status.gradients_dropped, status.pushes_received);
    let duplicates = metric(&learner.scrape(), "vsn_learner_duplicate_pushes_total").unwrap_or(0.0);
    assert!(duplicates >= first.pushes_received as f64, "{duplicates} duplicates of {first:?}");
    if let Some(second) = second {
        // The new relay's sums held those pushes: the learner sent them back, the relay answered them and summed
        // the others again.
        assert!(relay_metric(&second, "vsn_relay_sum_conflicts_total") >= first.pushes_received as f64);
    }
}

/// Registers `actor` through `client`; the reply.
async fn register(client: &mut LearnerClient<tonic::transport::Channel>, actor: &str) -> vsn_proto::v1::RegisterReply {
    let request = RegisterRequest {
        actor_id: actor.into(),
        fingerprint: Some(vsn_proto::convert::fingerprint(Codec::F32Le)),
        session: b"relay-test".to_vec().into(),
    };
    client.register(request).await.unwrap().into_inner()
}

/// A push of every parameter 0.01 from `base` of `lineage`, with identity `sequence` of one session.
fn push(base: u64, lineage: &bytes::Bytes, sequence: u64) -> GradientPush {
    let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
    GradientPush {
        lineage: lineage.clone(),
        id: Some(PushId { session: b"relay-test".to_vec().into(), sequence }),
        reply_with_weights: true,
        ..gradient_push("actor", base, gradient)
    }
}

#[test]
fn a_relay_whose_learner_restarts_registers_again_and_the_earlier_starts_gradients_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let run_dir = dir.path().join("run");
    let args = ["--config", config.as_str(), "--metrics", "127.0.0.1:0"];
    let mut first = LearnerProcess::start(&run_dir, &args);
    let address = first.address.clone();
    let relay = RelayProcess::start(dir.path(), &first.uri(), &[]);
    let old = runtime().block_on(async {
        let mut through = client(&relay.uri()).await;
        let old = register(&mut through, "actor").await;
        let reply = through.push_gradients(push(old.version, &old.lineage, 1)).await.unwrap().into_inner();
        assert!(reply.applied && reply.version == 1, "{reply:?}");
        old
    });
    assert!(first.terminate());
    let restarted = LearnerProcess::start_on(&address, &run_dir, &args);
    runtime().block_on(async {
        let mut through = client(&relay.uri()).await;
        // The relay has not heard of the restart: it takes the gradient, and the learner refuses its sum.
        let refused = through.push_gradients(push(1, &old.lineage, 2)).await.unwrap_err();
        assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
        assert!(refused.message().contains("another learner start"), "{refused:?}");
        let text = restarted.scrape();
        assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"lineage\"}"), Some(1.0), "{text}");
        // The relay registered again: now it refuses such a gradient itself, before any sum.
        relay.wait_for_log("its new registration", MINUTE, |text| text.contains("follows its new lineage"));
        let refused = through.push_gradients(push(1, &old.lineage, 3)).await.unwrap_err();
        assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
        assert_eq!(metric(&restarted.scrape(), "vsn_learner_rejected_total{reason=\"lineage\"}"), Some(1.0));
        // An actor that registers again trains on.
        let new = register(&mut through, "actor").await;
        assert_ne!(new.lineage, old.lineage);
        let reply = through.push_gradients(push(new.version, &new.lineage, 4)).await.unwrap().into_inner();
        assert!(reply.applied, "{reply:?}");
        assert_eq!(reply.weights.map(|w| w.lineage), Some(new.lineage), "the new start's weights");
    });
    assert_eq!(restarted.status().pushes_received, 1);
}

#[test]
fn a_sum_whose_reply_was_lost_is_sent_again_and_applied_once() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--metrics", "127.0.0.1:0"]);
    let proxy = CutProxy::start(&learner.address);
    let relay = RelayProcess::start(dir.path(), &proxy.uri(), &[]);
    runtime().block_on(async {
        let mut through = client(&relay.uri()).await;
        let registered = register(&mut through, "actor").await;
        // The learner applies the sum; its reply never reaches the relay, which sends the sum again once the
        // link is back.
        proxy.cut_before_reply();
        let pushing = tokio::spawn(async move { through.push_gradients(push(0, &registered.lineage, 1)).await });
        let start = std::time::Instant::now();
        while !proxy.is_cut() {
            assert!(
                start.elapsed() < MINUTE,
                "no reply cut off; the relay's log:\n{}\n{}",
                relay.log_text(),
                learner.log_text()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let status = learner.client().await.status(vsn_proto::v1::StatusRequest {}).await.unwrap().into_inner();
        assert_eq!(status.updates_applied, 1, "the learner applied the sum before the cut");
        proxy.restore();
        let reply = pushing.await.unwrap().unwrap().into_inner();
        assert!(reply.applied && reply.version == 1, "{reply:?}");
    });
    let status = learner.status();
    assert_eq!((status.pushes_received, status.pushes_applied, status.updates_applied), (1, 1, 1), "{status:?}");
    assert_eq!(metric(&learner.scrape(), "vsn_learner_duplicate_pushes_total"), Some(1.0), "the sum sent again");
    assert!(relay_metric(&relay, "vsn_relay_sums_resent_total") >= 1.0);
}

#[test]
fn a_stopped_relay_answers_what_it_holds_and_its_actors_stop_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let learner =
        LearnerProcess::start(&dir.path().join("run"), &["--config", config.as_str(), "--max-push-rate", "0"]);
    let mut relay = RelayProcess::start(dir.path(), &learner.uri(), &["--max-push-rate", "0"]);
    let mut actor = start_actor(&format!("{},{}", relay.uri(), learner.uri()), &["--id", "a", "--max-pushes", "30"]);
    learner.wait_for("relayed gradients", MINUTE, |s| s.pushes_received >= 3);
    signal(&relay.child, Signal::SIGTERM);
    let status = wait_with_timeout(&mut relay.child, MINUTE).expect("the relay stops on SIGTERM");
    assert!(status.success(), "{}", relay.log_text());
    wait_for_actors(std::slice::from_mut(&mut actor));
    let status = learner.status();
    assert_eq!(status.pushes_received, 30, "{status:?}");
}

#[test]
fn an_actors_push_sent_again_through_the_relay_after_its_reply_was_lost_is_applied_once() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--metrics", "127.0.0.1:0"]);
    let relay = RelayProcess::start(dir.path(), &learner.uri(), &[]);
    // Between the actor and its relay.
    let proxy = CutProxy::start(&relay.address);
    runtime().block_on(async {
        let registered = register(&mut client(&proxy.uri()).await, "actor").await;
        let push = push(0, &registered.lineage, 1);
        proxy.cut_before_reply();
        let lost = client(&proxy.uri()).await.push_gradients(push.clone()).await;
        assert!(lost.is_err(), "the reply was cut off: {lost:?}");
        proxy.restore();
        // Sent again: the relay no longer holds it, so it goes in a new sum, which the learner sends back for the
        // relay to answer with the first outcome.
        let again = client(&proxy.uri()).await.push_gradients(push).await.unwrap().into_inner();
        assert_eq!((again.applied, again.version, again.duplicate), (true, 1, true), "{again:?}");
        assert!(again.weights.is_some(), "with the newest weights");
    });
    let status = learner.status();
    assert_eq!((status.pushes_received, status.updates_applied), (1, 1), "{status:?}");
    assert_eq!(relay_metric(&relay, "vsn_relay_sum_conflicts_total"), 1.0);
}

//! A real `learner serve` process on port 0, real `actor` processes and a raw gRPC client: training over the
//! wire, refusals that leave the parameters untouched, and checkpoint/resume.

use std::time::Duration;

use tonic::Code;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::{Codec, GradientPush, RegisterRequest, StatusRequest, SubscribeRequest};
use vsn_tests::{
    CurrentWeights, LearnerProcess, current_weights, gradient_push, runtime, small_run_config, start_actor,
    wait_with_timeout,
};

#[test]
fn actors_train_over_grpc_and_the_learner_checkpoints_at_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let run_dir = dir.path().join("run");
    let mut learner = LearnerProcess::start(&run_dir, &["--config", &config, "--checkpoint-every", "4"]);
    let mut actors: Vec<_> =
        (0..2).map(|i| start_actor(&learner.uri(), &["--max-pushes", "6", "--seed", &i.to_string()])).collect();
    for actor in &mut actors {
        let status = wait_with_timeout(actor, Duration::from_secs(120)).expect("actor finishes its pushes");
        assert!(status.success(), "actor failed: {}", learner.log_text());
    }
    let rt = runtime();
    let status = rt.block_on(async {
        let mut client = learner.client().await;
        client.status(StatusRequest {}).await.unwrap().into_inner()
    });
    assert_eq!(status.pushes_received, 12, "{status:?}");
    assert_eq!(status.pushes_applied + status.gradients_dropped, 12, "{status:?}");
    assert!(status.pushes_applied >= 6, "{status:?}");
    assert_eq!(status.version, status.updates_applied, "one version an update");
    assert!(status.agent_steps >= 12 * 5 * 2, "{status:?}");
    assert!(learner.terminate(), "learner exits cleanly on SIGTERM: {}", learner.log_text());
    let checkpoints: Vec<String> = std::fs::read_dir(run_dir.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    let final_name = format!("checkpoint-{:012}.safetensors", status.version);
    assert!(checkpoints.contains(&final_name), "{checkpoints:?}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["updates"], status.updates_applied);
    // Weights travel with the push replies: one message per push, and one per actor when it connected, whatever
    // the number of versions; none on the actors' presence streams.
    let pushes = status.pushes_received;
    assert_eq!(last["weight_messages_sent"], pushes + 2, "{last}");
    assert_eq!(last["weight_bytes_sent"], (pushes + 2) * 4 * PARAMETER_COUNT as u64, "{last}");
}

#[test]
fn wrong_fingerprints_and_bad_gradients_are_refused_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &[]);
    runtime().block_on(async {
        let mut client = learner.client().await;
        let CurrentWeights { version, digest: before, .. } = current_weights(&mut client).await;

        let mut wrong = fingerprint(Codec::F32Le);
        wrong.architecture = "rn-v0 g:60-64".into();
        wrong.parameter_count = 12;
        let refused = client
            .register(RegisterRequest {
                actor_id: "old".into(),
                fingerprint: Some(wrong.clone()),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(refused.code(), Code::InvalidArgument);
        assert!(refused.message().contains("architecture") && refused.message().contains("parameter count"));

        let good = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
        let mut nan = vec![0.01f32; PARAMETER_COUNT];
        nan[1234] = f32::NAN;
        let mut inf = vec![0.0f32; PARAMETER_COUNT];
        inf[0] = f32::INFINITY;
        let cases: Vec<(GradientPush, &str)> = vec![
            (gradient_push("test", version, codec::encode(&nan, Codec::F32Le)), "value 1234 is not finite"),
            (gradient_push("test", version, codec::encode(&inf, Codec::F32Le)), "value 0 is not finite"),
            (gradient_push("test", version, good[..good.len() - 4].to_vec()), "does not hold 173958 values"),
            (gradient_push("test", version, b"garbage".to_vec()), "does not hold"),
            (
                GradientPush { fingerprint: Some(wrong), ..gradient_push("test", version, good.clone()) },
                "fingerprint mismatch",
            ),
            (
                GradientPush { fingerprint: None, ..gradient_push("test", version, good.clone()) },
                "no model fingerprint",
            ),
        ];
        for (message, expected) in cases {
            let status = client.push_gradients(message).await.unwrap_err();
            assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
            assert!(status.message().contains(expected), "expected {expected:?} in {:?}", status.message());
        }
        let future = client.push_gradients(gradient_push("test", version + 5, good.clone())).await.unwrap_err();
        assert_eq!(future.code(), Code::FailedPrecondition, "{future:?}");
        assert!(future.message().contains("newer than the learner's"), "{future:?}");
        let after = current_weights(&mut client).await;
        assert_eq!((after.version, after.digest), (version, before), "refused messages changed the parameters");
        let status = client.status(StatusRequest {}).await.unwrap().into_inner();
        assert_eq!(status.rejected, 8);
        assert_eq!(status.updates_applied, 0);

        // A valid gradient does change them.
        let reply = client.push_gradients(gradient_push("test", version, good)).await.unwrap().into_inner();
        assert!(reply.applied);
        let new = current_weights(&mut client).await;
        assert_eq!(new.version, version + 1);
        assert_ne!(new.digest, before);
    });
}

#[test]
fn stale_gradients_are_dropped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--max-staleness", "2"]);
    runtime().block_on(async {
        let mut client = learner.client().await;
        let gradient = codec::encode(&vec![0.001; PARAMETER_COUNT], Codec::F32Le);
        let mut applied = Vec::new();
        for _ in 0..4 {
            applied.push(
                client.push_gradients(gradient_push("test", 0, gradient.clone())).await.unwrap().into_inner().applied,
            );
        }
        assert_eq!(applied, vec![true, true, true, false]);
        let status = client.status(StatusRequest {}).await.unwrap().into_inner();
        // Versions 0, 1, 2 accept a gradient from version 0; at version 3 it is 3 versions old.
        assert_eq!((status.updates_applied, status.stale_dropped), (3, 1), "{status:?}");
        assert_eq!((status.pushes_received, status.gradients_dropped), (4, 1), "{status:?}");
    });
}

#[test]
fn checkpoint_then_resume_gives_the_same_parameters_and_version() {
    let dir = tempfile::tempdir().unwrap();
    let rt = runtime();
    let mut learner = LearnerProcess::start(dir.path(), &["--checkpoint-every", "1000"]);
    let (version, digest) = rt.block_on(async {
        let mut client = learner.client().await;
        for step in 0..3u64 {
            let gradient: Vec<f32> = (0..PARAMETER_COUNT).map(|i| ((i as f32 + step as f32) * 0.37).sin()).collect();
            client.push_gradients(gradient_push("test", step, codec::encode(&gradient, Codec::F32Le))).await.unwrap();
        }
        let CurrentWeights { version, digest, .. } = current_weights(&mut client).await;
        (version, digest)
    });
    assert_eq!(version, 3);
    assert!(learner.terminate());
    drop(learner);

    let resumed = LearnerProcess::start(dir.path(), &[]);
    let (resumed_version, resumed_digest) = rt.block_on(async {
        let mut client = resumed.client().await;
        let weights = current_weights(&mut client).await;
        (weights.version, weights.digest)
    });
    assert_eq!((resumed_version, resumed_digest), (version, digest));
    assert!(resumed.log_text().contains("resumed from checkpoint"), "{}", resumed.log_text());

    let fresh = {
        drop(resumed);
        LearnerProcess::start(dir.path(), &["--fresh"])
    };
    let fresh_version = rt.block_on(async { current_weights(&mut fresh.client().await).await.version });
    assert_eq!(fresh_version, 0, "--fresh starts over");
}

#[test]
fn an_actor_with_another_codec_is_refused_and_exits_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &[]);
    let mut actor = start_actor(&learner.uri(), &["--codec", "bf16"]);
    let status = wait_with_timeout(&mut actor, Duration::from_secs(30)).expect("refused actor exits");
    assert!(!status.success());
    let mut stderr = String::new();
    std::io::Read::read_to_string(actor.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(stderr.contains("codec CODEC_BF16_LE (learner: CODEC_F32_LE)"), "{stderr}");
}

#[test]
fn weights_stream_in_bf16_on_request() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &[]);
    runtime().block_on(async {
        let mut client = learner.client().await;
        let exact = current_weights(&mut client).await.params;
        let request = SubscribeRequest { actor_id: "half".into(), codec: Codec::Bf16Le as i32, presence_only: false };
        let mut stream = client.subscribe_weights(request).await.unwrap().into_inner();
        let weights = stream.message().await.unwrap().unwrap();
        assert_eq!(weights.codec, Codec::Bf16Le as i32);
        assert_eq!(weights.parameters.len(), 2 * PARAMETER_COUNT);
        let half = codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).unwrap();
        for (a, b) in exact.iter().zip(&half) {
            assert!((a - b).abs() <= a.abs() / 128.0 + 1e-30, "{a} vs {b}");
        }
    });
}

#[test]
fn a_reproducible_learner_gives_each_actor_id_a_slot_and_applies_nothing_before_every_slot_pushed() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--reproducible", "--actors", "2", "--seed", "3"]);
    let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
    runtime().block_on(async {
        let mut client = learner.client().await;
        let register = |id: &str| RegisterRequest {
            actor_id: id.into(),
            fingerprint: Some(fingerprint(Codec::F32Le)),
            ..Default::default()
        };
        let a = client.register(register("a")).await.unwrap().into_inner().reproducible.expect("a slot");
        let b = client.register(register("b")).await.unwrap().into_inner().reproducible.expect("a slot");
        assert_eq!((a.slot, b.slot, a.slots), (0, 1, 2));
        assert_ne!(a.seed, b.seed, "each slot has its own seed");
        let again = client.register(register("a")).await.unwrap().into_inner().reproducible.unwrap();
        assert_eq!(again, a, "an actor that registers again keeps its slot");
        let taken = client.register(register("c")).await.unwrap_err();
        assert_eq!(taken.code(), Code::FailedPrecondition, "{taken:?}");
        assert!(taken.message().contains("2 actor slots and all are taken"), "{taken:?}");
        let stranger = client.push_gradients(gradient_push("c", 0, gradient.clone())).await.unwrap_err();
        assert!(stranger.message().contains("has no slot"), "{stranger:?}");

        // Slot 1 pushes first: it waits for slot 0; then the round, both pushes, is applied as one update.
        let mut other = learner.client().await;
        let second = gradient_push("b", 0, gradient.clone());
        let waiting = tokio::spawn(async move { other.push_gradients(second).await });
        // Once the learner has taken it (whatever the machine's speed), it is held for slot 0's.
        let start = std::time::Instant::now();
        let status = loop {
            let status = client.status(StatusRequest {}).await.unwrap().into_inner();
            if status.pushes_received == 1 {
                break status;
            }
            assert!(start.elapsed() < Duration::from_secs(60), "slot 1's push reaches the learner: {status:?}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        };
        assert_eq!(status.updates_applied, 0, "nothing is applied before every slot pushed");
        assert!(!waiting.is_finished(), "slot 1's push waits for slot 0's");
        let first = client.push_gradients(gradient_push("a", 0, gradient.clone())).await.unwrap().into_inner();
        assert!(first.applied && first.version == 1, "{first:?}");
        let second = waiting.await.unwrap().unwrap().into_inner();
        assert!(second.applied && second.version == 1, "one round, one update: {second:?}");
        let status = client.status(StatusRequest {}).await.unwrap().into_inner();
        assert_eq!((status.updates_applied, status.pushes_applied), (1, 2), "{status:?}");
        // Every push of round 2 must come from the weights of round 1 (version 1); slot 0's from version 0 is out
        // of step: answered "not applied" once its round is, with that round's weights, so its next is in step.
        let mut other = learner.client().await;
        let stale = gradient_push("a", 0, gradient.clone());
        let out_of_step = tokio::spawn(async move { other.push_gradients(stale).await });
        let in_step = client.push_gradients(gradient_push("b", 1, gradient.clone())).await.unwrap().into_inner();
        assert!(in_step.applied && in_step.version == 2, "{in_step:?}");
        let out_of_step = out_of_step.await.unwrap().unwrap().into_inner();
        assert!(!out_of_step.applied && out_of_step.version == 2, "{out_of_step:?}");
    });
    assert!(learner.log_text().contains("no longer reproducible"), "{}", learner.log_text());
}

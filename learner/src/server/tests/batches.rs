//! How pushes become updates: averaged, one push per actor, stale ones down-weighted, a quorum's deadline.

use super::*;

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

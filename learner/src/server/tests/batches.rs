//! How pushes become updates: averaged, one push per actor, stale ones down-weighted, a quorum's deadline.

use super::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pushes_for_one_update_are_averaged_with_one_push_per_actor_and_stale_ones_down_weighted() {
    let dir = tempfile::tempdir().unwrap();
    // No deadline within the test: an update happens when its quorum is in, whatever the machine's speed. Four
    // pushes an update, fixed (a batch from the actors that push is the next test's).
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(4),
        ..AggregationRule::default()
    };
    let (client, counters, stop, server, presence) = learner_with_actors(dir.path(), aggregation, 0).await;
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
    let lr = training.lr_for_batch(0.0, 4);
    let decay = 1.0 - training.rmsprop_alpha.powi(4);
    let step = lr * mean / (decay * mean * mean + training.rmsprop_eps).sqrt();
    let moved = f64::from(initial[7] - after[7]);
    assert!((moved - step).abs() < 1e-3 * step, "moved {moved}, one step of the mean is {step}");
    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.updates, record.pushes_applied, record.pushes_received), (2, 8, 8));
    assert_eq!((record.agent_steps_computed, record.agent_steps, record.vitals.batch_size), (1280, 1280, 4));

    drop((presence, client));
    let _ = stop.send(());
    let last = server.await.unwrap().unwrap();
    assert_eq!((last.version, last.updates), (2, 8), "2 updates used 8 gradients");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_presence_streams_raise_no_batch_and_stale_gradients_are_down_weighted() {
    let dir = tempfile::tempdir().unwrap();
    // No deadline within the test: a batch waiting for pushes that never come would hold its push an hour.
    let aggregation = AggregationRule { quorum_wait: Some(Duration::from_secs(3600)), ..AggregationRule::default() };
    // Eight presence streams open, and one actor pushes: an update is its push alone.
    let (client, counters, stop, server, presence) = learner_with_actors(dir.path(), aggregation, 8).await;
    let reply = |push| {
        let sent = send(&client, push);
        async move {
            let answered = tokio::time::timeout(Duration::from_secs(60), sent).await;
            answered.expect("answered: the batch waits for no stream").unwrap().unwrap().into_inner()
        }
    };
    for version in 0..10 {
        assert_eq!(reply(push_of("actor-1", version, 0.01)).await.version, version + 1);
    }
    assert_eq!(counters.actors_pushing.load(Ordering::Relaxed), 1, "8 streams, 1 actor pushing");
    assert_eq!(counters.batch_target.load(Ordering::Relaxed), 1);
    // A gradient older than the tolerance (8 versions) is used with less weight, not dropped.
    let old = reply(push_of("actor-2", 1, 0.01)).await;
    assert!(old.applied, "9 versions old is within --max-staleness");
    assert_eq!((counters.downweighted.load(Ordering::Relaxed), counters.gradients_dropped()), (1, 0));
    drop((presence, client));
    let _ = stop.send(());
    let last = server.await.unwrap().unwrap();
    assert_eq!((last.version, last.updates), (11, 11), "11 updates of one gradient each");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_without_its_quorum_is_applied_at_the_deadline() {
    let dir = tempfile::tempdir().unwrap();
    // The deadline from the push rate, as served: updates of 4 pushes, and one comes.
    let aggregation = AggregationRule { fixed_batch: Some(4), ..AggregationRule::default() };
    let (client, counters, stop, server, presence) = learner_with_actors(dir.path(), aggregation, 0).await;
    let reply = send(&client, push_of("actor-0", 0, 0.01)).await.unwrap().unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 1));
    assert_eq!(counters.record(1.0, &mut CaptureMark::default()).vitals.batch_size, 1);
    assert_eq!(counters.batches_at_deadline.load(Ordering::Relaxed), 1);
    drop((presence, client));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_push_received_is_used_dropped_or_held_and_copies_are_counted_apart() {
    let dir = tempfile::tempdir().unwrap();
    // Two pushes an update, no deadline within the test, a gradient more than a version old dropped.
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(2),
        max_staleness: 1,
        ..AggregationRule::default()
    };
    let (client, counters, stop, server, presence) = learner_with_actors(dir.path(), aggregation, 0).await;
    let with_id = |actor: &str, base: u64, sequence: u64| GradientPush {
        id: Some(vsn_proto::v1::PushId { session: actor.as_bytes().to_vec().into(), sequence }),
        ..push_of(actor, base, 0.01)
    };
    let taken = |n: u64| {
        let counters = counters.clone();
        move || counters.pushes_taken() == n
    };
    // actor-0's push waits in the open batch; a copy of it sent while it waits (its reply was lost) waits for its
    // outcome; actor-0's next push waits for a later batch.
    let first = send(&client, with_id("actor-0", 0, 1));
    eventually("the first push", taken(1)).await;
    let copy_while_held = send(&client, with_id("actor-0", 0, 1));
    eventually("its copy", taken(2)).await;
    let deferred = send(&client, with_id("actor-0", 0, 2));
    eventually("actor-0's second push", taken(3)).await;
    assert_eq!(counters.pushes_received.load(Ordering::SeqCst), 2, "the copy is not a push received");
    // actor-1 completes the first batch; a copy of actor-0's first push sent after it was applied gets its outcome.
    let second = send(&client, with_id("actor-1", 0, 1));
    let applied = first.await.unwrap().unwrap().into_inner();
    assert_eq!((applied.applied, applied.version, applied.duplicate), (true, 1, false));
    let copy = copy_while_held.await.unwrap().unwrap().into_inner();
    assert_eq!((copy.applied, copy.version, copy.duplicate), (true, 1, true), "the held push's outcome");
    let late = send(&client, with_id("actor-0", 0, 1)).await.unwrap().unwrap().into_inner();
    assert_eq!((late.applied, late.version, late.duplicate), (true, 1, true));
    // actor-1's next push joins actor-0's deferred one; a push two versions old is dropped.
    let fourth = send(&client, with_id("actor-1", 1, 2));
    for reply in [second, deferred, fourth] {
        assert!(reply.await.unwrap().unwrap().into_inner().applied);
    }
    let stale = send(&client, with_id("actor-2", 0, 1)).await.unwrap().unwrap().into_inner();
    assert!(!stale.applied, "2 versions old");

    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.pushes_received, record.duplicates), (5, 2), "5 pushes, 2 copies");
    assert_eq!(record.pushes_received, record.pushes_applied + counters.gradients_dropped(), "nothing is held now");
    assert_eq!((record.pushes_applied, record.stale_dropped, record.updates), (4, 1, 2));
    assert_eq!(record.agent_steps_computed, 5 * 160, "a copy's rollout is counted once");
    assert_eq!(counters.pushes_waiting(), 0);
    drop((presence, client));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_schedule_counts_a_pushes_experience_in_pushes_of_the_configured_size() {
    let dir = tempfile::tempdir().unwrap();
    let aggregation = AggregationRule { quorum_wait: Some(Duration::from_secs(3600)), ..AggregationRule::default() };
    let (client, _counters, stop, server, presence) = learner_with_actors(dir.path(), aggregation, 0).await;
    // The default config's push is 8 environments × 20 steps = 160 agent steps: pushes of 2, 8 and 16
    // environments advance the schedules by ¼, 1 and 2.
    let with_steps = |version, agent_steps| GradientPush {
        stats: Some(vsn_proto::v1::RolloutStats { agent_steps, ..Default::default() }),
        ..push_of("actor-0", version, 0.01)
    };
    let mut schedules = Vec::new();
    for (version, agent_steps) in [(0, 40), (1, 40), (2, 160), (3, 320)] {
        let reply = send(&client, with_steps(version, agent_steps)).await.unwrap().unwrap().into_inner();
        assert_eq!((reply.applied, reply.version), (true, version + 1));
        let weights = reply.weights.expect("the reply carries the weights");
        assert_eq!(weights.gradients_used, Some(version + 1), "gradients are counted one a push");
        schedules.push(weights.schedule.expect("the weights say the schedules' position"));
    }
    assert_eq!(schedules, [0.25, 0.5, 1.5, 3.5]);
    drop((presence, client));
    let _ = stop.send(());
    let last = server.await.unwrap().unwrap();
    assert_eq!((last.updates, last.schedule), (4, 3.5), "the final checkpoint keeps the position");
    let kind = vsn_common::config::OptimizerKind::Rmsprop;
    let saved = vsn_artifacts::checkpoint::resume(&dir.path().join("checkpoints"), false, 0, kind).unwrap();
    assert_eq!(saved.schedule, 3.5, "and a resumed run starts from it");
}

/// A relay's sum from `relay` (its own push `sequence`) of `members` (actor, sequence of the actor's session,
/// which is the actor id's bytes), each a gradient of 0.01 in every parameter.
pub(super) fn relayed(relay: &str, sequence: u64, members: &[(&str, u64)]) -> GradientPush {
    let norm = 0.01 * (PARAMETER_COUNT as f64).sqrt();
    let stats = Some(vsn_proto::v1::RolloutStats { agent_steps: 160, ..Default::default() });
    let members = members
        .iter()
        .map(|&(actor, sequence)| vsn_proto::v1::RelayedGradient {
            actor_id: actor.into(),
            base_version: 0,
            stats,
            norm,
            id: Some(vsn_proto::v1::PushId { session: actor.as_bytes().to_vec().into(), sequence }),
        })
        .collect::<Vec<_>>();
    let sum = 0.01 * members.len() as f32;
    GradientPush {
        id: Some(vsn_proto::v1::PushId { session: relay.as_bytes().to_vec().into(), sequence }),
        relayed: Some(vsn_proto::v1::RelayedSum { members }),
        stats: None,
        ..push_of(relay, 0, sum)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_relayed_sum_counts_as_its_members_and_one_holding_a_gradient_seen_before_is_sent_back() {
    let dir = tempfile::tempdir().unwrap();
    // Four gradients an update, no deadline within the test.
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(4),
        ..AggregationRule::default()
    };
    let (address, _client, counters, stop, server, presence) = learner_at(dir.path(), aggregation, 0).await;
    // Two relays (two addresses, the relay credential) and a client of actors' own pushes. actor-2 registered
    // through relay a, then through relay b (it moved); actor-1 through relay a and straight to the learner.
    let mut relay_a = relay_client(address, "127.0.0.2").await;
    let mut relay_b = relay_client(address, "127.0.0.3").await;
    let mut direct = client_from(address, "127.0.0.1", None).await;
    for actor in ["actor-1", "actor-2"] {
        register_through(&mut relay_a, actor, actor.as_bytes()).await;
    }
    for actor in ["actor-2", "actor-3", "actor-4", "actor-5"] {
        register_through(&mut relay_b, actor, actor.as_bytes()).await;
    }
    register_through(&mut direct, "actor-1", b"actor-1").await;
    let taken = |n: u64| {
        let counters = counters.clone();
        move || counters.pushes_taken() == n
    };
    // Two gradients of four: the sum waits in the open batch.
    let first = send_from(&relay_a, relayed("relay-a", 1, &[("actor-1", 1), ("actor-2", 1)]));
    eventually("the first sum", taken(1)).await;
    assert_eq!(counters.pushes_received.load(Ordering::SeqCst), 2, "a sum is its members");
    // actor-2's push sent again through another relay while the first sum holds it: the whole sum comes back,
    // nothing of it applied or counted received.
    let back = send_from(&relay_b, relayed("relay-b", 1, &[("actor-2", 1), ("actor-3", 1)])).await.unwrap().unwrap();
    let back = back.into_inner();
    assert!(!back.applied);
    let held = vsn_proto::v1::MemberConflict { member: 0, held: true, ..Default::default() };
    assert_eq!(back.conflicts, [held]);
    assert_eq!(counters.pushes_received.load(Ordering::SeqCst), 2);
    // actor-1's push sent again straight to the learner while the sum holds it waits for the sum's outcome.
    let copy = send_from(
        &direct,
        GradientPush {
            id: Some(vsn_proto::v1::PushId { session: b"actor-1".to_vec().into(), sequence: 1 }),
            ..push_of("actor-1", 0, 0.01)
        },
    );
    eventually("the copy", taken(3)).await;
    // The other relay's sum again, without actor-2's: the batch holds four gradients and is applied.
    let second = send_from(&relay_b, relayed("relay-b", 2, &[("actor-3", 1), ("actor-4", 1)]));
    for reply in [first, second] {
        let reply = reply.await.unwrap().unwrap().into_inner();
        assert_eq!((reply.applied, reply.version, reply.duplicate), (true, 1, false), "{reply:?}");
    }
    let copy = copy.await.unwrap().unwrap().into_inner();
    assert_eq!((copy.applied, copy.version, copy.duplicate), (true, 1, true), "the relayed gradient's outcome");
    // actor-2's gradient, settled now, in a later sum: its first outcome comes back for the relay to answer.
    let late = send_from(&relay_b, relayed("relay-b", 3, &[("actor-2", 1), ("actor-5", 1)])).await.unwrap().unwrap();
    let late = late.into_inner();
    let settled = vsn_proto::v1::MemberConflict { member: 0, applied: true, version: 1, ..Default::default() };
    assert_eq!(late.conflicts, [settled]);

    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.pushes_received, record.pushes_applied, record.updates), (4, 4, 1), "{record:?}");
    assert_eq!(record.duplicates, 3, "actor-2 twice through the other relay, actor-1's copy");
    assert_eq!(record.agent_steps_computed, 4 * 160);
    assert_eq!(record.vitals.batch_size, 4, "the update averaged four gradients");
    assert_eq!(counters.pushes_waiting(), 0);
    drop((presence, relay_a, relay_b, direct));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

//! What a client may say: only a relay's credential makes a sum, a relay speaks only for the actors registered
//! through it, and each member is judged on its own (its registration, rate and staleness), so that an honest
//! member is never refused for a neighbour.

use super::batches::relayed;
use super::*;
use tonic::Code;
use vsn_proto::v1::{GetWeightsRequest, MemberConflict, PushId, RelayedGradient, RelayedSum, RolloutStats};

/// The forgery of issue 47: one push, a zero gradient, `members` made-up actors each claiming 20,480 agent steps
/// and norm 1.
fn forged_sum(members: usize) -> GradientPush {
    let members = (0..members)
        .map(|n| RelayedGradient {
            actor_id: format!("ghost-{n}"),
            base_version: 0,
            stats: Some(RolloutStats { agent_steps: 20_480, ..Default::default() }),
            norm: 1.0,
            id: Some(PushId { session: format!("ghost-{n}").into_bytes().into(), sequence: 1 }),
        })
        .collect();
    GradientPush {
        relayed: Some(RelayedSum { members }),
        stats: None,
        id: Some(PushId { session: b"forger".to_vec().into(), sequence: 1 }),
        ..push_of("forger", 0, 0.0)
    }
}

/// What the forgery must leave as it was: gradients received, agent steps, version and the schedule.
async fn untouched(client: &mut TokenClient, counters: &Counters) {
    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.pushes_received, record.agent_steps_computed, record.version), (0, 0, 0), "{record:?}");
    let weights = client.get_weights(GetWeightsRequest::default()).await.unwrap().into_inner().weights.unwrap();
    assert_eq!((weights.version, weights.schedule, weights.gradients_used), (0, Some(0.0), Some(0)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_forged_sum_is_refused_from_an_actor_and_from_a_relay_it_never_registered_through() {
    let dir = tempfile::tempdir().unwrap();
    let (address, _client, counters, stop, server, presence) =
        learner_at(dir.path(), AggregationRule::default(), 0).await;
    let mut actor = client_from(address, "127.0.0.1", None).await;
    let refused = actor.push_gradients(forged_sum(1024)).await.unwrap_err();
    assert_eq!(refused.code(), Code::PermissionDenied, "{refused:?}");
    assert!(refused.message().contains("relay credential"), "{refused:?}");
    untouched(&mut actor, &counters).await;
    let by_reason = counters.record(1.0, &mut CaptureMark::default()).rejected_by_reason;
    assert_eq!(by_reason.get("relay_role"), Some(&1), "{by_reason:?}");

    // The relay credential, and members that never registered through it (some registered through another
    // relay): every one refused on its own, nothing counted.
    let mut other = relay_client(address, "127.0.0.3").await;
    register_through(&mut other, "ghost-7", b"ghost-7").await;
    let mut relay = relay_client(address, "127.0.0.2").await;
    let reply = relay.push_gradients(forged_sum(1024)).await.unwrap().into_inner();
    assert!(!reply.applied);
    assert_eq!(reply.conflicts.len(), 1024);
    for conflict in &reply.conflicts {
        let refusal = conflict.refused.as_ref().expect("each member refused");
        assert_eq!(refusal.code, Code::PermissionDenied as i32, "{conflict:?}");
        assert!(refusal.message.contains("has not registered through this relay"), "{conflict:?}");
    }
    untouched(&mut relay, &counters).await;
    // Impossible statistics are refused first, each member on its own.
    let mut impossible = forged_sum(4);
    for member in &mut impossible.relayed.as_mut().unwrap().members {
        member.stats = Some(RolloutStats { agent_steps: 160, captured: 3, appeared: 2, ..Default::default() });
    }
    let reply = relay.push_gradients(impossible).await.unwrap().into_inner();
    let codes: Vec<i32> = reply.conflicts.iter().map(|c| c.refused.as_ref().unwrap().code).collect();
    assert_eq!(codes, [Code::InvalidArgument as i32; 4]);
    untouched(&mut relay, &counters).await;
    let by_reason = counters.record(1.0, &mut CaptureMark::default()).rejected_by_reason;
    assert_eq!((by_reason.get("not_registered"), by_reason.get("stats")), (Some(&1024), Some(&4)), "{by_reason:?}");
    drop((presence, actor, relay, other));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_member_is_answered_on_its_own_and_its_neighbours_are_applied_when_sent_again() {
    let dir = tempfile::tempdir().unwrap();
    // Two gradients an update; one push an actor, then none for 1,000 s.
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(2),
        ..AggregationRule::default()
    };
    let limits = PushLimits { max_push_rate: 0.001, ..PushLimits::default() };
    let options = ServeOptions { token: None, aggregation, limits, ..options(dir.path()) };
    let (address, _client, counters, stop, server, presence) = learner_with(options, 0).await;
    let mut relay = relay_client(address, "127.0.0.2").await;
    for actor in ["actor-1", "actor-2", "actor-3"] {
        register_through(&mut relay, actor, actor.as_bytes()).await;
    }
    let mut sum = relayed("relay", 1, &[("actor-1", 1), ("ghost", 1), ("actor-2", 1)]);
    let reply = relay.push_gradients(sum.clone()).await.unwrap().into_inner();
    assert_eq!(reply.conflicts.len(), 1, "{reply:?}");
    assert_eq!(reply.conflicts[0].member, 1, "the ghost alone");
    assert_eq!(reply.conflicts[0].refused.as_ref().unwrap().code, Code::PermissionDenied as i32);
    assert_eq!(counters.pushes_received.load(Ordering::SeqCst), 0, "nothing of the sum taken");
    // The relay sends the others again: applied, one update of two gradients.
    sum.relayed.as_mut().unwrap().members.remove(1);
    sum.gradient = relayed("relay", 2, &[("actor-1", 1), ("actor-2", 1)]).gradient;
    sum.id.as_mut().unwrap().sequence = 2;
    let reply = relay.push_gradients(sum).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version, reply.conflicts.len()), (true, 1, 0), "{reply:?}");
    // Each member at its actor's rate: actor-1 again at once is refused, actor-3 beside it is not.
    let sum = relayed("relay", 3, &[("actor-3", 1), ("actor-1", 2)]);
    let reply = relay.push_gradients(GradientPush { base_version: 1, ..sum }).await.unwrap().into_inner();
    let refused: Vec<(u32, i32)> =
        reply.conflicts.iter().map(|c| (c.member, c.refused.as_ref().unwrap().code)).collect();
    assert_eq!(refused, [(1, Code::ResourceExhausted as i32)], "{reply:?}");
    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.pushes_received, record.pushes_applied, record.version), (2, 2, 1), "{record:?}");
    drop((presence, relay));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stale_member_is_dropped_on_its_own_and_its_neighbours_come_back_uncounted() {
    let dir = tempfile::tempdir().unwrap();
    // An update a push, a gradient more than a version old dropped.
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(1),
        max_staleness: 1,
        ..AggregationRule::default()
    };
    let (address, _client, counters, stop, server, presence) = learner_at(dir.path(), aggregation, 0).await;
    let mut relay = relay_client(address, "127.0.0.2").await;
    let direct = client_from(address, "127.0.0.1", None).await;
    for actor in ["actor-1", "actor-2"] {
        register_through(&mut relay, actor, actor.as_bytes()).await;
    }
    for version in 0..3 {
        let reply = send_from(&direct, push_of("actor-0", version, 0.01)).await.unwrap().unwrap().into_inner();
        assert_eq!(reply.version, version + 1);
    }
    // actor-1's gradient is 3 versions old, actor-2's is fresh.
    let mut sum = relayed("relay", 1, &[("actor-1", 1), ("actor-2", 1)]);
    sum.relayed.as_mut().unwrap().members[1].base_version = 3;
    let reply = relay.push_gradients(sum).await.unwrap().into_inner();
    let stale = MemberConflict { member: 0, stale: true, version: 3, ..Default::default() };
    assert_eq!((reply.applied, reply.conflicts), (false, vec![stale]));
    assert_eq!(counters.stale_dropped.load(Ordering::SeqCst), 1);
    // actor-2's gradient alone, again: applied, and counted received once.
    let mut again = relayed("relay", 2, &[("actor-2", 1)]);
    again.relayed.as_mut().unwrap().members[0].base_version = 3;
    let reply = relay.push_gradients(GradientPush { base_version: 3, ..again }).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 4), "{reply:?}");
    // actor-1's push again: settled, not applied.
    let reply = relay.push_gradients(relayed("relay", 3, &[("actor-1", 1)])).await.unwrap().into_inner();
    let settled = MemberConflict { member: 0, applied: false, version: 3, ..Default::default() };
    assert_eq!(reply.conflicts, [settled]);
    let record = counters.record(1.0, &mut CaptureMark::default());
    assert_eq!((record.pushes_received, record.pushes_applied, record.stale_dropped), (5, 4, 1), "{record:?}");
    assert_eq!(record.pushes_received, record.pushes_applied + counters.gradients_dropped());
    drop((presence, relay, direct));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// A sum from `relay` (its push `sequence`) of every actor in `actors`, each with the session `{actor}-{round}`,
/// computed from `version`.
fn round_of(relay: &str, sequence: u64, actors: &[String], round: u32, version: u64) -> GradientPush {
    let names: Vec<(&str, u64)> = actors.iter().map(|actor| (actor.as_str(), 1)).collect();
    let mut sum = relayed(relay, sequence, &names);
    for member in &mut sum.relayed.as_mut().unwrap().members {
        member.base_version = version;
        member.id.as_mut().unwrap().session = format!("{}-{round}", member.actor_id).into_bytes().into();
    }
    GradientPush { base_version: version, ..sum }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stolen_relay_credential_speaks_for_its_registered_actors_only_and_evicts_no_other_clients_pushes() {
    use super::super::dedup::MAX_SESSIONS_PER_CLIENT;
    use super::super::registrations::MAX_ACTORS_PER_CLIENT;
    let dir = tempfile::tempdir().unwrap();
    let aggregation = AggregationRule {
        quorum_wait: Some(Duration::from_secs(3600)),
        fixed_batch: Some(1),
        ..AggregationRule::default()
    };
    let limits = PushLimits { max_push_rate: 0.0, ..PushLimits::default() };
    let options = ServeOptions { token: None, aggregation, limits, ..options(dir.path()) };
    let (address, _client, counters, stop, server, presence) = learner_with(options, 0).await;
    // An honest relay's actor pushes once: applied, and its outcome remembered under that relay.
    let mut honest = relay_client(address, "127.0.0.2").await;
    register_through(&mut honest, "honest", b"honest").await;
    let reply = honest.push_gradients(relayed("relay-a", 1, &[("honest", 1)])).await.unwrap().into_inner();
    assert_eq!((reply.applied, reply.version), (true, 1), "{reply:?}");

    // The stolen credential registers one actor more than a client may hold: the first is forgotten, and a sum
    // naming it is refused for it alone.
    let mut stolen = relay_client(address, "127.0.0.3").await;
    let actors: Vec<String> = (0..=MAX_ACTORS_PER_CLIENT).map(|n| format!("stolen-{n}")).collect();
    for actor in &actors {
        register_through(&mut stolen, actor, format!("{actor}-0").as_bytes()).await;
    }
    let reply = stolen.push_gradients(round_of("stolen", 1, &actors[..2], 0, 1)).await.unwrap().into_inner();
    assert!(!reply.applied);
    let refused: Vec<u32> = reply.conflicts.iter().filter(|c| c.refused.is_some()).map(|c| c.member).collect();
    assert_eq!(refused, [0], "only the actor registered longest ago is refused");
    // It floods the duplicate table with fresh sessions of its registered actors, round after round.
    let actors = &actors[1..];
    let rounds = (2 * MAX_SESSIONS_PER_CLIENT).div_ceil(actors.len()) as u32;
    let mut version = 1;
    for round in 0..rounds {
        if round > 0 {
            for actor in actors {
                register_through(&mut stolen, actor, format!("{actor}-{round}").as_bytes()).await;
            }
        }
        let sum = round_of("stolen", 2 + u64::from(round), actors, round, version);
        let reply = stolen.push_gradients(sum).await.unwrap().into_inner();
        assert_eq!((reply.applied, reply.conflicts.len()), (true, 0), "{reply:?}");
        version = reply.version;
    }
    let received = counters.pushes_received.load(Ordering::SeqCst);
    assert_eq!(received, 1 + u64::from(rounds) * MAX_ACTORS_PER_CLIENT as u64, "its sums count its actors only");

    // The honest actor's push, sent again through a second relay after its first one died: still a duplicate,
    // answered with its first outcome.
    let mut second = relay_client(address, "127.0.0.4").await;
    register_through(&mut second, "honest", b"honest").await;
    let reply = second.push_gradients(relayed("relay-c", 1, &[("honest", 1)])).await.unwrap().into_inner();
    let settled = MemberConflict { member: 0, applied: true, version: 1, ..Default::default() };
    assert_eq!((reply.applied, reply.conflicts), (false, vec![settled]));
    assert_eq!(counters.pushes_received.load(Ordering::SeqCst), received, "nothing counted again");
    drop((presence, honest, stolen, second));
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

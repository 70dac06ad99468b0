//! A killed actor, a killed learner, an actor cut off, a link with delay, a push whose reply was cut off.

use super::*;

#[test]
fn a_killed_actor_leaves_the_others_training_and_a_replacement_joins() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    // Two actors on this tiny scenario make hundreds of versions a second; a newcomer's first pushes, computed
    // while its rollouts warm up (and with one push in flight), can be more than the default 16 versions old.
    // The test is about joining, not staleness: a bound the newcomer's pushes stay within.
    let args = ["--config", config.as_str(), "--max-staleness", "200"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    let mut actors: Vec<_> =
        ["a", "b", "c"].iter().map(|id| start_actor(&learner.uri(), &["--id", id, "--seed", "1"])).collect();
    learner.wait_for("first updates", MINUTE, |s| s.updates_applied >= 6 && s.actors_connected == 3);

    // SIGKILL, no goodbye: a push of this actor may be on the wire.
    actors[0].kill().unwrap();
    actors[0].wait().unwrap();
    let before = learner.status();
    learner.wait_for("training without the killed actor", MINUTE, |s| {
        s.updates_applied >= before.updates_applied + 10 && s.actors_connected == 2
    });
    assert!(still_running(&mut actors[1]) && still_running(&mut actors[2]), "the other actors keep running");

    // A replacement registers, receives weights, and its gradients are applied.
    let mut replacement = start_actor(&learner.uri(), &["--id", "a2", "--max-pushes", "4"]);
    let status = wait_with_timeout(&mut replacement, MINUTE).expect("the replacement finishes its pushes");
    assert!(status.success(), "replacement failed: {}", actor_log(&mut replacement));
    let log = actor_log(&mut replacement);
    assert!(log.contains("registered with the learner"), "{log}");
    let applied = field(&log, "applied=");
    assert!(applied >= 1 && applied + field(&log, "dropped=") == 4, "{log}");
    for actor in &mut actors[1..] {
        signal(actor, Signal::SIGTERM);
        assert!(wait_with_timeout(actor, MINUTE).expect("actor stops on SIGTERM").success());
    }
}

#[test]
fn a_killed_learner_restarts_from_its_checkpoint_and_the_actors_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let run_dir = dir.path().join("run");
    let every = 5u64;
    // No push-rate limit: on this tiny scene an actor pushes faster than the default allows.
    let args =
        ["--config", config.as_str(), "--checkpoint-every", "5", "--max-push-rate", "0", "--metrics", "127.0.0.1:0"];
    let mut learner = LearnerProcess::start(&run_dir, &args);
    let address = learner.address.clone();
    let mut actors: Vec<_> =
        (0..2).map(|i| start_actor(&learner.uri(), &["--id", &format!("actor-{i}"), "--seed", "2"])).collect();
    learner.wait_for("updates before the kill", MINUTE, |s| s.updates_applied >= 12);
    // Checkpoints are written beside the updates, so a kill during a write loses that write's interval and the
    // updates made meanwhile; with the actors held, the writer catches up with the newest state.
    actors.iter().for_each(|a| signal(a, Signal::SIGSTOP));
    let last_seen = learner.status();
    let newest = || vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints")).unwrap().first().map(|(v, _)| *v);
    wait_until("the checkpoints caught up", MINUTE, || newest().is_some_and(|v| v + every >= last_seen.version));
    actors.iter().for_each(|a| signal(a, Signal::SIGCONT));

    learner.child.kill().unwrap();
    learner.child.wait().unwrap();
    drop(learner);
    std::thread::sleep(Duration::from_millis(1500));
    for actor in &mut actors {
        assert!(still_running(actor), "actors back off and retry without a learner: {}", actor_log(actor));
    }
    let checkpoints = vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints")).unwrap();
    // Newest first.
    let (saved_version, saved_path) = checkpoints.first().cloned().expect("a checkpoint was written before the kill");
    assert!(saved_version + every >= last_seen.version, "{saved_version} vs {last_seen:?}");
    let saved = vsn_artifacts::checkpoint::load(&saved_path).unwrap();

    // Hold the actors so that the restarted learner's first weights are the checkpoint's.
    actors.iter().for_each(|a| signal(a, Signal::SIGSTOP));
    let restarted = LearnerProcess::start_on(&address, &run_dir, &args);
    assert!(restarted.log_text().contains("resumed from checkpoint"), "{}", restarted.log_text());
    let CurrentWeights { version, digest, .. } =
        runtime().block_on(async { current_weights(&mut restarted.client().await).await });
    assert_eq!(version, saved_version, "resumes at the checkpointed version");
    assert_eq!(digest, hash(&codec::encode(&saved.params, Codec::F32Le)), "and with the checkpointed parameters");

    actors.iter().for_each(|a| signal(a, Signal::SIGCONT));
    let trained = restarted
        .wait_for("the actors to reconnect and train", MINUTE, |s| s.actors_connected >= 2 && s.updates_applied >= 10);
    // Only gradients computed from the killed learner's weights are refused (a push that went out on the
    // reconnected channel before its actor registered again); at most a few per actor.
    let lineage = metric(&restarted.scrape(), "vsn_learner_rejected_total{reason=\"lineage\"}").unwrap_or(0.0);
    assert_eq!(trained.rejected as f64, lineage, "nothing else the actors sent after the restart was refused");
    assert!(lineage <= 6.0, "{lineage} gradients of the earlier start refused");
    for actor in &mut actors {
        signal(actor, Signal::SIGTERM);
        let status = wait_with_timeout(actor, MINUTE).expect("actor stops on SIGTERM");
        assert!(status.success(), "{}", actor_log(actor));
        assert!(actor_log(actor).contains("connections=2"), "each actor connected twice");
    }
}

#[test]
fn a_cut_off_actor_reconnects_and_its_stale_gradient_is_dropped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    // No push-rate limit: the gradient sent again must meet only the staleness check.
    let args = ["--config", config.as_str(), "--max-staleness", "1", "--max-push-rate", "0"];
    let learner = LearnerProcess::start(&dir.path().join("run"), &args);
    let proxy = CutProxy::start(&learner.address);
    let mut steady = start_actor(&learner.uri(), &["--id", "steady", "--seed", "3"]);
    let mut cut_off = start_actor(&proxy.uri(), &["--id", "cut-off", "--seed", "4"]);
    learner.wait_for("both actors training", MINUTE, |s| s.actors_connected == 2 && s.updates_applied >= 6);

    // Cut the link a third of the way into the cut-off actor's next push (4 bytes a parameter; nothing else it
    // sends comes near that): the push is on the wire, so the actor has exactly one gradient to send again.
    proxy.cut_mid_message(4 * PARAMETER_COUNT as u64 / 3);
    wait_until("the cut in the middle of a push", MINUTE, || proxy.is_cut());
    let at_cut = learner.status();
    // While it is cut off, the other actor moves the weights on by more than the staleness bound.
    learner.wait_for("updates during the cut", MINUTE, |s| {
        s.actors_connected == 1 && s.updates_applied >= at_cut.updates_applied + 6
    });
    let lines_at_restore = learner.log_text().lines().count();
    proxy.restore();
    // The gradient cut off on the wire was computed from weights of at most the version at the cut; it is sent
    // again after reconnecting and dropped as at least the 6 versions old that the steady actor made meanwhile.
    // Every other push of the cut-off actor after the restore comes from weights fetched on reconnecting, newer
    // than the cut; drops of ordinary pushes before the cut (a slow actor's can be several versions old) are
    // in the lines before the restore.
    let resent_and_dropped = |log: &str| {
        log.lines()
            .skip(lines_at_restore)
            .filter(|l| l.contains("stale gradient dropped") && l.contains("actor=cut-off"))
            .any(|l| field(l, "base=") <= at_cut.version && field(l, "staleness=") >= 6)
    };
    learner.wait_for_log("the resent gradient dropped as stale", MINUTE, resent_and_dropped);
    assert!(proxy.connections() >= 2, "the actor reconnected through the proxy");
    let after = learner.wait_for("the cut-off actor to come back", MINUTE, |s| s.actors_connected == 2);
    assert!(after.stale_dropped > at_cut.stale_dropped, "{after:?}");
    learner.wait_for("more training after the cut", MINUTE, |s| s.updates_applied >= after.updates_applied + 6);
    for actor in [&mut steady, &mut cut_off] {
        signal(actor, Signal::SIGTERM);
        let status = wait_with_timeout(actor, MINUTE).expect("actor stops");
        assert!(status.success(), "{}", actor_log(actor));
    }
    let log = actor_log(&mut cut_off);
    assert!(field(&log, "connections=") >= 2, "the cut-off actor registered again: {log}");
    assert!(actor_log(&mut steady).contains("connections=1"));
}

#[test]
fn training_goes_on_across_a_link_with_50_ms_of_delay_each_way() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--config", &config, "--max-push-rate", "0"]);
    let proxy = DelayProxy::start(&learner.address, Duration::from_millis(50));
    // The link really delays: a status round trip through it cannot take less than twice the one-way delay.
    let round_trip = runtime().block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(proxy.uri()).unwrap();
        let mut client = LearnerClient::new(endpoint.connect().await.unwrap());
        let start = std::time::Instant::now();
        client.status(vsn_proto::v1::StatusRequest {}).await.unwrap();
        start.elapsed()
    });
    assert!(round_trip >= Duration::from_millis(100), "a round trip took {round_trip:?}");
    let mut far = start_actor(&proxy.uri(), &["--id", "far", "--seed", "5"]);
    let trained = learner
        .wait_for("training across the delayed link", MINUTE, |s| s.actors_connected == 1 && s.updates_applied >= 10);
    assert_eq!(trained.rejected, 0, "{trained:?}");
    signal(&far, Signal::SIGTERM);
    let status = wait_with_timeout(&mut far, MINUTE).expect("actor stops");
    assert!(status.success(), "{}", actor_log(&mut far));
}

#[test]
fn a_push_whose_reply_was_cut_off_is_applied_once_when_sent_again() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &[]);
    let proxy = CutProxy::start(&learner.address);
    let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
    let push = GradientPush {
        id: Some(vsn_proto::v1::PushId { session: b"session-of-this-test".to_vec().into(), sequence: 1 }),
        ..gradient_push("test", 0, gradient)
    };
    runtime().block_on(async {
        // Through the proxy on a fresh connection: the learner gets the whole push, the reply never arrives.
        let channel = tonic::transport::Endpoint::from_shared(proxy.uri()).unwrap().connect().await.unwrap();
        let mut through_proxy = LearnerClient::new(channel).max_encoding_message_size(vsn_proto::MAX_MESSAGE_BYTES);
        proxy.cut_before_reply();
        let lost = through_proxy.push_gradients(push.clone()).await;
        assert!(lost.is_err(), "the reply was cut off: {lost:?}");
        assert!(proxy.is_cut());
        // The actor's move: send the same push again (here straight to the learner).
        let mut client = learner.client().await;
        let again = client.push_gradients(push.clone()).await.unwrap().into_inner();
        assert!(again.duplicate && again.applied && again.version == 1, "{again:?}");
        let status = client.status(vsn_proto::v1::StatusRequest {}).await.unwrap().into_inner();
        assert_eq!((status.version, status.updates_applied), (1, 1), "applied once");
        // A new push of the same session is a new push.
        let next = GradientPush { id: Some(vsn_proto::v1::PushId { sequence: 2, ..push.id.clone().unwrap() }), ..push };
        let reply = client.push_gradients(GradientPush { base_version: 1, ..next }).await.unwrap().into_inner();
        assert!(!reply.duplicate && reply.applied && reply.version == 2, "{reply:?}");
    });
    assert!(learner.log_text().contains("duplicate push answered with its first outcome"));
}

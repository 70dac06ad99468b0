//! Training that survives faults, with real processes: a killed actor, a killed learner, bad checkpoints, an actor
//! cut off from the learner, and hostile messages.

use std::time::Duration;

use nix::sys::signal::Signal;
use tonic::Code;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush};
use vsn_tests::{
    CurrentWeights, CutProxy, DelayProxy, LearnerProcess, current_weights, gradient_push, hash, metric, runtime,
    signal, small_run_config, start_actor, wait_until, wait_with_timeout,
};

const MINUTE: Duration = Duration::from_secs(60);

/// The number after `key` in a log line, e.g. `applied=` in `actor stopped applied=3 dropped=1`.
fn field(text: &str, key: &str) -> u64 {
    let value = text.rsplit(key).next().and_then(|v| v.split_whitespace().next());
    value.and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("no {key} number in {text}"))
}

fn still_running(child: &mut std::process::Child) -> bool {
    child.try_wait().unwrap().is_none()
}

fn actor_log(child: &mut std::process::Child) -> String {
    let mut text = String::new();
    if let Some(stderr) = child.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(stderr, &mut text);
    }
    text
}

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
fn bad_checkpoints_are_refused_and_the_previous_valid_one_is_used() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = LearnerProcess::start(&run_dir, &["--checkpoint-every", "2", "--keep-checkpoints", "5"]);
    runtime().block_on(async {
        let mut client = learner.client().await;
        for version in 0..4 {
            let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
            assert!(
                client.push_gradients(gradient_push("test", version, gradient)).await.unwrap().into_inner().applied
            );
        }
    });
    assert!(learner.terminate());
    let checkpoints = vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints")).unwrap();
    let versions: Vec<u64> = checkpoints.iter().map(|(v, _)| *v).collect();
    assert_eq!(versions, vec![4, 2], "newest first");

    // Truncate the newest: the learner says so and falls back to version 2.
    let newest = &checkpoints[0].1;
    let bytes = std::fs::read(newest).unwrap();
    std::fs::write(newest, &bytes[..bytes.len() / 2]).unwrap();
    let fallback = LearnerProcess::start(&run_dir, &[]);
    let log = fallback.log_text();
    assert!(log.contains("checkpoint refused") && log.contains("000000000004"), "{log}");
    assert_eq!(fallback.status().version, 2, "{log}");
    drop(fallback);

    // Corrupt the other one too (a flipped byte in the tensor data): no silent fresh start.
    let older = &checkpoints[1].1;
    let mut bytes = std::fs::read(older).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(older, &bytes).unwrap();
    let output =
        vsn_tests::run("learner", &["serve", "--listen", "127.0.0.1:0", "--run-dir", run_dir.to_str().unwrap()]);
    assert!(!output.status.success());
    let stderr = vsn_tests::stderr(&output);
    assert!(stderr.contains("none is readable") && stderr.contains("--fresh"), "{stderr}");
    let fresh = LearnerProcess::start(&run_dir, &["--fresh"]);
    assert_eq!(fresh.status().version, 0);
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

    // Cut the link 200 kB into the cut-off actor's next push (a push is 0.7 MB; nothing else it sends comes
    // near 200 kB): the push is on the wire, so the actor has exactly one gradient to send again.
    proxy.cut_mid_message(200_000);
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
fn hostile_messages_are_refused_precisely_counted_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--metrics", "127.0.0.1:0", "--max-gradient-norm", "1000"]);
    // Forwards 300 kB of a connection, then cuts it: in the middle of a 0.7 MB push.
    let proxy = CutProxy::start_limited(&learner.address, Some(300_000));
    runtime().block_on(async {
        let mut client = learner.client().await;
        let client = &mut client;
        let CurrentWeights { version, digest: before, .. } = current_weights(client).await;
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
        let raw = raw_push(&learner.uri(), garbage).await;
        assert!(matches!(raw, Code::Internal | Code::InvalidArgument), "{raw:?}");
        // A push whose connection is cut in the middle of the message.
        let endpoint = tonic::transport::Endpoint::from_shared(proxy.uri()).unwrap();
        let mut through = LearnerClient::new(endpoint.connect().await.unwrap());
        let gradient = codec::encode(&vec![0.02; PARAMETER_COUNT], Codec::F32Le);
        let cut = through.push_gradients(gradient_push("test", version, gradient)).await.unwrap_err();
        assert!(matches!(cut.code(), Code::Unavailable | Code::Unknown | Code::Internal), "{cut:?}");

        let after = current_weights(client).await;
        assert_eq!((after.version, after.digest), (version, before), "refused messages changed the parameters");
    });
    let text = learner.scrape();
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

/// Pushes `count` small gradients, each from the version the last reply gave; returns the final version.
fn push_updates(learner: &LearnerProcess, count: usize) -> u64 {
    let mut version = learner.status().version;
    runtime().block_on(async {
        let mut client = learner.client().await;
        let gradient = codec::encode(&vec![1e-4; PARAMETER_COUNT], Codec::F32Le);
        for _ in 0..count {
            let reply = client.push_gradients(gradient_push("test", version, gradient.clone())).await.unwrap();
            version = reply.into_inner().version;
        }
        version
    })
}

#[test]
fn a_fresh_run_in_a_used_run_dir_keeps_its_own_checkpoints_and_moves_the_old_ones_aside() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--checkpoint-every", "5", "--keep-checkpoints", "2"];
    // An earlier run up to version 20: checkpoints 15 and 20 kept.
    let mut first = LearnerProcess::start(&run_dir, &args);
    assert_eq!(push_updates(&first, 20), 20);
    assert!(first.terminate());
    // A fresh run in the same dir, up to version 5.
    let mut fresh = LearnerProcess::start(&run_dir, &[&args[..], &["--fresh"]].concat());
    assert_eq!(fresh.status().version, 0);
    assert_eq!(push_updates(&fresh, 5), 5);
    assert!(fresh.terminate());
    // Its metrics are its own: the earlier run's lines are kept aside, so `learner plot` never mixes the two.
    let versions = |file: &str| -> Vec<u64> {
        let text = std::fs::read_to_string(run_dir.join(file)).unwrap();
        text.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["version"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(versions("metrics.jsonl").iter().max(), Some(&5), "the fresh run's metrics hold only its own lines");
    assert_eq!(versions("metrics-previous-1.jsonl").iter().max(), Some(&20), "the earlier run's are kept aside");
    // Resuming continues the fresh run, not the older one with higher versions.
    let resumed = LearnerProcess::start(&run_dir, &args);
    assert_eq!(resumed.status().version, 5, "{}", resumed.log_text());
    let aside = vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints/previous-1")).unwrap();
    // The earlier run's two newest (the final one, 20, and an interval's: 15, or a later state when that interval
    // was postponed while the writer was busy) are kept aside.
    let kept: Vec<u64> = aside.iter().map(|(v, _)| *v).collect();
    assert!(
        kept.len() == 2 && kept[0] == 20 && (15..20).contains(&kept[1]),
        "the earlier run's are kept aside: {kept:?}"
    );
}

/// A 2 MiB tmpfs mounted on a temporary folder (room for one checkpoint, not two), unmounted when dropped.
struct SmallDisk {
    path: std::path::PathBuf,
    _dir: tempfile::TempDir,
}

impl SmallDisk {
    /// The mounted disk, or `None` after saying on the test's real stderr (shown in CI output) why not.
    fn mount(test: &str) -> Option<Self> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("disk");
        std::fs::create_dir(&path).unwrap();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
            .arg(&path)
            .output()
            .map_or_else(|e| e.to_string(), |o| String::from_utf8_lossy(&o.stderr).into_owned());
        if !vsn_tests::is_mount_point(&path) {
            vsn_tests::skip(test, &format!("cannot mount a tmpfs: {mounted}"));
            return None;
        }
        Some(Self { path, _dir: dir })
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

#[test]
fn a_full_disk_fails_checkpoints_loudly_while_training_goes_on() {
    let Some(disk) = SmallDisk::mount("full-disk checkpoint test") else { return };
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--checkpoint-every", "5", "--keep-checkpoints", "1", "--metrics"];
    let mut learner = LearnerProcess::start(&disk.path.join("run"), &[&args[..], &["127.0.0.1:0"]].concat());
    assert_eq!(push_updates(&learner, 5), 5);
    let checkpoints = disk.path.join("run/checkpoints");
    wait_until("the first checkpoint", MINUTE, || {
        vsn_artifacts::checkpoint::list(&checkpoints).is_ok_and(|found| found.len() == 1)
    });
    // The second does not fit beside the first: it fails, is said and counted, and training goes on.
    assert_eq!(push_updates(&learner, 10), 15);
    let failures = || metric(&learner.scrape(), "vsn_learner_checkpoint_failures_total").unwrap_or(0.0);
    wait_until("failed checkpoint writes counted", MINUTE, || failures() >= 2.0);
    let log = learner.log_text();
    assert!(log.contains("checkpoint write failed") && log.contains("No space left"), "{log}");
    assert_eq!(learner.status().version, 15);
    // The disk fills up to the last byte: metrics lines fail, said and counted at once, and none is left torn;
    // once there is room again, they are written again.
    let filler = disk.path.join("filler");
    let mut file = std::fs::File::create(&filler).unwrap();
    while std::io::Write::write_all(&mut file, &[0u8; 4096]).is_ok() {}
    drop(file);
    learner.wait_for_log("a metrics line failing", MINUTE, |log| log.contains("cannot write a metrics line"));
    let metrics_failures = || metric(&learner.scrape(), "vsn_learner_metrics_write_failures_total").unwrap_or(0.0);
    wait_until("failed metrics lines counted", MINUTE, || metrics_failures() >= 1.0);
    std::fs::remove_file(&filler).unwrap();
    learner.wait_for_log("metrics lines again", MINUTE, |log| log.contains("metrics lines are written again"));
    let lines = std::fs::read_to_string(disk.path.join("run/metrics.jsonl")).unwrap();
    for line in lines.lines() {
        assert!(serde_json::from_str::<serde_json::Value>(line).is_ok(), "a torn line: {line:?}");
    }
    let last: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert!(last["metrics_write_failures"].as_u64().unwrap() >= 1, "{last}");
    // The final checkpoint cannot be written either: the learner says so and exits non-zero.
    assert!(!learner.terminate(), "a lost final checkpoint is a failure");
    assert!(learner.log_text().contains("No space left"));
    let kept = vsn_artifacts::checkpoint::list(&checkpoints).unwrap();
    assert_eq!(kept.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [5], "the last good checkpoint is kept whole");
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
    runtime().block_on(async {
        let mut client = learner.client().await;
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
        let before = rss_bytes(learner.child.id());
        for n in 20..1020 {
            let id = format!("{n:08}").repeat(1 << 17); // 1 MiB, each unique
            refuse(client.push_gradients(gradient_push(&id, 0, Vec::new())).await);
        }
        let after = rss_bytes(learner.child.id());
        let grown = after.saturating_sub(before);
        assert!(grown < 8 << 20, "the learner's RSS grew by {} KiB over 1,000 unique 1 MiB ids", grown >> 10);
    });
    let text = learner.scrape();
    assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"actor_id\"}"), Some(1020.0), "{text}");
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
    let learner = LearnerProcess::start(
        dir.path(),
        &["--max-push-rate", "0", "--max-host-push-rate", "0.01", "--metrics", "127.0.0.1:0"],
    );
    let refusals: Vec<tonic::Status> = runtime().block_on(async {
        let mut client = learner.client().await;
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
    assert_eq!(metric(&learner.scrape(), "vsn_learner_rejected_total{reason=\"host_rate\"}"), Some(19.0));
}

#[test]
fn a_checkpoint_write_that_hangs_holds_no_update_and_is_said() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let checkpoints = run_dir.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    // A FIFO where the checkpoint of version 5 is written first: opening it for writing waits for a reader, as a
    // write to a hung disk (an NFS mount gone away) waits.
    let fifo = checkpoints.join(".checkpoint-000000000005.safetensors.tmp");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success(), "mkfifo");
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--checkpoint-every", "5", "--metrics", "127.0.0.1:0"];
    let mut learner = LearnerProcess::start(&run_dir, &args);
    // Every push is applied while that write hangs, and the intervals met meanwhile are postponed, said.
    assert_eq!(push_updates(&learner, 40), 40);
    learner.wait_for_log("a postponed checkpoint said", MINUTE, |log| log.contains("checkpoint postponed"));
    // Counted after the reply of the push that met the interval: waited for, not read at once.
    let postponed = || metric(&learner.scrape(), "vsn_learner_checkpoints_postponed_total");
    wait_until("versions 10, 15, … 40 postponed", MINUTE, || postponed() == Some(7.0));
    let health = vsn_tests::run("learner", &["health", "--address", &learner.uri()]);
    assert!(health.status.success(), "health stays SERVING: {}", vsn_tests::stdout(&health));
    assert!(vsn_artifacts::checkpoint::list(&checkpoints).unwrap().is_empty(), "nothing written yet");
    // The disk comes back: the hung write goes through (and fails, as a FIFO cannot be synced), and the newest
    // state, postponed, is written then, without another push.
    let drained = std::thread::spawn(move || std::fs::read(&fifo).unwrap().len());
    assert!(drained.join().unwrap() > 100_000, "the checkpoint's bytes went to the reader");
    learner.wait_for_log("the hung write's failure said", MINUTE, |log| log.contains("checkpoint write failed"));
    let newest = || vsn_artifacts::checkpoint::list(&checkpoints).unwrap().first().map(|(v, _)| *v);
    wait_until("the postponed checkpoint written", MINUTE, || newest() == Some(40));
    assert!(learner.terminate(), "{}", learner.log_text());
    assert!(learner.log_text().contains("final checkpoint written already"), "{}", learner.log_text());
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

//! Checkpoints on a bad disk: corrupt files, a used run dir, a full disk, a write that hangs.

use super::*;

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
fn a_fresh_run_in_a_used_run_dir_keeps_its_own_checkpoints_and_moves_the_old_ones_aside() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let config = small_run_config(dir.path());
    let args = ["--config", config.as_str(), "--checkpoint-every", "5", "--keep-checkpoints", "2"];
    // An earlier run up to version 20: checkpoints 15 and 20 kept. It waits for the interval's checkpoint at 15
    // before going on: an interval checkpoint due while the writer is busy is postponed to the newest state then,
    // so pushing on at once could turn it into a second 20 on a slow machine.
    let mut first = LearnerProcess::start(&run_dir, &args);
    assert_eq!(push_updates(&first, 15), 15);
    wait_until("the earlier run's checkpoint at version 15", MINUTE, || {
        vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints"))
            .is_ok_and(|kept| kept.iter().any(|(version, _)| *version == 15))
    });
    assert_eq!(push_updates(&first, 5), 20);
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
    // The earlier run's two newest (the final one, 20, and the interval's at 15) are kept aside.
    let kept: Vec<u64> = aside.iter().map(|(v, _)| *v).collect();
    assert_eq!(kept, [20, 15], "the earlier run's are kept aside");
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

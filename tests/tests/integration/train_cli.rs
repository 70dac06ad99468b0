//! `learner train` end to end: a learner and two real actor processes on loopback, a bounded number of updates
//! on an easy scenario (one sensor, a few objects) with the paper's reward rule, then the evaluation. The learned
//! policy must beat random by 10 points; this test fails when learning breaks.

use serde_json::Value;
use vsn_tests::{run, stderr, stdout};

const EASY_RUN: &str = r#"
[scenario.sensors]
count = [1, 1]
view_width = [0.25, 0.3]
view_height = [0.25, 0.3]
speed = [0.06, 0.08]

[scenario.objects]
count = [5, 10]

[scenario.episode]
agent_steps = [60, 100]

[training]
credit = "team"
gamma = 0.99
"#;

#[test]
fn short_training_on_an_easy_scenario_beats_random() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("easy.toml");
    std::fs::write(&config, EASY_RUN).unwrap();
    let run_dir = dir.path().join("run");
    let output = run(
        "learner",
        &[
            "train",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--updates",
            "2000",
            "--actors",
            "2",
            "--json",
        ],
    );
    assert!(output.status.success(), "learner train failed: {}", stderr(&output));
    let rows: Vec<Value> = serde_json::from_str(&stdout(&output)).unwrap();
    let pct = |name: &str| {
        rows.iter().find(|r| r["policy"] == name).unwrap_or_else(|| panic!("no {name} row"))["mean_capture_pct"]
            .as_f64()
            .unwrap()
    };
    let (learned, random) = (pct("rl-deterministic"), pct("random"));
    assert!(learned > random + 10.0, "rl-deterministic {learned:.1}% does not beat random {random:.1}%");
    assert!(pct("rl-stochastic") > random, "{rows:?}");
    for file in ["config.toml", "metrics.jsonl", "eval.json", "actor-0.log", "actor-1.log"] {
        assert!(run_dir.join(file).is_file(), "run dir lacks {file}");
    }
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let last: Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert!(last["updates"].as_u64().unwrap() >= 2000, "{last}");
    for key in ["entropy", "grad_norm", "live_g_fraction", "summed_feature_norm"] {
        assert!(last[key].as_f64().is_some(), "metrics lack {key}: {last}");
    }
}

#[test]
fn train_refuses_bad_options() {
    let output = run("learner", &["train", "--run-dir", "/tmp/unused-vsn", "--minutes", "0"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--minutes"), "{}", stderr(&output));
    let output = run("learner", &["train", "--run-dir", "/tmp/unused-vsn"]);
    assert!(stderr(&output).contains("--minutes or --updates"), "{}", stderr(&output));
    let output = run("learner", &["train", "--updates", "1", "--lr=-1", "--run-dir", "/tmp/unused-vsn"]);
    assert!(stderr(&output).contains("training.lr"), "{}", stderr(&output));
}

/// Every checkpoint of a run dir (file name and CRC of its bytes), and the rl rows of its evaluation.
fn checkpoints_and_eval(run_dir: &std::path::Path, output: &std::process::Output) -> (Vec<(String, u32)>, Vec<Value>) {
    let mut files: Vec<(String, u32)> = std::fs::read_dir(run_dir.join("checkpoints"))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.is_file())
        .map(|path| {
            (path.file_name().unwrap().to_string_lossy().into_owned(), vsn_tests::hash(&std::fs::read(&path).unwrap()))
        })
        .collect();
    files.sort();
    let rows: Vec<Value> = serde_json::from_str(&stdout(output)).unwrap();
    let rl = rows.into_iter().filter(|row| row["policy"].as_str().unwrap().starts_with("rl-")).collect();
    (files, rl)
}

#[test]
fn reproducible_training_gives_bit_identical_checkpoints_and_another_seed_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let config = vsn_tests::small_run_config(dir.path());
    let train = |name: &str, seed: &str| {
        let run_dir = dir.path().join(name);
        let args = [
            "train",
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--config",
            &config,
            "--updates",
            "60",
            "--actors",
            "3",
            "--reproducible",
            "--seed",
            seed,
            "--checkpoint-every",
            "20",
            "--eval-episodes",
            "4",
            "--json",
        ];
        let output = run("learner", &args);
        assert!(output.status.success(), "learner train --reproducible failed: {}", stderr(&output));
        (checkpoints_and_eval(&run_dir, &output), std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap())
    };
    // Three actor processes on two cores: their pushes arrive in whatever order the machine schedules them.
    let ((first, first_eval), metrics) = train("first", "7");
    let names: Vec<&str> = first.iter().map(|(name, _)| name.as_str()).collect();
    assert_eq!(names.len(), 3, "checkpoints at versions 20, 40 and 60 (exactly 60 updates): {names:?}");
    assert!(names[2].contains("60"), "{names:?}");
    let ((second, second_eval), _) = train("second", "7");
    assert_eq!(first, second, "the same seed gives bit-identical checkpoints");
    assert_eq!(first_eval, second_eval, "and the same evaluation");
    let ((other, _), _) = train("other", "8");
    assert_ne!(first.last().unwrap().1, other.last().unwrap().1, "another seed gives other weights");
    let last: Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["out_of_step"].as_u64(), Some(0), "no push was out of step: {last}");
    assert_eq!(last["updates"].as_u64(), Some(60), "{last}");
}

#[test]
fn reproducible_needs_updates_in_train_and_actor_slots_in_serve() {
    let output = run("learner", &["train", "--run-dir", "/tmp/unused-vsn", "--minutes", "1", "--reproducible"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--reproducible trains for --updates"), "{}", stderr(&output));
    let output = run("learner", &["serve", "--run-dir", "/tmp/unused-vsn", "--reproducible"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--reproducible needs --actors N"), "{}", stderr(&output));
}

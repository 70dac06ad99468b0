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

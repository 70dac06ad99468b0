//! `learner sweep` through the built binary: two tiny trials, ranked, the best checkpoint kept.

use vsn_tests::{run, small_run_config, stderr, stdout};

#[test]
fn a_sweep_trains_ranks_and_keeps_the_best_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let sweep_dir = dir.path().join("sweep");
    let output = run(
        "learner",
        &[
            "sweep",
            "--trials",
            "2",
            "--updates",
            "10",
            "--actors",
            "1",
            "--eval-episodes",
            "3",
            "--config",
            &config,
            "--lr-range",
            "1e-4..1e-3",
            "--gamma-range",
            "0.9..0.95",
            "--max-push-rate",
            "0",
            "--sweep-dir",
            sweep_dir.to_str().unwrap(),
        ],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    let ranked: Vec<&str> =
        text.lines().skip_while(|l| !l.starts_with("rank")).skip(1).take_while(|l| !l.starts_with("best")).collect();
    assert_eq!(ranked.len(), 2, "{text}");
    assert!(text.contains("best: trial"), "{text}");

    let trials: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(sweep_dir.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(trials.len(), 2);
    let scores: Vec<f64> = trials.iter().map(|t| t["rl_deterministic_pct"].as_f64().unwrap()).collect();
    assert!(scores[0] >= scores[1], "ranked best first: {scores:?}");
    for t in &trials {
        let lr = t["lr"].as_f64().unwrap();
        let gamma = t["gamma"].as_f64().unwrap();
        assert!((1e-4..=1e-3).contains(&lr) && (0.9..=0.95).contains(&gamma), "{t}");
        // Each trial trained with its own drawn settings.
        let recorded =
            std::fs::read_to_string(std::path::Path::new(t["run_dir"].as_str().unwrap()).join("config.toml")).unwrap();
        assert!(recorded.contains(&format!("lr = {lr}")), "{recorded}");
    }
    let best = sweep_dir.join("best.safetensors");
    let eval = run(
        "learner",
        &["eval", "--checkpoint", best.to_str().unwrap(), "--policy", "rl-deterministic", "--episodes", "1"],
    );
    assert!(eval.status.success(), "the kept checkpoint loads: {}", stderr(&eval));

    let refused = run("learner", &["sweep", "--updates", "1", "--lr-range", "1e-2..1e-4"]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("0 < LOW <= HIGH"), "{}", stderr(&refused));
}

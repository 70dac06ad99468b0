//! `learner sweep` through the built binary: two tiny trials, ranked on one seed set and reported on another,
//! the best checkpoint kept.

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
    assert!(text.contains("trials ranked on seeds 100001..=100003, reported on seeds 1..=3"), "{text}");

    let trials: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(sweep_dir.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(trials.len(), 2);
    let scores: Vec<f64> = trials.iter().map(|t| t["select_rl_deterministic_pct"].as_f64().unwrap()).collect();
    assert!(scores[0] >= scores[1], "ranked best first on the selection seeds: {scores:?}");
    // The run config's scenario, as `learner eval --config` takes it.
    let scenario = dir.path().join("scenario.toml");
    std::fs::write(
        &scenario,
        "[sensors]\ncount = [1, 2]\n[objects]\ncount = [1, 6]\n[episode]\nagent_steps = [10, 20]\n",
    )
    .unwrap();
    for t in &trials {
        // The trial's own evaluation (eval.json) is the selection's; the reported figure is `learner eval` of
        // its checkpoint on the report seeds.
        let run_dir = std::path::Path::new(t["run_dir"].as_str().unwrap());
        let own: Vec<serde_json::Value> =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join("eval.json")).unwrap()).unwrap();
        let own_det = own.iter().find(|s| s["policy"] == "rl-deterministic").unwrap()["mean_capture_pct"].as_f64();
        assert_eq!(own_det, t["select_rl_deterministic_pct"].as_f64(), "{t}");
        let (_, newest) = vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints")).unwrap().remove(0);
        let eval = run(
            "learner",
            &[
                "eval",
                "--config",
                scenario.to_str().unwrap(),
                "--checkpoint",
                newest.to_str().unwrap(),
                "--policy",
                "rl-deterministic",
                "--episodes",
                "3",
                "--seed",
                "1",
                "--json",
            ],
        );
        assert!(eval.status.success(), "{}", stderr(&eval));
        let table: Vec<serde_json::Value> = serde_json::from_str(&stdout(&eval)).unwrap();
        assert_eq!(table[0]["mean_capture_pct"].as_f64(), t["rl_deterministic_pct"].as_f64(), "{t}");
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

    // The same sweep dir again, with trials of fewer updates (exactly 3: a reproducible run stops at its count),
    // so the new checkpoints have lower versions than the old ones: the old ones are moved aside, not pruned in
    // favour of, and the kept best is one of the new run's.
    let old_best = std::fs::read(&best).unwrap();
    let again = run(
        "learner",
        &[
            "sweep",
            "--trials",
            "2",
            "--updates",
            "3",
            "--reproducible",
            "--actors",
            "1",
            "--eval-episodes",
            "2",
            "--config",
            &config,
            "--sweep-dir",
            sweep_dir.to_str().unwrap(),
        ],
    );
    assert!(again.status.success(), "{}", stderr(&again));
    for trial in ["trial-0", "trial-1"] {
        let checkpoints = sweep_dir.join(trial).join("checkpoints");
        let new = vsn_artifacts::checkpoint::list(&checkpoints).unwrap();
        assert_eq!(new.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [3], "{trial}: only the new run's");
        let old = vsn_artifacts::checkpoint::list(&checkpoints.join("previous-1")).unwrap();
        assert!(!old.is_empty() && old.iter().all(|(v, _)| *v >= 10), "{trial}: the first sweep's, set aside: {old:?}");
    }
    let kept = vsn_artifacts::checkpoint::load(&best).unwrap();
    assert_eq!(kept.version, 3, "best.safetensors is the second sweep's");
    assert_ne!(std::fs::read(&best).unwrap(), old_best);

    let refused = run("learner", &["sweep", "--updates", "1", "--lr-range", "1e-2..1e-4"]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("0 < LOW <= HIGH"), "{}", stderr(&refused));
    let overlapping = sweep_dir.join("overlapping");
    let refused = run(
        "learner",
        &[
            "sweep",
            "--updates",
            "1",
            "--eval-episodes",
            "10",
            "--select-seed",
            "5",
            "--sweep-dir",
            overlapping.to_str().unwrap(),
        ],
    );
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("seeds (5..=14) and the report seeds (1..=10) overlap"), "{}", stderr(&refused));
    assert!(!overlapping.exists(), "a refused sweep makes nothing");
}

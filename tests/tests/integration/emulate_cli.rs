//! `learner emulate` through the built binary: a small cluster in virtual time, the same for its seed, its
//! batches and staleness those the learner's rule gives, and it learns; its run dir works with `eval` and `plot`.

use vsn_tests::{run, small_run_config, stderr, stdout};

fn emulate(dir: &std::path::Path, config: &str, extra: &[&str]) -> serde_json::Value {
    let dir = dir.to_str().unwrap();
    let mut args = vec![
        "emulate",
        "--run-dir",
        dir,
        "--config",
        config,
        "--machines",
        "16",
        "--updates",
        "4000",
        "--seed",
        "3",
        "--row-us",
        "20",
        "--eval-episodes",
        "100",
        "--json",
        "--no-tensorboard",
    ];
    args.extend_from_slice(extra);
    let output = run("learner", &args);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = std::fs::read_to_string(std::path::Path::new(dir).join("emulation.json")).unwrap();
    serde_json::from_str(&summary).unwrap()
}

fn capture(eval: &serde_json::Value, policy: &str) -> f64 {
    let rows = eval.as_array().unwrap();
    let row = rows.iter().find(|row| row["policy"] == policy).unwrap_or_else(|| panic!("{policy} in {eval}"));
    row["mean_capture_pct"].as_f64().unwrap()
}

#[test]
fn an_emulated_cluster_is_the_same_for_its_seed_batches_as_the_rule_says_and_learns() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let first = emulate(&a, &config, &[]);
    let second = emulate(&b, &config, &[]);
    // The same seed: the same parameters, bit for bit, and the same virtual time.
    let newest = |run: &std::path::Path| {
        let mut files: Vec<_> =
            std::fs::read_dir(run.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        std::fs::read(files.last().unwrap()).unwrap()
    };
    assert!(newest(&a) == newest(&b), "two runs of one seed end with the same checkpoint");
    assert_eq!(first["virtual_s"], second["virtual_s"]);
    // 16 machines pushing: ⌈2·16 / 4⌉ = 8 pushes an update, staleness near the target of 3.
    let (batch, staleness) = (first["mean_batch"].as_f64().unwrap(), first["mean_staleness"].as_f64().unwrap());
    assert!((7.0..=8.0).contains(&batch), "mean batch {batch}: {first}");
    assert!((2.0..=4.5).contains(&staleness), "mean staleness {staleness}: {first}");
    // It stops at the first update that reaches the gradients asked for.
    let gradients = first["gradients"].as_u64().unwrap();
    assert!((4000..4008).contains(&gradients), "{gradients} gradients used for --updates 4000");
    // It learns: the final policy beats the random baselines on the held-out seeds.
    let eval: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(a.join("eval.json")).unwrap()).unwrap();
    let learned = capture(&eval, "rl-deterministic");
    assert!(learned > capture(&eval, "random-no-stay") + 10.0, "{eval}");
    // metrics.jsonl has virtual seconds with the wall seconds beside them; eval and plot read the run dir.
    let metrics = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["elapsed_s"], first["virtual_s"]);
    assert!(last["wall_s"].as_f64().unwrap() > 0.0 && last["actors_pushing"] == 16, "{last}");
    let a_dir = a.to_str().unwrap();
    // The same scenario as the run config's, as `eval` reads one.
    let scenario = dir.path().join("scenario.toml");
    std::fs::write(
        &scenario,
        "[sensors]\ncount = [1, 2]\n[objects]\ncount = [1, 6]\n[episode]\nagent_steps = [10, 20]\n",
    )
    .unwrap();
    let config = scenario.to_str().unwrap();
    let eval = run(
        "learner",
        &["eval", "--checkpoint", a_dir, "--config", config, "--episodes", "5", "--policy", "rl-deterministic"],
    );
    assert!(eval.status.success(), "{}", stderr(&eval));
    assert!(stdout(&eval).contains("rl-deterministic"));
    let png = dir.path().join("curves.png");
    let plot = run("learner", &["plot", a_dir, "--out", png.to_str().unwrap()]);
    assert!(plot.status.success() && png.exists(), "{}", stderr(&plot));
}

#[test]
fn emulate_refuses_bad_options_naming_them() {
    for (args, expected) in [
        (&["emulate", "--machines", "2"][..], "give --minutes (virtual) or --updates"),
        (&["emulate", "--machines", "0", "--updates", "5"], "0 is not in 1..=4096"),
        (
            &["emulate", "--machines", "2", "--updates", "5", "--machine-speed=-1", "--row-us", "20"],
            "the machine speed must be positive",
        ),
        (
            &["emulate", "--machines", "2", "--updates", "5", "--link-gbit", "0", "--row-us", "20"],
            "the link bandwidth must be positive",
        ),
        (&["emulate", "--machines", "2", "--updates", "5", "--reproducible"], "--reproducible does not apply"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut args = args.to_vec();
        let run_dir = dir.path().join("run");
        args.extend(["--run-dir", run_dir.to_str().unwrap()]);
        let output = run("learner", &args);
        assert!(!output.status.success(), "{args:?} was accepted");
        assert!(stderr(&output).contains(expected), "{args:?}: {}", stderr(&output));
    }
}

//! `learner train` end to end: a learner and two real actor processes on loopback, a bounded number of gradients
//! on an easy scenario (one sensor, a few objects) with the paper's reward rule and the policy gradient alone (no
//! imitation warm start), then the evaluation. Reproducible, the learned policy's most likely action must beat
//! random by 10 points; asynchronous, its own distribution by the bound its measured spread allows; both fail
//! when learning breaks. Then sixteen actors on
//! the machine's cores: their gradients are aggregated, not wasted.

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

/// `learner train --run-dir RUN_DIR --config CONFIG EXTRA… --json`.
fn train(run_dir: &std::path::Path, config: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let paths = ["--run-dir", run_dir.to_str().unwrap(), "--config", config.to_str().unwrap()];
    run("learner", &[&["train"][..], &paths, extra, &["--json"]].concat())
}

/// Trains the easy run with the policy gradient itself for 2,000 gradients (`extra` added), checks its run dir and
/// metrics, and gives its held-out rl-deterministic, rl-stochastic and random capture %.
fn learn_easy(extra: &[&str]) -> (f64, f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("easy.toml");
    std::fs::write(&config, EASY_RUN).unwrap();
    let run_dir = dir.path().join("run");
    // With the default warm start these 2,000 gradients would all imitate, and without imitation the default
    // kickstarting would start at the first one.
    let args = ["--updates", "2000", "--actors", "2", "--imitation-updates", "0", "--kickstart-weight", "0"];
    let output = train(&run_dir, &config, &[&args[..], extra].concat());
    assert!(output.status.success(), "learner train failed: {}", stderr(&output));
    let rows: Vec<Value> = serde_json::from_str(&stdout(&output)).unwrap();
    let pct = |name: &str| {
        rows.iter().find(|r| r["policy"] == name).unwrap_or_else(|| panic!("no {name} row"))["mean_capture_pct"]
            .as_f64()
            .unwrap()
    };
    assert!(pct("rl-stochastic") > pct("random"), "{rows:?}");
    for file in ["config.toml", "metrics.jsonl", "eval.json", "actor-0.log", "actor-1.log"] {
        assert!(run_dir.join(file).is_file(), "run dir lacks {file}");
    }
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let last: Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert!(last["pushes_applied"].as_u64().unwrap() >= 2000, "{last}");
    for key in ["entropy", "grad_norm", "live_g_fraction", "summed_feature_norm"] {
        assert!(last[key].as_f64().is_some(), "metrics lack {key}: {last}");
    }
    (pct("rl-deterministic"), pct("rl-stochastic"), pct("random"))
}

#[test]
fn short_training_on_an_easy_scenario_beats_random() {
    // Reproducible: the 2,000 gradients are applied in the same order whatever the machine's load, so the
    // outcome is one number, not a draw (34.6 points over random, BENCHMARKS.md "The learning tests' spread").
    let (learned, _, random) = learn_easy(&["--reproducible", "--seed", "1"]);
    assert!(learned > random + 10.0, "rl-deterministic {learned:.1}% does not beat random {random:.1}%");
}

#[test]
fn short_training_with_comas_counterfactual_baseline_beats_random_and_its_checkpoints_average() {
    // The baseline travels to the actors in the training settings; reproducible, so the outcome is one number
    // (67.5% against random's 32.4%; 15.5% with the advantage's sign flipped under this baseline).
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("easy.toml");
    std::fs::write(&config, EASY_RUN).unwrap();
    let run_dir = dir.path().join("run");
    let args = ["--updates", "2000", "--actors", "2", "--imitation-updates", "0", "--kickstart-weight", "0"];
    let extra = [
        "--reproducible",
        "--seed",
        "1",
        "--baseline",
        "counterfactual",
        "--checkpoint-every",
        "200",
        "--keep-checkpoints",
        "10",
    ];
    let output = train(&run_dir, &config, &[&args[..], &extra].concat());
    assert!(output.status.success(), "learner train failed: {}", stderr(&output));
    let recorded = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(recorded.contains("baseline = \"counterfactual\""), "{recorded}");
    let rows: Vec<Value> = serde_json::from_str(&stdout(&output)).unwrap();
    let pct = |name: &str| rows.iter().find(|r| r["policy"] == name).unwrap()["mean_capture_pct"].as_f64().unwrap();
    let (learned, random) = (pct("rl-deterministic"), pct("random"));
    assert!(learned > random + 10.0, "rl-deterministic {learned:.1}% does not beat random {random:.1}%");

    // The mean of the newest checkpoints evaluates; more than the run kept is refused, naming both counts.
    let eval = |average: &str| {
        let run_dir = run_dir.to_str().unwrap();
        let args = ["eval", "--checkpoint", run_dir, "--average-last", average, "--policy", "rl-deterministic"];
        run("learner", &[&args[..], &["--episodes", "3", "--json"]].concat())
    };
    let averaged = eval("3");
    assert!(averaged.status.success(), "{}", stderr(&averaged));
    assert!(stderr(&averaged).contains("checkpoints=3"), "{}", stderr(&averaged));
    let kept = vsn_artifacts::checkpoint::list(&run_dir.join("checkpoints")).unwrap().len();
    let refused = eval("999");
    assert!(!refused.status.success());
    let expected = format!("an average of the newest 999 checkpoints needs 999 readable ones, it holds {kept}");
    assert!(stderr(&refused).contains(&expected), "{}", stderr(&refused));
}

#[test]
fn a_policy_trained_with_the_planner_prior_is_evaluated_with_the_prior_its_run_recorded() {
    // The prior travels to the actors in the training settings and is recorded in the run dir, where `eval`
    // reads it; reproducible, so the figures are fixed (against the planner: −31.90 tilted, −62.83 the network alone).
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("easy.toml");
    std::fs::write(&config, EASY_RUN).unwrap();
    let run_dir = dir.path().join("run");
    let args = ["--updates", "300", "--actors", "2", "--imitation-updates", "0", "--kickstart-weight", "0"];
    let extra = ["--reproducible", "--seed", "1", "--prior", "planner", "--eval-episodes", "5"];
    let output = train(&run_dir, &config, &[&args[..], &extra].concat());
    assert!(output.status.success(), "learner train failed: {}", stderr(&output));
    let recorded = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(recorded.contains("prior = \"planner\""), "{recorded}");

    let eval = |prior: &[&str]| {
        let args = ["eval", "--checkpoint", run_dir.to_str().unwrap(), "--policy", "rl-deterministic,planner"];
        let output =
            run("learner", &[&args[..], prior, &["--episodes", "20", "--versus", "planner", "--json"]].concat());
        assert!(output.status.success(), "{}", stderr(&output));
        let rows: Vec<Value> = serde_json::from_str(&stdout(&output)).unwrap();
        let lead = rows[0]["versus"]["mean_pct"].as_f64().unwrap_or_else(|| panic!("{rows:?}"));
        (lead, stderr(&output))
    };
    // The recorded rule with a tilt no learned logit outweighs is the planner itself, to the episode.
    let (tilted, log) = eval(&[]);
    assert!(log.contains("tilted towards a rule") && log.contains("Planner"), "{log}");
    let (heavy, _) = eval(&["--prior-weight", "60"]);
    assert_eq!(heavy, 0.0, "rl-deterministic under a tilt of 60 is not the planner");
    // The network's own distribution, the prior left out, plays otherwise than the tilted one.
    let (own, log) = eval(&["--prior", "none"]);
    assert!(!log.contains("tilted towards a rule"), "{log}");
    assert_ne!(own, tilted, "the network alone plays as the tilted policy");
    eprintln!("against the planner: tilted {tilted:+.2}, the network alone {own:+.2}");
}

#[test]
fn short_asynchronous_training_on_an_easy_scenario_learns() {
    // Asynchronous, as training runs: the order of pushes is the machine's, and so is the outcome. The policy's
    // own distribution is what learning moves and what the order moves least: over 44 runs, loaded and not, the
    // learned rl-stochastic beat random by 14.3 to 34.8 points, and a policy that learns nothing (a rate of 1e-12)
    // by −0.1 and 2.4 (BENCHMARKS.md "The learning tests' spread"). Its most likely action is the order's: 15 to
    // 42 points over random in those runs, yet once in CI 1.3 under it, with rl-stochastic above it; the
    // reproducible test above holds rl-deterministic to 10 points over random.
    let (_, stochastic, random) = learn_easy(&[]);
    assert!(stochastic > random + 7.0, "rl-stochastic {stochastic:.1}% is not 7 points over random {random:.1}%");
}

#[test]
fn sixteen_actors_waste_few_gradients_and_updates_average_several_pushes() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(
        &config,
        "[scenario.sensors]\ncount = [1, 2]\n[scenario.objects]\ncount = [1, 6]\n[scenario.episode]\n\
         agent_steps = [10, 20]\n[training]\nt_max = 5\nenvs_per_actor = 1\n",
    )
    .unwrap();
    let run_dir = dir.path().join("run");
    let output =
        train(&run_dir, &config, &["--updates", "800", "--actors", "16", "--eval-episodes", "5", "--no-tensorboard"]);
    assert!(output.status.success(), "learner train failed: {}", stderr(&output));
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let last: Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    let count = |key: &str| last[key].as_u64().unwrap_or_else(|| panic!("metrics lack {key}: {last}"));
    let (received, used, updates) = (count("pushes_received"), count("pushes_applied"), count("updates"));
    assert!(used >= 800, "{last}");
    // The default bound (64 versions) kept: at most 2% of the gradients the actors computed go unused.
    let dropped: u64 = last["dropped_by_reason"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert!(dropped * 50 <= received, "{dropped} of {received} gradients wasted: {last}");
    assert_eq!(count("stale_dropped"), last["dropped_by_reason"]["stale"].as_u64().unwrap_or(0));
    // Sixteen connected actors ask for ⌈2·16 / 4⌉ = 8 pushes an update; updates that met their deadline first
    // hold fewer, but most gather several.
    assert!(used >= 2 * updates, "{used} gradients in {updates} updates: {last}");
    assert_eq!(last["version"].as_u64(), Some(updates), "one version an update");
    assert!(count("agent_steps_computed") >= count("agent_steps"), "{last}");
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
            "5",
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
    // 60 gradients are 20 rounds of one push per slot, each one update: versions 5 to 20, the newest 3 kept.
    assert_eq!(names.len(), 3, "checkpoints at versions 10, 15 and 20 (exactly 20 updates): {names:?}");
    assert!(names[2].contains("20"), "{names:?}");
    let ((second, second_eval), _) = train("second", "7");
    assert_eq!(first, second, "the same seed gives bit-identical checkpoints");
    assert_eq!(first_eval, second_eval, "and the same evaluation");
    let ((other, _), _) = train("other", "8");
    assert_ne!(first.last().unwrap().1, other.last().unwrap().1, "another seed gives other weights");
    let last: Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["out_of_step"].as_u64(), Some(0), "no push was out of step: {last}");
    assert_eq!((last["updates"].as_u64(), last["pushes_applied"].as_u64()), (Some(20), Some(60)), "{last}");
    assert_eq!(last["staleness"].as_f64(), Some(0.0), "every push of a round is from the round's weights: {last}");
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

#[test]
fn train_stops_with_the_learners_error_as_soon_as_its_apply_thread_fails() {
    use vsn_tests::{binary, small_run_config, wait_until, wait_with_timeout};
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let (run_dir, log_path) = (dir.path().join("run"), dir.path().join("train.log"));
    let flags = ["--minutes", "10", "--actors", "2", "--checkpoint-every", "2", "--max-checkpoint-failures", "2"];
    let child = std::process::Command::new(binary("learner"))
        .args(["train", "--run-dir", run_dir.to_str().unwrap(), "--config", &config])
        .args(flags)
        .args(["--eval-every", "0", "--render-every", "0", "--no-tensorboard", "--eval-episodes", "2"])
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    // Stopped (SIGTERM, so that it stops its actors) if the test fails before it exits.
    let mut child = vsn_tests::Terminated(child);
    let checkpoints = run_dir.join("checkpoints");
    let saved = || vsn_artifacts::checkpoint::list(&checkpoints).is_ok_and(|found| !found.is_empty());
    wait_until("the first checkpoint", std::time::Duration::from_secs(120), saved);
    // The disk goes bad under the running job: a file where the checkpoint folder was.
    std::fs::rename(&checkpoints, dir.path().join("moved")).unwrap();
    std::fs::write(&checkpoints, b"not a folder").unwrap();
    // Two failed writes later the apply thread fails, and the job ends with its reason: not at --minutes 10.
    let status = wait_with_timeout(&mut child.0, std::time::Duration::from_secs(120))
        .expect("learner train exits once its learner has failed");
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(!status.success(), "{log}");
    assert!(log.contains("the learner stopped before training ended"), "{log}");
    assert!(log.contains("2 checkpoint writes in a row failed"), "{log}");
}

#[test]
fn train_refuses_live_evaluation_seeds_that_overlap_the_final_ones() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("easy.toml");
    std::fs::write(&config, EASY_RUN).unwrap();
    let overlapping = ["--updates", "10", "--live-eval-seed", "50", "--eval-seed", "1", "--eval-episodes", "100"];
    let output = train(&dir.path().join("run"), &config, &overlapping);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("overlap the final evaluation's (1..=100"), "{}", stderr(&output));
}

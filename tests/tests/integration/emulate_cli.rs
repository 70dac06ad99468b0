//! `learner emulate` through the built binary: a small cluster in virtual time, the same for its seed, its
//! batches and staleness those the learner's rule gives, and it learns; its run dir works with `eval` and `plot`.

use vsn_tests::{run, small_run_config, stderr, stdout};

/// `learner emulate` of 16 machines for 4,000 gradients with a final evaluation of 100 episodes (`extra` added).
fn emulate(dir: &std::path::Path, config: &str, extra: &[&str]) -> serde_json::Value {
    let sixteen = ["--machines", "16", "--updates", "4000", "--eval-episodes", "100"];
    emulate_with(dir, config, &[&sixteen[..], extra].concat())
}

/// `learner emulate --run-dir DIR --config CONFIG --seed 3 --row-us 20 ARGS…`: its `emulation.json`.
fn emulate_with(dir: &std::path::Path, config: &str, args: &[&str]) -> serde_json::Value {
    let dir = dir.to_str().unwrap();
    let mut all = vec!["emulate", "--run-dir", dir, "--config", config, "--seed", "3", "--row-us", "20"];
    all.extend_from_slice(&["--json", "--no-tensorboard"]);
    all.extend_from_slice(args);
    let output = run("learner", &all);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = std::fs::read_to_string(std::path::Path::new(dir).join("emulation.json")).unwrap();
    serde_json::from_str(&summary).unwrap()
}

/// The bytes of run dir `run`'s newest checkpoint.
fn newest(run: &std::path::Path) -> Vec<u8> {
    let mut files: Vec<_> = std::fs::read_dir(run.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    std::fs::read(files.last().unwrap()).unwrap()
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
    assert!(newest(&a) == newest(&b), "two runs of one seed end with the same checkpoint");
    assert_eq!(first["virtual_s"], second["virtual_s"]);
    // 16 machines pushing: ⌈2·16 / 4⌉ = 8 pushes an update, staleness near the target of 3. The tiny scenario's
    // rollouts outrun the learner's 0.75 ms a push, so a line forms and an update takes it first, up to 4 × 8
    // (`Applier::ready`): the mean batch is above the target (10.08 for this seed) and never above 32.
    let (batch, staleness) = (first["mean_batch"].as_f64().unwrap(), first["mean_staleness"].as_f64().unwrap());
    assert!(batch > 8.0 && batch <= 32.0, "mean batch {batch}: {first}");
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
fn an_emulated_cluster_behind_relays_sums_as_the_relays_rule_says_and_the_learner_counts_every_member() {
    // 32 machines on 4 hosts, each host's 8 pushing to its relay: the relays' code (`server::sums`) at virtual
    // instants. A relay's sum aims at ⌈2·8 / 4⌉ = 4 gradients, the learner's batch at ⌈2·32 / 4⌉ = 16.
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let relayed = ["--machines", "32", "--hosts", "4", "--updates", "1500", "--eval-episodes", "0"];
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let first = emulate_with(&a, &config, &relayed);
    let second = emulate_with(&b, &config, &relayed);
    assert!(newest(&a) == newest(&b), "two runs of one seed behind relays end with the same checkpoint");
    assert_eq!((&first["virtual_s"], &first["relay_sums"]), (&second["virtual_s"], &second["relay_sums"]));
    let count = |key: &str| first[key].as_u64().unwrap_or_else(|| panic!("{key} in {first}"));
    assert_eq!(count("hosts"), 4);
    // Every gradient came in a relay's sum, and the learner counted each member as a gradient, not a sum as one.
    assert_eq!(count("pushes"), count("relay_gradients"), "{first}");
    let mean_sum = count("relay_gradients") as f64 / count("relay_sums") as f64;
    assert!(mean_sum > 2.0 && mean_sum <= 4.5, "mean sum {mean_sum}: {first}");
    let (batch, staleness) = (first["mean_batch"].as_f64().unwrap(), first["mean_staleness"].as_f64().unwrap());
    assert!(batch > 8.0 && batch <= 64.0, "mean batch {batch}: {first}");
    assert!((2.0..=5.0).contains(&staleness), "mean staleness {staleness}: {first}");
    let (learner, relay) =
        (first["learner_utilisation"].as_f64().unwrap(), first["relay_utilisation"].as_f64().unwrap());
    // Shares of the virtual time: the tiny scenario's rollouts keep the learner about busy all the time.
    assert!(learner > 0.5 && learner <= 1.0 && relay > 0.0 && relay < learner, "{first}");
    // Hosts need machines.
    let run_dir = dir.path().join("refused");
    let args = ["emulate", "--machines", "2", "--hosts", "3", "--updates", "5", "--row-us", "20", "--run-dir"];
    let output = run("learner", &[&args[..], &[run_dir.to_str().unwrap()]].concat());
    assert!(!output.status.success() && stderr(&output).contains("3 hosts for 2 machines"), "{}", stderr(&output));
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

/// Issue 48: many machines starting together. On the rule before (an actor counted from its second push, a full
/// batch applied with a longer line of pushes waiting, staleness weights that the optimizer's normalisation
/// scaled back up), 128 emulated machines made about 30 updates of single gradients in their first 0.2 virtual
/// seconds while the rest of the first round, computed from the first weights, waited: 299 gradients past the
/// staleness tolerance and a value loss of 1,624 at 0.4 s (the 256-machine run's was 107,733; its policy ended
/// below random). Now the first round's batches grow as it arrives and take the line first.
#[test]
fn a_hundred_and_twenty_eight_machines_starting_together_make_no_stale_burst_and_the_value_head_holds() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let run_dir = run_dir.to_str().unwrap();
    let args = [
        "emulate",
        "--run-dir",
        run_dir,
        "--machines",
        "128",
        "--envs",
        "2",
        "--minutes",
        "0.02",
        "--row-us",
        "4.2107",
        "--record-every",
        "0.2",
        "--eval-episodes",
        "0",
        "--seed",
        "1",
        "--json",
        "--no-tensorboard",
    ];
    let output = run("learner", &args);
    assert!(output.status.success(), "{}", stderr(&output));
    let metrics = std::fs::read_to_string(std::path::Path::new(run_dir).join("metrics.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = metrics.lines().map(|line| serde_json::from_str(line).unwrap()).collect();
    assert!(records.len() >= 6, "a record every 0.2 virtual s for 1.2 s: {metrics}");
    let last = records.last().unwrap();
    assert_eq!(last["actors_pushing"], 128, "{last}");
    assert_eq!(last["downweighted"], 0, "no gradient past the staleness tolerance: {last}");
    let worst = records.iter().filter_map(|r| r["value_loss"].as_f64()).fold(0.0, f64::max);
    assert!(worst < 100.0, "the value loss peaked at {worst} (1,624 on the rule before):\n{metrics}");
}

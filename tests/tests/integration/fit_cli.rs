//! `learner fit` through the built binary: a site's tracks become a scenario that the other commands take, the
//! shipped TUD-Campus configs are what the command writes (the switching one the ground truth's fit with the
//! tracker output's id switches), and bad traffic options are refused by name.

use std::path::Path;

use vsn_common::ScenarioConfig;
use vsn_tests::{run, stderr, stdout};

/// A MOT file of walkers entering at the west border every 12 frames and crossing eastwards, two people standing
/// inside the frame from the start, over 120 frames of 640×480.
fn walkers() -> String {
    let mut text = String::new();
    for walker in 0..9u32 {
        let entry = 1 + 12 * walker;
        for frame in entry..=120 {
            let x = 3.0 * f64::from(frame - entry);
            if x > 600.0 {
                break;
            }
            let y = 150.0 + 20.0 * f64::from(walker % 5);
            text.push_str(&format!("{frame},{},{x},{y},30,70,1,-1,-1,-1\n", walker + 1));
        }
    }
    for frame in 1..=120 {
        text.push_str(&format!("{frame},20,300,300,30,70,1,-1,-1,-1\n{frame},21,450,100,30,70,1,-1,-1,-1\n"));
    }
    text
}

#[test]
fn fit_writes_a_scenario_of_the_sites_traffic_that_eval_takes_and_prints_its_check() {
    let dir = tempfile::tempdir().unwrap();
    let tracks = dir.path().join("walkers.txt");
    std::fs::write(&tracks, walkers()).unwrap();
    let site = dir.path().join("site.toml");
    let output = run(
        "learner",
        &["fit", "--tracks", tracks.to_str().unwrap(), "--out", site.to_str().unwrap(), "--check-episodes", "50"],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let table = stdout(&output);
    assert!(table.contains("| statistic | tracks | simulated (50 episodes) |"), "{table}");
    assert!(table.contains("| west: arrivals / 100 ticks |"), "{table}");

    let fitted = ScenarioConfig::from_file(&site).unwrap();
    let zones: Vec<&str> = fitted.traffic.zones.iter().map(|z| z.name.as_str()).collect();
    assert_eq!(zones, ["west"], "one entry, the west border: {fitted:#?}");
    let west = &fitted.traffic.zones[0];
    // 8 walkers set off in the 119 frames after the first (the first one is present at the start).
    assert!((west.rate - 8.0 / 119.0).abs() < 1e-9, "{}", west.rate);
    assert!(west.heading.min.abs() < 1e-9 && west.heading.max.abs() < 1e-9, "due east: {:?}", west.heading);
    assert_eq!(fitted.traffic.initial.min, 3, "walker 1 and the two standing");
    assert_eq!(fitted.episode.agent_steps.min, 119);
    // 3 px a frame is 3/640 of the scene's side.
    assert!((fitted.objects.speed.min - 3.0 / 640.0).abs() < 1e-3, "{:?}", fitted.objects.speed);

    let eval = run(
        "learner",
        &["eval", "--config", site.to_str().unwrap(), "--policy", "greedy,planner", "--episodes", "4", "--json"],
    );
    assert!(eval.status.success(), "{}", stderr(&eval));
    let summaries: Vec<serde_json::Value> = serde_json::from_str(&stdout(&eval)).unwrap();
    assert!(summaries.iter().all(|s| s["appeared"].as_u64().unwrap() >= 4 * 10), "{summaries:?}");
}

#[test]
fn the_shipped_tud_campus_configs_are_what_fit_writes_from_the_fetched_tracks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let data = root.join("target/mot-data/TUD-Campus");
    if !data.join("gt.txt").is_file() {
        let why = format!("MOT15 TUD-Campus data absent ({}); run scripts/fetch-mot-data.sh", data.display());
        vsn_tests::skip("the shipped TUD-Campus configs against a fresh fit", &why);
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut fitted = Vec::new();
    for (file, shipped) in [("gt.txt", "tud-campus.toml"), ("test.txt", "tud-campus-tracker.toml")] {
        let out = dir.path().join(shipped);
        let output = run(
            "learner",
            &[
                "fit",
                "--tracks",
                data.join(file).to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--check-episodes",
                "10",
            ],
        );
        assert!(output.status.success(), "{}", stderr(&output));
        let fresh = ScenarioConfig::from_file(&out).unwrap();
        let shipped = ScenarioConfig::from_file(&root.join("configs").join(shipped)).unwrap();
        assert_eq!(fresh, shipped, "configs/{shipped:?} is not what `learner fit` writes from {file} now");
        fitted.push(fresh);
    }
    // The ground truth's fit with the tracker output's id switches.
    let [mut switching, tracker] = <[ScenarioConfig; 2]>::try_from(fitted).unwrap();
    assert!(tracker.traffic.id_switch_probability > 0.0 && switching.traffic.id_switch_probability == 0.0);
    switching.traffic.id_switch_probability = tracker.traffic.id_switch_probability;
    let shipped = ScenarioConfig::from_file(&root.join("configs/tud-campus-switching.toml")).unwrap();
    assert_eq!(
        shipped, switching,
        "configs/tud-campus-switching.toml is not the ground truth's fit with the tracker's switches"
    );
}

#[test]
fn bad_traffic_options_and_bad_fit_input_are_refused_naming_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    for (text, expected) in [
        ("[[traffic.zones]]\nregion = [-1.0, 0.0, -0.9, 0.5]\nrate = 2.0\n", "traffic.zones[0].rate: 2"),
        (
            "[[traffic.zones]]\nregion = [-1.0, 0.0, -0.9, 0.5]\nrate = 0.1\nlight = { period = 10, green = 20 }\n",
            "traffic.zones[0].light.green: 20",
        ),
        ("[traffic]\nspeed_noise = -1.0\n", "traffic.speed_noise: -1"),
    ] {
        std::fs::write(&bad, text).unwrap();
        let output = run("learner", &["eval", "--config", bad.to_str().unwrap(), "--episodes", "1"]);
        assert!(!output.status.success(), "{text}");
        assert!(stderr(&output).contains(expected), "{text}: {}", stderr(&output));
    }
    let missing = dir.path().join("missing.txt");
    let out = dir.path().join("site.toml");
    let output = run("learner", &["fit", "--tracks", missing.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("missing.txt"), "{}", stderr(&output));
    std::fs::write(&missing, "1,1,10,10,20\n").unwrap();
    let output = run("learner", &["fit", "--tracks", missing.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("line 1: 5 fields"), "{}", stderr(&output));
    assert!(!out.exists(), "nothing written for bad input");
}

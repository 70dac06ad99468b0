//! `learner eval` through the built binary: the table, JSON, traces, the calibration, and bad input.

use std::collections::{BTreeMap, BTreeSet};

use serde_json::Value;
use vsn_tests::{run, stderr, stdout};

fn eval_json(args: &[&str]) -> Vec<Value> {
    let mut full = vec!["eval", "--json"];
    full.extend_from_slice(args);
    let output = run("learner", &full);
    assert!(output.status.success(), "learner eval failed: {}", stderr(&output));
    serde_json::from_str::<Value>(&stdout(&output)).unwrap().as_array().unwrap().clone()
}

#[test]
fn table_lists_every_policy_on_the_same_seeds() {
    let output = run("learner", &["eval", "--episodes", "20", "--seed", "3"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 5, "{text}");
    assert!(lines[0].contains("% captured") && lines[0].contains("captured/appeared"), "{text}");
    let appeared: BTreeSet<&str> = lines[1..]
        .iter()
        .map(|line| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            assert_eq!(fields.last(), Some(&"20"), "{line}");
            assert_eq!(fields[2], "±", "{line}");
            fields[4].split('/').nth(1).unwrap()
        })
        .collect();
    // Every policy faced the same objects.
    assert_eq!(appeared.len(), 1, "{text}");
    for (line, name) in lines[1..].iter().zip(["random", "random-no-stay", "lawn-mower", "greedy"]) {
        assert!(line.starts_with(name), "{line}");
    }
}

#[test]
fn baselines_land_near_the_papers_table_1() {
    let rows = eval_json(&["--policy", "random,random-no-stay,lawn-mower,greedy", "--episodes", "100", "--seed", "1"]);
    let pct: BTreeMap<&str, f64> =
        rows.iter().map(|r| (r["policy"].as_str().unwrap(), r["mean_capture_pct"].as_f64().unwrap())).collect();
    for (policy, paper) in [("random", 44.75), ("random-no-stay", 46.28), ("lawn-mower", 64.44)] {
        let ours = pct[policy];
        assert!((ours - paper).abs() <= 4.0, "{policy}: {ours:.2}% against the paper's {paper}%");
    }
    assert!(pct["greedy"] > pct["lawn-mower"] + 10.0, "greedy is the strong hand-made target: {pct:?}");
    for row in &rows {
        assert_eq!(row["episodes"], 100);
        for key in ["ci95_pct", "captured", "appeared", "pooled_capture_pct"] {
            assert!(row.get(key).is_some(), "missing {key}: {row}");
        }
    }
}

#[test]
fn the_oracle_and_the_bound_are_labelled_and_ordered() {
    let rows = eval_json(&["--policy", "greedy,oracle", "--bound", "--episodes", "30", "--seed", "1"]);
    let names: Vec<&str> = rows.iter().map(|r| r["policy"].as_str().unwrap()).collect();
    assert_eq!(names, ["greedy", "oracle (sees the future)", "reachable (upper bound)"], "labelled as no real policy");
    let (greedy, oracle, bound) = (&rows[0], &rows[1], &rows[2]);
    assert_eq!(greedy["appeared"], bound["appeared"], "the same objects");
    let captured = |row: &Value| row["captured"].as_u64().unwrap();
    // Per episode no policy passes the bound (the unit tests check it episode by episode); summed too.
    assert!(captured(greedy) <= captured(bound) && captured(oracle) <= captured(bound), "{rows:?}");
    assert!(captured(oracle) > captured(greedy), "foresight captures more than greedy: {rows:?}");
    let dir = tempfile::tempdir().unwrap();
    let partial = dir.path().join("partial.toml");
    std::fs::write(&partial, "[capture]\nrequired_fraction = 0.5\n").unwrap();
    assert_refused(&["eval", "--bound", "--config", partial.to_str().unwrap()], "whole-box capture rule");
}

#[test]
fn json_is_deterministic_and_threads_do_not_change_it() {
    let one = eval_json(&["--episodes", "12", "--seed", "9", "--threads", "1"]);
    let two = eval_json(&["--episodes", "12", "--seed", "9", "--threads", "2"]);
    assert_eq!(one, two);
}

#[test]
fn trace_lets_anyone_recompute_the_metric() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.jsonl");
    let rows =
        eval_json(&["--policy", "lawn-mower", "--episodes", "3", "--seed", "40", "--trace", trace.to_str().unwrap()]);
    let text = std::fs::read_to_string(&trace).unwrap();

    let mut captured_total = 0u64;
    let mut ids: BTreeMap<u64, BTreeSet<u64>> = BTreeMap::new();
    let mut marked: BTreeMap<(u64, u64), bool> = BTreeMap::new();
    let mut last_tick: BTreeMap<u64, u64> = BTreeMap::new();
    for line in text.lines() {
        let v: Value = serde_json::from_str(line).unwrap();
        let episode = v["episode"].as_u64().unwrap();
        let tick = v["tick"].as_u64().unwrap();
        assert_eq!(v["policy"], "lawn-mower");
        // Ticks run 0, 1, 2, … within an episode.
        let expected = last_tick.get(&episode).map_or(0, |t| t + 1);
        assert_eq!(tick, expected, "{line}");
        last_tick.insert(episode, tick);
        assert!(v["agent_step"].as_u64().is_some());
        for sensor in v["sensors"].as_array().unwrap() {
            let b: Vec<f64> = sensor.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            assert!(b[0] >= -1.0 && b[1] >= -1.0 && b[2] <= 1.0 && b[3] <= 1.0 && b[0] < b[2] && b[1] < b[3]);
        }
        let mut newly = 0;
        for object in v["objects"].as_array().unwrap() {
            let id = object["id"].as_u64().unwrap();
            assert_eq!(object["box"].as_array().unwrap().len(), 4);
            let captured = object["captured"].as_bool().unwrap();
            ids.entry(episode).or_default().insert(id);
            let before = marked.insert((episode, id), captured).unwrap_or(false);
            assert!(!before || captured, "object {id} lost its mark");
            newly += u64::from(captured && !before);
        }
        let reward = v["reward"].as_u64().unwrap();
        assert_eq!(reward, newly, "reward counts the first captures of the tick: {line}");
        captured_total += reward;
    }
    assert_eq!(last_tick.keys().copied().collect::<Vec<_>>(), vec![40, 41, 42]);
    assert_eq!(captured_total, rows[0]["captured"].as_u64().unwrap());
    let appeared: u64 = ids.values().map(|s| s.len() as u64).sum();
    assert_eq!(appeared, rows[0]["appeared"].as_u64().unwrap());
}

#[test]
fn config_file_changes_the_scenario() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("one.toml");
    std::fs::write(&path, "[sensors]\ncount = [1, 1]\n[objects]\ncount = [2, 2]\ninitial_fraction = [1.0, 1.0]\n")
        .unwrap();
    let rows = eval_json(&["--policy", "random", "--episodes", "5", "--config", path.to_str().unwrap()]);
    assert_eq!(rows[0]["appeared"], 10);
}

#[test]
fn versus_adds_each_policys_paired_difference_from_the_reference() {
    let rows = eval_json(&["--policy", "random,greedy", "--episodes", "30", "--versus", "greedy"]);
    let (random, greedy) = (&rows[0], &rows[1]);
    assert!(greedy.get("versus").is_none(), "{greedy}");
    let versus = &random["versus"];
    assert_eq!((versus["reference"].as_str(), versus["episodes"].as_u64()), (Some("greedy"), Some(30)), "{random}");
    // Same episodes, same appearances: the mean difference is the difference of the means.
    let means = random["mean_capture_pct"].as_f64().unwrap() - greedy["mean_capture_pct"].as_f64().unwrap();
    assert!((versus["mean_pct"].as_f64().unwrap() - means).abs() < 1e-9, "{random} {greedy}");
    assert!(versus["ci95_pct"].as_f64().unwrap() > 0.0, "{random}");

    let output = run("learner", &["eval", "--policy", "random,greedy", "--episodes", "30", "--versus", "greedy"]);
    let table = stdout(&output);
    let lines: Vec<&str> = table.lines().collect();
    assert!(lines[0].ends_with("vs greedy") && lines[2].ends_with('—'), "{table}");
    let cell = format!("{:+.2} ± {:.2}", versus["mean_pct"].as_f64().unwrap(), versus["ci95_pct"].as_f64().unwrap());
    assert!(lines[1].ends_with(&cell), "{cell:?} in {table}");

    // The reference is found by its flag, whatever its row is labelled.
    let rows = eval_json(&["--policy", "greedy,oracle", "--episodes", "5", "--versus", "oracle"]);
    assert_eq!(rows[0]["versus"]["reference"], "oracle (sees the future)", "{rows:?}");
}

fn assert_refused(args: &[&str], expected: &str) {
    let output = run("learner", args);
    assert!(!output.status.success(), "{args:?} should fail");
    let message = stderr(&output);
    assert!(message.contains(expected), "{args:?}: expected {expected:?} in {message:?}");
}

#[test]
fn bad_input_is_refused_with_a_message_naming_it() {
    assert_refused(&["eval", "--policy", "random,wizard"], "unknown policy \"wizard\"");
    assert_refused(&["eval", "--episodes", "0"], "--episodes");
    assert_refused(
        &["eval", "--policy", "random,greedy", "--versus", "lawn-mower"],
        "--versus lawn-mower is not among --policy (random,greedy)",
    );
    assert_refused(&["eval", "--config", "/nonexistent/scenario.toml"], "/nonexistent/scenario.toml");

    let dir = tempfile::tempdir().unwrap();
    for (text, expected) in [
        ("[sensors]\ncount = [5, 1]\n", "sensors.count: min 5 is above max 1"),
        ("[objects]\nwidth = [-0.1, 0.1]\n", "objects.width: -0.1"),
        ("[sensors]\nview_width = [0.5, 2.0]\n", "sensors.view_width: 2"),
        ("[objects]\nspeeed = [0.1, 0.2]\n", "speeed"),
        ("[episode]\nagent_steps = \"long\"\n", "agent_steps"),
    ] {
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, text).unwrap();
        assert_refused(&["eval", "--config", path.to_str().unwrap()], expected);
    }
}

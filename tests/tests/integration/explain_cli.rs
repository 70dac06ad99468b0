//! `learner explain` through the built binary, on a checkpoint a real learner wrote.

use vsn_common::observe::relation_count;
use vsn_tests::{LearnerProcess, gif_summary, run, stderr, stdout};

#[test]
fn explain_prints_each_relations_contribution_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let mut learner = LearnerProcess::start(dir.path(), &["--seed", "5"]);
    assert!(learner.terminate(), "the learner writes its checkpoint at shutdown");
    let run_dir = dir.path().to_str().unwrap();

    let output = run("learner", &["explain", "--checkpoint", run_dir, "--seed", "4", "--steps", "2..5", "--json"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let steps: Vec<serde_json::Value> = serde_json::from_str(&stdout(&output)).unwrap();
    assert_eq!(steps.iter().map(|s| s["step"].as_u64().unwrap()).collect::<Vec<_>>(), vec![2, 3, 4]);
    for step in &steps {
        let probabilities: Vec<f64> =
            step["action_probabilities"].as_array().unwrap().iter().map(|p| p.as_f64().unwrap()).collect();
        assert_eq!(probabilities.len(), 5);
        assert!((probabilities.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{probabilities:?}");
        let relations = step["relations"].as_array().unwrap();
        let sensors = relations
            .iter()
            .filter(|r| r["from"]["kind"] == "sensor")
            .map(|r| r["from"]["index"].as_u64().unwrap())
            .max()
            .unwrap() as usize
            + 1;
        let objects = relations.iter().filter(|r| r["to"]["kind"] == "object").count() / sensors;
        assert_eq!(relations.len(), relation_count(sensors, objects), "one entry a relation row");
        assert!(relations.iter().all(|r| r["contribution"].as_f64().unwrap().is_finite()));
        assert!(relations.iter().any(|r| r["contribution"].as_f64().unwrap() != 0.0));
    }

    let gif_path = dir.path().join("explain.gif");
    let drawn = run(
        "learner",
        &["explain", "--checkpoint", run_dir, "--steps", "3..7", "--size", "160", "--out", gif_path.to_str().unwrap()],
    );
    assert!(drawn.status.success(), "{}", stderr(&drawn));
    let (frames, width, height, colours) = gif_summary(&gif_path);
    assert_eq!((width, height), (160, 176));
    assert_eq!(frames, 4, "one frame a step");
    assert!(colours.contains(&3), "the explained sensor is drawn in cyan: {colours:?}");
    assert!(colours.contains(&5) || colours.contains(&6), "relations are drawn green or red: {colours:?}");

    let text = run("learner", &["explain", "--checkpoint", run_dir, "--steps", "0..2"]);
    assert!(text.status.success(), "{}", stderr(&text));
    assert_eq!(stdout(&text).lines().filter(|l| l.starts_with("step")).count(), 2, "{}", stdout(&text));

    for (steps, expected) in
        [("5..5", "FIRST must be below END"), ("x..3", "not a step number"), ("7", "not FIRST..END")]
    {
        let refused = run("learner", &["explain", "--checkpoint", run_dir, "--steps", steps]);
        assert!(!refused.status.success());
        assert!(stderr(&refused).contains(expected), "{steps}: {}", stderr(&refused));
    }
    let refused = run("learner", &["explain", "--checkpoint", run_dir, "--sensor", "9"]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("sensor 9 asked for"), "{}", stderr(&refused));
}

#[test]
fn explain_over_tracker_output_follows_the_tracked_boxes() {
    let dir = tempfile::tempdir().unwrap();
    let mut learner = LearnerProcess::start(dir.path(), &["--seed", "6"]);
    assert!(learner.terminate(), "the learner writes its checkpoint at shutdown");
    let run_dir = dir.path().to_str().unwrap();
    // Two people walking right, 4 px a frame, over 10 frames of 640×480.
    let tracks = dir.path().join("tracks.txt");
    let text: String =
        (1..=10).map(|f| format!("{f},1,{},100,40,80,1\n{f},2,{},300,40,80,1\n", 100 + 4 * f, 400 + 4 * f)).collect();
    std::fs::write(&tracks, text).unwrap();
    let output = run(
        "learner",
        &["explain", "--checkpoint", run_dir, "--tracks", tracks.to_str().unwrap(), "--steps", "0..3", "--json"],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let steps: Vec<serde_json::Value> = serde_json::from_str(&stdout(&output)).unwrap();
    assert_eq!(steps.len(), 3);
    // Step k shows frame k + 1: the first person's left edge at 100 + 4(k + 1) px, in scene units.
    for (k, step) in steps.iter().enumerate() {
        let boxes = step["object_boxes"].as_array().unwrap();
        let lefts: Vec<f64> = boxes.iter().map(|b| b[0].as_f64().unwrap()).collect();
        let expected = |start: f64| (start + 4.0 * (k as f64 + 1.0) - 320.0) * 2.0 / 640.0;
        // Captured people leave the observation; at step 0 nothing is captured yet (captures come in ticks).
        assert!(boxes.len() <= 2 && (k > 0 || boxes.len() == 2), "step {k}: {lefts:?}");
        for left in &lefts {
            let matches = [100.0, 400.0].iter().any(|&start| (left - expected(start)).abs() < 1e-9);
            assert!(matches, "step {k}: a box at {left}, not where a track is at frame {}", k + 1);
        }
    }
    let missing = run("learner", &["explain", "--checkpoint", run_dir, "--tracks", "/nonexistent/tracks.txt"]);
    assert!(!missing.status.success());
    assert!(stderr(&missing).contains("/nonexistent/tracks.txt"), "{}", stderr(&missing));
}

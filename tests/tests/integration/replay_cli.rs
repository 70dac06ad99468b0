//! `learner replay` through the built binary: a small tracker file with real-world quirks, bad input, and the real
//! MOT15 TUD-Campus data when `scripts/fetch-mot-data.sh` has fetched it.

use std::path::Path;

use vsn_tests::{LearnerProcess, gif_summary, run, stderr, stdout};

fn replay_json(args: &[&str]) -> Vec<serde_json::Value> {
    let mut all = vec!["replay", "--json"];
    all.extend(args);
    let output = run("learner", &all);
    assert!(output.status.success(), "{}", stderr(&output));
    serde_json::from_str(&stdout(&output)).unwrap()
}

#[test]
fn replay_scores_every_policy_on_tracker_output_with_its_quirks() {
    let dir = tempfile::tempdir().unwrap();
    let tracks = dir.path().join("tracks.txt");
    // Out of order, blank lines, a missed detection (id 1 at frame 3), an id that ends (2) and one that comes back
    // after a long gap (1 at frame 60: a new object), a box across the frame edge (3).
    let mut text = String::from("\n");
    for frame in (1..=30).rev() {
        if frame != 3 {
            text.push_str(&format!("{frame},1,{},200,30,60,1,-1,-1,-1\n", 100 + 4 * frame));
        }
        if frame <= 12 {
            text.push_str(&format!("{frame},2,400,{},30,60,0.9,-1,-1,-1\n\n", 100 + 3 * frame));
        }
        text.push_str(&format!("{frame},3,{},400,40,60,0.8\n", 610 + frame));
    }
    text.push_str("60,1,50,50,30,60,1,-1,-1,-1\n");
    std::fs::write(&tracks, text).unwrap();
    let path = tracks.to_str().unwrap();
    let summaries = replay_json(&["--tracks", path, "--frame-size", "640x480", "--episodes", "4"]);
    let names: Vec<&str> = summaries.iter().map(|s| s["policy"].as_str().unwrap()).collect();
    assert_eq!(names, ["random", "random-no-stay", "lawn-mower", "greedy"]);
    for summary in &summaries {
        // 4 objects (ids 1, 2, 3 and id 1 again) in each of the 4 episodes.
        assert_eq!(summary["appeared"], 16, "{summary}");
        assert_eq!(summary["episodes"], 4);
        let pct = summary["mean_capture_pct"].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&pct));
    }

    // The learned policy from a checkpoint a learner wrote.
    let run_dir = dir.path().join("run");
    let mut learner = LearnerProcess::start(&run_dir, &[]);
    assert!(learner.terminate());
    let with_rl = replay_json(&[
        "--tracks",
        path,
        "--episodes",
        "2",
        "--checkpoint",
        run_dir.to_str().unwrap(),
        "--policy",
        "rl-deterministic,greedy",
        "--versus",
        "greedy",
    ]);
    assert_eq!(with_rl.len(), 2);
    assert_eq!(with_rl[0]["policy"], "rl-deterministic");
    // Paired over the same two draws: the mean difference is the difference of the means.
    let means = with_rl[0]["mean_capture_pct"].as_f64().unwrap() - with_rl[1]["mean_capture_pct"].as_f64().unwrap();
    let versus = &with_rl[0]["versus"];
    assert_eq!((versus["reference"].as_str(), versus["episodes"].as_u64()), (Some("greedy"), Some(2)), "{versus}");
    assert!((versus["mean_pct"].as_f64().unwrap() - means).abs() < 1e-9, "{with_rl:?}");
    assert!(with_rl[1].get("versus").is_none());

    // The overlay: one frame an agent step of the first episode (61 frames, 1 a tick: the initial one and 60 steps).
    let overlay = dir.path().join("overlay.gif");
    let output = run(
        "learner",
        &["replay", "--tracks", path, "--episodes", "1", "--policy", "greedy", "--out", overlay.to_str().unwrap()],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let (frames, width, height, _) = gif_summary(&overlay);
    assert_eq!((frames, width, height), (61, 400, 416));

    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "1,1,10,10,5,5\n\n2,1,ten,10,5,5\n").unwrap();
    let output = run("learner", &["replay", "--tracks", bad.to_str().unwrap()]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("line 3") && stderr(&output).contains("\"ten\""), "{}", stderr(&output));
    let output = run("learner", &["replay", "--tracks", path, "--frame-size", "640by480"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("WIDTHxHEIGHT"), "{}", stderr(&output));
}

#[test]
fn replay_on_the_real_tud_campus_tracks_when_fetched() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/mot-data/TUD-Campus");
    if !data.join("test.txt").is_file() {
        let why = format!("MOT15 TUD-Campus data absent ({}); run scripts/fetch-mot-data.sh", data.display());
        vsn_tests::skip("replay on the real TUD-Campus tracks", &why);
        return;
    }
    for file in ["gt.txt", "test.txt"] {
        let path = data.join(file);
        let summaries =
            replay_json(&["--tracks", path.to_str().unwrap(), "--frame-size", "640x480", "--episodes", "10"]);
        assert_eq!(summaries.len(), 4);
        for summary in &summaries {
            let appeared = summary["appeared"].as_u64().unwrap();
            assert!(appeared >= 10 * 5, "{file}: TUD-Campus holds several pedestrians: {summary}");
            let pct = summary["mean_capture_pct"].as_f64().unwrap();
            assert!(pct > 0.0 && pct < 100.0, "{file}: a task neither empty nor trivial: {summary}");
        }
    }
}

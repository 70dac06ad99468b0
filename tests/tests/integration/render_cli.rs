//! `learner render` through the built binary: the GIF's frame count and size, and the PNG frames.

use vsn_tests::{LearnerProcess, gif_summary, run, stderr, stdout};

fn gif_frames(path: &std::path::Path) -> (usize, u16, u16) {
    let (frames, width, height, _) = gif_summary(path);
    (frames, width, height)
}

#[test]
fn render_writes_one_frame_a_step_as_gif_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let gif_path = dir.path().join("episode.gif");
    let frames_dir = dir.path().join("frames");
    let output = run(
        "learner",
        &[
            "render",
            "--policy",
            "greedy",
            "--seed",
            "3",
            "--max-steps",
            "12",
            "--size",
            "200",
            "--out",
            gif_path.to_str().unwrap(),
            "--frames",
            frames_dir.to_str().unwrap(),
        ],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    assert!(stdout(&output).starts_with("13 frames"), "{}", stdout(&output));
    // The first frame is the scene before any step, then one a step.
    assert_eq!(gif_frames(&gif_path), (13, 200, 216));
    let mut pngs: Vec<_> = std::fs::read_dir(&frames_dir).unwrap().map(|e| e.unwrap().path()).collect();
    pngs.sort();
    assert_eq!(pngs.len(), 13);
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&pngs[12]).unwrap()));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!((info.width, info.height), (200, 216));

    // A learned policy from a checkpoint, the whole episode.
    let run_dir = dir.path().join("run");
    let mut learner = LearnerProcess::start(&run_dir, &[]);
    assert!(learner.terminate());
    let whole = dir.path().join("whole.gif");
    let output = run(
        "learner",
        &["render", "--checkpoint", run_dir.to_str().unwrap(), "--seed", "2", "--out", whole.to_str().unwrap()],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let (frames, width, height) = gif_frames(&whole);
    assert!(frames > 100, "episodes last 100 to 200 steps: {frames}");
    assert_eq!((width, height), (400, 416));

    let refused = run("learner", &["render", "--policy", "greedy"]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("--out"), "{}", stderr(&refused));
}

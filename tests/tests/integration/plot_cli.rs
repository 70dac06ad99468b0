//! `learner plot` through the built binary: two run dirs overlaid with their baselines, and bad input named.

use vsn_tests::{run, stderr, stdout};

fn write_run(dir: &std::path::Path, rate: f64, with_evals: bool) {
    std::fs::create_dir_all(dir).unwrap();
    let mut lines = String::new();
    for i in 1..=60u64 {
        let appeared = 100 * i;
        let captured = (appeared as f64 * (0.4 + rate * i as f64).min(0.9)) as u64;
        // An evaluation while training every 15th record, as `--eval-every` leaves them.
        let evals = if with_evals && i % 15 == 0 {
            format!(
                ",\"evals\":[{{\"version\":{i},\"episodes\":20,\"capture_pct\":{},\"ci95_pct\":3.0,\"seconds\":90.0}}]",
                30 + i
            )
        } else {
            String::new()
        };
        lines.push_str(&format!(
            "{{\"elapsed_s\":{},\"agent_steps\":{},\"captured\":{captured},\"appeared\":{appeared}{evals}}}\n",
            2 * i,
            1600 * i
        ));
    }
    std::fs::write(dir.join("metrics.jsonl"), lines).unwrap();
    std::fs::write(
        dir.join("eval.json"),
        r#"[{"policy":"rl-deterministic","mean_capture_pct":80.0},{"policy":"random","mean_capture_pct":44.7},
            {"policy":"lawn-mower","mean_capture_pct":61.1},{"policy":"greedy","mean_capture_pct":89.9}]"#,
    )
    .unwrap();
}

#[test]
fn plot_draws_runs_and_baselines_into_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("fast"), dir.path().join("slow"));
    write_run(&a, 0.01, true);
    write_run(&b, 0.003, false);
    let png_path = dir.path().join("curves.png");
    let output =
        run("learner", &["plot", a.to_str().unwrap(), b.to_str().unwrap(), "--out", png_path.to_str().unwrap()]);
    assert!(output.status.success(), "{}", stderr(&output));
    assert!(stdout(&output).contains("2 runs, 3 baselines, 4 evaluations while training"), "{}", stdout(&output));
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png_path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buffer = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buffer).unwrap();
    assert_eq!((info.width, info.height), (880, 370));
    let pixels: std::collections::BTreeSet<[u8; 3]> = buffer.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(pixels.contains(&[40, 90, 220]) && pixels.contains(&[0, 170, 60]), "both runs are drawn in their colours");
    // The same runs without their evaluations draw another picture: the evaluations are on it.
    let with_evals = std::fs::read(&png_path).unwrap();
    write_run(&a, 0.01, false);
    let output =
        run("learner", &["plot", a.to_str().unwrap(), b.to_str().unwrap(), "--out", png_path.to_str().unwrap()]);
    assert!(stdout(&output).contains("3 baselines, 0 evaluations"), "{}", stdout(&output));
    assert_ne!(std::fs::read(&png_path).unwrap(), with_evals, "the evaluations are drawn");

    std::fs::write(b.join("metrics.jsonl"), "{\"elapsed_s\":1}\nnot json\n").unwrap();
    let refused = run("learner", &["plot", b.to_str().unwrap(), "--out", png_path.to_str().unwrap()]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("line 1: no number \"captured\""), "{}", stderr(&refused));
    let missing = run("learner", &["plot", "/nonexistent/run", "--out", png_path.to_str().unwrap()]);
    assert!(!missing.status.success());
    assert!(stderr(&missing).contains("cannot read /nonexistent/run/metrics.jsonl"), "{}", stderr(&missing));
}

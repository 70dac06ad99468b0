//! The shared-secret token, per-actor push limits, the gRPC health service, the Prometheus endpoints and JSON
//! logs, through the built binaries.

use std::process::{Command, Stdio};
use std::time::Duration;

use tonic::Code;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::{Codec, RegisterRequest, StatusRequest, SubscribeRequest};
use vsn_tests::{
    LearnerProcess, binary, gradient_push, metric, run, runtime, scrape, small_run_config, start_actor, stderr, stdout,
    wait_with_timeout,
};

const MINUTE: Duration = Duration::from_secs(60);

#[test]
fn with_a_token_every_learner_rpc_requires_it_and_health_stays_open() {
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "s3cret-token\n").unwrap();
    let wrong_file = dir.path().join("wrong");
    std::fs::write(&wrong_file, "not-the-token").unwrap();
    let config = small_run_config(dir.path());
    let token = token_file.to_str().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--token-file", token, "--config", &config]);

    runtime().block_on(async {
        let mut client = learner.client().await;
        let register = RegisterRequest { actor_id: "x".into(), ..Default::default() };
        let refused = client.register(register).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unauthenticated, "{refused:?}");
        assert!(refused.message().contains("missing authorization token"), "{refused:?}");
        let gradient = codec::encode(&vec![0.01; PARAMETER_COUNT], Codec::F32Le);
        let refused = client.push_gradients(gradient_push("x", 0, gradient)).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unauthenticated);
        let request = SubscribeRequest { actor_id: "x".into(), codec: Codec::F32Le as i32, presence_only: false };
        assert_eq!(client.subscribe_weights(request).await.unwrap_err().code(), Code::Unauthenticated);
        assert_eq!(client.status(StatusRequest {}).await.unwrap_err().code(), Code::Unauthenticated);
    });

    // Health needs no token: probes must work without the secret.
    let health = run("learner", &["health", "--address", &learner.uri()]);
    assert!(health.status.success(), "{}", stderr(&health));
    assert_eq!(stdout(&health).trim(), "SERVING");

    // An actor with the wrong token exits with the reason; one with the right token trains.
    let mut wrong = start_actor(&learner.uri(), &["--token-file", wrong_file.to_str().unwrap()]);
    let status = wait_with_timeout(&mut wrong, MINUTE).expect("refused actor exits");
    assert!(!status.success());
    let mut text = String::new();
    std::io::Read::read_to_string(wrong.stderr.as_mut().unwrap(), &mut text).unwrap();
    assert!(text.contains("wrong authorization token"), "{text}");
    let mut right = start_actor(&learner.uri(), &["--token-file", token, "--max-pushes", "3"]);
    let status = wait_with_timeout(&mut right, MINUTE).expect("actor finishes");
    assert!(status.success(), "{}", learner.log_text());

    // An empty token file is refused at start.
    let empty = dir.path().join("empty");
    std::fs::write(&empty, "  \n").unwrap();
    let output = run(
        "learner",
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--run-dir",
            dir.path().to_str().unwrap(),
            "--token-file",
            empty.to_str().unwrap(),
        ],
    );
    assert!(!output.status.success());
    assert!(stderr(&output).contains("is empty"), "{}", stderr(&output));
}

#[test]
fn pushes_above_the_per_actor_rate_are_refused_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    // 0.5 pushes/s: a burst of one, then one more every 2 s. The three pushes of the burst are far closer together
    // than 2 s, however slow the machine; the unit tests of the rate limiter cover larger bursts with a clock of
    // their own.
    let learner = LearnerProcess::start(dir.path(), &["--max-push-rate", "0.5", "--metrics", "127.0.0.1:0"]);
    runtime().block_on(async {
        let mut client = learner.client().await;
        let gradient = codec::encode(&vec![0.001; PARAMETER_COUNT], Codec::F32Le);
        let mut codes = Vec::new();
        for _ in 0..3 {
            let result = client.push_gradients(gradient_push("greedy", 0, gradient.clone())).await;
            codes.push(result.map_or_else(|status| status.code(), |_| Code::Ok));
        }
        // One, then refusals; another actor id has its own budget.
        assert_eq!(codes, vec![Code::Ok, Code::ResourceExhausted, Code::ResourceExhausted]);
        assert!(client.push_gradients(gradient_push("polite", 0, gradient.clone())).await.is_ok());
        tokio::time::sleep(Duration::from_millis(2100)).await;
        assert!(client.push_gradients(gradient_push("greedy", 0, gradient)).await.is_ok(), "the bucket refills");
    });
    let text = learner.scrape();
    assert_eq!(metric(&text, "vsn_learner_rejected_total{reason=\"rate\"}"), Some(2.0), "{text}");
    assert_eq!(metric(&text, "vsn_learner_updates_applied_total"), Some(3.0), "{text}");
}

#[test]
fn learner_and_actor_export_prometheus_metrics_with_real_histogram_buckets() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--config", &config, "--metrics", "127.0.0.1:0"]);
    let mut actor = Command::new(binary("actor"))
        .args(["--learner", &learner.uri(), "--metrics", "127.0.0.1:0", "--max-pushes", "400"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(actor.stdout.take().unwrap()), &mut line).unwrap();
    let actor_metrics =
        line.trim().strip_prefix("metrics on ").expect("the actor prints its metrics address").to_owned();
    learner.wait_for("some updates", MINUTE, |s| s.updates_applied >= 5);

    let text = learner.scrape();
    for series in [
        "vsn_learner_updates_applied_total",
        "vsn_learner_weight_version",
        "vsn_learner_env_steps_total",
        "vsn_learner_episodes_total",
        "vsn_learner_capture_ratio",
        "vsn_learner_actors_connected",
        "vsn_learner_actors_pushing",
        "vsn_learner_batch_target",
        "vsn_learner_staleness_bucket{le=\"1\"}",
        "vsn_learner_grad_norm_bucket{le=\"40\"}",
        "vsn_learner_staleness_count",
        "vsn_learner_batch_size_bucket{le=\"1\"}",
        "vsn_learner_pushes_received_total",
        "vsn_learner_gradients_used_total",
        "vsn_learner_env_steps_computed_total",
        "vsn_learner_serving",
    ] {
        assert!(metric(&text, series).is_some(), "no {series} in:\n{text}");
    }
    assert!(!text.contains("quantile="), "histograms are buckets, not summaries:\n{text}");
    let text = scrape(&actor_metrics);
    for series in [
        "vsn_actor_pushes_total{outcome=\"applied\"}",
        "vsn_actor_env_steps_total",
        "vsn_actor_connections_total",
        "vsn_actor_rollout_seconds_bucket{le=\"+Inf\"}",
    ] {
        assert!(metric(&text, series).is_some(), "no {series} in:\n{text}");
    }
    let _ = actor.kill();
    let _ = actor.wait();
}

#[test]
fn every_exported_gauge_is_the_value_the_apply_thread_computed() {
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    let run_dir = dir.path().join("run");
    let learner = LearnerProcess::start(&run_dir, &["--config", &config, "--metrics", "127.0.0.1:0"]);
    let mut actor = Command::new(binary("actor"))
        .args(["--learner", &learner.uri(), "--max-pushes", "60"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let exited = wait_with_timeout(&mut actor, 5 * MINUTE).expect("the actor ends after its 60 pushes");
    assert!(exited.success());
    // Nothing pushes any longer: the last update's values stand, and a metrics.jsonl line written after it holds
    // what the apply thread computed for it.
    let status = learner.status();
    assert!(status.updates_applied > 0);
    let line = loop {
        let text = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap_or_default();
        let last = text.lines().last().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap());
        if let Some(last) = last.filter(|l| l["updates"].as_u64() == Some(status.updates_applied)) {
            break last;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let text = learner.scrape();
    let gauge = |name: &str| metric(&text, name).unwrap_or_else(|| panic!("no {name} in:\n{text}"));
    let number = |key: &str| line[key].as_f64().unwrap_or_else(|| panic!("no {key} in {line}"));
    let close = |name: &str, got: f64, want: f64| {
        assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{name}: exported {got}, computed {want}");
    };
    close("vsn_learner_policy_entropy", gauge("vsn_learner_policy_entropy"), number("entropy"));
    assert!(number("entropy") > 0.1, "a policy that still explores: {line}");
    close("vsn_learner_live_g_fraction", gauge("vsn_learner_live_g_fraction"), number("live_g_fraction"));
    assert!(number("live_g_fraction") > 0.0, "{line}");
    close("vsn_learner_weight_version", gauge("vsn_learner_weight_version"), number("version"));
    close("vsn_learner_capture_ratio", gauge("vsn_learner_capture_ratio"), number("captured") / number("appeared"));
    if let Some(noise) = line["noise_scale"].as_f64() {
        close("vsn_learner_gradient_noise_scale", gauge("vsn_learner_gradient_noise_scale"), noise);
        let batch = number("batch_size");
        let efficiency = (1.0 + noise) / (batch + noise);
        close("vsn_learner_batch_efficiency", gauge("vsn_learner_batch_efficiency"), efficiency);
    }
    close("vsn_learner_actors_pushing", gauge("vsn_learner_actors_pushing"), number("actors_pushing"));
    close("vsn_learner_batch_target", gauge("vsn_learner_batch_target"), f64::from(status.batch_target));
    close("vsn_learner_actors_connected", gauge("vsn_learner_actors_connected"), 0.0);
    close("vsn_learner_serving", gauge("vsn_learner_serving"), 1.0);
    close("vsn_learner_pushes_waiting", gauge("vsn_learner_pushes_waiting"), 0.0);
}

#[test]
fn logs_can_be_json_lines() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(dir.path(), &["--log-format", "json"]);
    // The log line may land a moment after the address is printed.
    let start = std::time::Instant::now();
    while !learner.log_text().contains("learner serving") && start.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = learner.log_text();
    let lines: Vec<serde_json::Value> =
        log.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect();
    assert!(lines.iter().any(|l| l["message"] == "learner serving" && l["level"] == "INFO"), "{log}");
}

#[test]
fn learner_token_makes_a_token_once_or_takes_the_given_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("token");
    let make = |env: Option<&str>| {
        let mut command = Command::new(binary("learner"));
        command.args(["token", "--out", path.to_str().unwrap(), "--from-env", "VSN_TEST_TOKEN"]);
        command.env_remove("VSN_TEST_TOKEN");
        if let Some(value) = env {
            command.env("VSN_TEST_TOKEN", value);
        }
        let output = command.output().unwrap();
        assert!(output.status.success(), "{}", stderr(&output));
        std::fs::read_to_string(&path).unwrap()
    };
    let made = make(None);
    assert_eq!(made.len(), 64, "{made}");
    assert_eq!(make(Some("")), made, "an empty variable keeps the token");
    assert_eq!(make(Some(" my-own-secret\n")), "my-own-secret", "a given token replaces it");
    assert_eq!(make(None), "my-own-secret", "and is kept after");
    let output = Command::new(binary("learner"))
        .args(["token", "--out", path.to_str().unwrap(), "--from-env", "VSN_TEST_TOKEN"])
        .env("VSN_TEST_TOKEN", "two words")
        .output()
        .unwrap();
    assert!(!output.status.success() && stderr(&output).contains("printable ASCII"), "{}", stderr(&output));
}

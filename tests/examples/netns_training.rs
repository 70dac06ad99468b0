//! Real training across hosts with their own addresses: `learner serve` in one network namespace, one `actor`
//! in each of two others (`vsn_tests::netns`, so it needs root and iproute2), on the default scenario and
//! training settings, with the links direct or through a proxy on each actor's host that delays every byte by
//! DELAY ms each way, and host 1's link limited to RATE Mbit/s each way (`tc tbf`; 0: no limit). Reports env
//! steps/s and updates/s over a window after a warm-up, the mean staleness of applied gradients and the stale
//! drops, for each delay and each `--pushes-in-flight`, rounds alternating.
//!
//! `cargo build --release && cargo run --release -p vsn-tests --example netns_training -- [SECONDS] [ROUNDS]
//! [DELAYS_MS,…] [IN_FLIGHT,…] [RATE_MBIT]`

use std::time::{Duration, Instant};

use vsn_tests::netns::{NetnsCluster, unavailable};
use vsn_tests::{DelayProxy, LearnerProcess, metric, start_actor_in};

/// What one window measured.
struct Row {
    steps_per_s: f64,
    updates_per_s: f64,
    mean_staleness: f64,
    stale_dropped: u64,
}

fn measure(seconds: f64, delay_ms: u64, in_flight: u32, rate_mbit: u32) -> Row {
    let cluster = NetnsCluster::create(2);
    if rate_mbit > 0 {
        cluster.limit_rate(1, rate_mbit);
    }
    let dir = tempfile::tempdir().unwrap();
    let learner =
        LearnerProcess::start_in(&cluster.hub, &dir.path().join("run"), &["--fresh", "--metrics", "127.0.0.1:0"]);
    let port = learner.port();
    let mut proxies = Vec::new();
    let mut actors = Vec::new();
    for (index, host) in cluster.hosts.iter().enumerate() {
        let target = format!("{}:{port}", host.hub_address);
        let uri = if delay_ms == 0 {
            format!("http://{target}")
        } else {
            let proxy = DelayProxy::start_in(&host.netns, &target, Duration::from_millis(delay_ms));
            let uri = proxy.uri();
            proxies.push(proxy);
            uri
        };
        let log = dir.path().join(format!("actor-{index}.log"));
        let seed = index.to_string();
        let in_flight = in_flight.to_string();
        let args = ["--seed", seed.as_str(), "--pushes-in-flight", in_flight.as_str()];
        actors.push(start_actor_in(&host.netns, &uri, &log, &args));
    }
    learner.wait_for("both actors training", Duration::from_secs(120), |s| {
        s.actors_connected == 2 && s.updates_applied >= 20
    });
    std::thread::sleep(Duration::from_secs(5));
    let staleness = |text: &str| {
        (
            metric(text, "vsn_learner_staleness_sum").unwrap_or(0.0),
            metric(text, "vsn_learner_staleness_count").unwrap_or(0.0),
        )
    };
    let (before, before_text, start) = (learner.status(), learner.scrape(), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let (after, after_text) = (learner.status(), learner.scrape());
    let elapsed = start.elapsed().as_secs_f64();
    let ((sum0, n0), (sum1, n1)) = (staleness(&before_text), staleness(&after_text));
    for actor in &mut actors {
        let _ = actor.kill();
        let _ = actor.wait();
    }
    Row {
        steps_per_s: (after.agent_steps - before.agent_steps) as f64 / elapsed,
        updates_per_s: (after.updates_applied - before.updates_applied) as f64 / elapsed,
        mean_staleness: (sum1 - sum0) / (n1 - n0).max(1.0),
        stale_dropped: after.stale_dropped - before.stale_dropped,
    }
}

fn list<T: std::str::FromStr + Clone>(arg: Option<String>, default: &[T]) -> Vec<T> {
    arg.map_or_else(
        || default.to_vec(),
        |list| list.split(',').map(|n| n.parse().ok().expect("a comma-separated list of numbers")).collect(),
    )
}

fn main() {
    if let Some(why) = unavailable() {
        eprintln!("cannot make the namespace hosts: {why}");
        std::process::exit(2);
    }
    let mut args = std::env::args().skip(1);
    let seconds: f64 = args.next().map_or(60.0, |s| s.parse().expect("SECONDS is a number"));
    let rounds: usize = args.next().map_or(1, |s| s.parse().expect("ROUNDS is a number"));
    let delays: Vec<u64> = list(args.next(), &[0, 50]);
    let in_flight: Vec<u32> = list(args.next(), &[0, 1]);
    let rate_mbit: u32 = args.next().map_or(0, |s| s.parse().expect("RATE_MBIT is a number"));
    let rate = if rate_mbit > 0 { format!("{rate_mbit} Mbit/s") } else { "none".into() };
    println!(
        "| round | one-way delay | host 1's rate limit | pushes in flight | env steps/s | updates/s | mean staleness | stale drops |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for round in 1..=rounds {
        for &delay in &delays {
            for &depth in &in_flight {
                let row = measure(seconds, delay, depth, rate_mbit);
                println!(
                    "| {round} | {delay} ms | {rate} | {depth} | {:.0} | {:.1} | {:.2} | {} |",
                    row.steps_per_s, row.updates_per_s, row.mean_staleness, row.stale_dropped
                );
            }
        }
    }
}

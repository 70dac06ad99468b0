//! Real training across hosts with their own addresses: `learner serve` in one network namespace, one `actor`
//! in each of HOSTS others (2 by default; `vsn_tests::netns`, so it needs root and iproute2), on the default
//! scenario and training settings, with the links direct or through a proxy on each actor's host that delays
//! every byte by DELAY ms each way, and host 1's link limited to RATE Mbit/s each way (`tc tbf`; 0: no limit).
//! Reports env steps/s, gradients used a second and updates/s over a window after a warm-up, the mean staleness
//! of used gradients, the mean pushes an update and the gradients wasted, for each delay and each
//! `--pushes-in-flight`, rounds alternating. With EVAL_EPISODES above 0 the learner is stopped after the window
//! and its final checkpoint evaluated (`rl-deterministic` on held-out seeds 1…EVAL_EPISODES): what it learned.
//!
//! ACTORS actors run on each host (1 by default); with RELAYS 1 each host also runs `learner relay`, which its
//! actors push to and which crosses the host's (delayed) link to the learner, against 0, the actors crossing it
//! themselves, in alternating rows.
//!
//! `cargo build --release && cargo run --release -p vsn-tests --example netns_training -- [SECONDS] [ROUNDS]
//! [DELAYS_MS,…] [IN_FLIGHT,…] [RATE_MBIT] [HOSTS] [EVAL_EPISODES] [ACTORS] [RELAYS,…]`

use std::time::{Duration, Instant};

use vsn_tests::netns::{NetnsCluster, unavailable};
use vsn_tests::{DelayProxy, LearnerProcess, RelayProcess, metric, run, start_actor_in, stdout};

/// What one window measured.
struct Row {
    steps_per_s: f64,
    used_per_s: f64,
    updates_per_s: f64,
    mean_staleness: f64,
    pushes_per_update: f64,
    wasted: u64,
    /// rl-deterministic on the held-out seeds after the window, when asked for.
    capture_pct: Option<f64>,
}

/// The settings of one window.
struct Setup {
    seconds: f64,
    delay_ms: u64,
    in_flight: u32,
    rate_mbit: u32,
    hosts: usize,
    eval_episodes: u64,
    /// Actors on each host.
    actors: usize,
    /// Whether each host runs a relay for its actors.
    relay: bool,
}

fn measure(setup: &Setup) -> Row {
    let Setup { seconds, delay_ms, in_flight, rate_mbit, hosts, eval_episodes, actors: per_host, relay } = *setup;
    let cluster = NetnsCluster::create(hosts);
    if rate_mbit > 0 {
        cluster.limit_rate(1, rate_mbit);
    }
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut learner = LearnerProcess::start_in(&cluster.hub, &run_dir, &["--fresh", "--metrics", "127.0.0.1:0"]);
    let port = learner.port();
    let mut proxies = Vec::new();
    let mut relays = Vec::new();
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
        // With a relay, the host's actors push to it and it alone crosses the link.
        let uri = if relay {
            let relay = RelayProcess::start_in(&host.netns, &dir.path().join(format!("relay-{index}")), &uri, &[]);
            let uri = relay.uri();
            relays.push(relay);
            uri
        } else {
            uri
        };
        for a in 0..per_host {
            let log = dir.path().join(format!("actor-{index}-{a}.log"));
            let seed = (index * per_host + a).to_string();
            let in_flight = in_flight.to_string();
            let args = ["--seed", seed.as_str(), "--pushes-in-flight", in_flight.as_str()];
            actors.push(start_actor_in(&host.netns, &uri, &log, &args));
        }
    }
    learner.wait_for("every actor training", Duration::from_secs(120), |s| {
        s.actors_connected as usize == hosts * per_host && s.pushes_applied >= 20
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
    drop(relays);
    let capture_pct = (eval_episodes > 0).then(|| {
        assert!(learner.terminate(), "the learner stops cleanly: {}", learner.log_text());
        let episodes = eval_episodes.to_string();
        let args = ["eval", "--checkpoint", run_dir.to_str().unwrap(), "--policy", "rl-deterministic"];
        let output = run("learner", &[&args[..], &["--episodes", episodes.as_str(), "--json"]].concat());
        assert!(output.status.success(), "learner eval failed");
        let rows: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
        rows[0]["mean_capture_pct"].as_f64().unwrap()
    });
    let updates = (after.updates_applied - before.updates_applied) as f64;
    let used = (after.pushes_applied - before.pushes_applied) as f64;
    Row {
        steps_per_s: (after.agent_steps - before.agent_steps) as f64 / elapsed,
        used_per_s: used / elapsed,
        updates_per_s: updates / elapsed,
        mean_staleness: (sum1 - sum0) / (n1 - n0).max(1.0),
        pushes_per_update: used / updates.max(1.0),
        wasted: after.gradients_dropped - before.gradients_dropped,
        capture_pct,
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
    let hosts: usize = args.next().map_or(2, |s| s.parse().expect("HOSTS is a number"));
    let eval_episodes: u64 = args.next().map_or(0, |s| s.parse().expect("EVAL_EPISODES is a number"));
    let actors: usize = args.next().map_or(1, |s| s.parse().expect("ACTORS is a number"));
    let relays: Vec<u32> = list(args.next(), &[0]);
    let rate = if rate_mbit > 0 { format!("{rate_mbit} Mbit/s") } else { "none".into() };
    println!(
        "| round | hosts | actors a host | relays | one-way delay | host 1's rate limit | pushes in flight | env steps/s | gradients used/s | updates/s | gradients an update | mean staleness | wasted | rl-deterministic |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for round in 1..=rounds {
        for &delay_ms in &delays {
            for &depth in &in_flight {
                for &relay in &relays {
                    let setup = Setup {
                        seconds,
                        delay_ms,
                        in_flight: depth,
                        rate_mbit,
                        hosts,
                        eval_episodes,
                        actors,
                        relay: relay > 0,
                    };
                    let row = measure(&setup);
                    let capture = row.capture_pct.map_or_else(|| "-".to_owned(), |pct| format!("{pct:.2}"));
                    let relays = if relay > 0 { "1 a host" } else { "none" };
                    println!(
                        "| {round} | {hosts} | {actors} | {relays} | {delay_ms} ms | {rate} | {depth} | {:.0} | {:.1} | {:.1} | {:.1} | {:.2} | {} | {capture} |",
                        row.steps_per_s,
                        row.used_per_s,
                        row.updates_per_s,
                        row.pushes_per_update,
                        row.mean_staleness,
                        row.wasted
                    );
                }
            }
        }
    }
}

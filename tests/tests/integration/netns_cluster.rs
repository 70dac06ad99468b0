//! Training across hosts with their own addresses: the learner in one network namespace, actors in others,
//! joined by veth pairs (`vsn_tests::netns`), with drills on the links between them.

use std::path::Path;
use std::process::Child;
use std::time::Duration;

use nix::sys::signal::Signal;
use vsn_tests::netns::{NetnsCluster, in_netns, unavailable};
use vsn_tests::{DelayProxy, LearnerProcess, metric, scrape, signal, small_run_config, start_actor_in, wait_until};

const MINUTE: Duration = Duration::from_secs(60);

/// The learner's staleness bound in these drills.
const MAX_STALENESS: u64 = 1000;

/// Every actor's metrics endpoint, inside its own host (each host is a fresh namespace: the port is free).
const ACTOR_METRICS: &str = "127.0.0.1:9100";

/// The cluster, or `None` after saying on the test's real stderr (not captured: CI output shows it) that the
/// machine cannot make one. As root with iproute2 (CI's machine kind) the cluster is made or the test fails.
fn cluster_or_skip(test: &str, hosts: usize) -> Option<NetnsCluster> {
    if let Some(why) = unavailable() {
        vsn_tests::skip(test, &why);
        return None;
    }
    Some(NetnsCluster::create(hosts))
}

fn field(line: &str, key: &str) -> u64 {
    let rest = &line[line.find(key).unwrap_or_else(|| panic!("{key} in {line}")) + key.len()..];
    rest.split(|c: char| !c.is_ascii_digit()).next().and_then(|n| n.parse().ok()).expect("a number")
}

/// Applied pushes of the actor on `netns`, from its metrics endpoint.
fn applied(netns: &str) -> f64 {
    let text = in_netns(netns, || scrape(ACTOR_METRICS));
    metric(&text, "vsn_actor_pushes_total{outcome=\"applied\"}").unwrap_or(0.0)
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// The actor processes and their logs; killed when dropped, so that a failed test leaves none running.
struct Actors(Vec<(Child, std::path::PathBuf)>);

impl Actors {
    /// Stops every actor with SIGTERM and checks each exits successfully.
    fn stop_all(mut self) {
        for (actor, log) in &mut self.0 {
            signal(actor, Signal::SIGTERM);
            let status = vsn_tests::wait_with_timeout(actor, MINUTE).expect("actor stops");
            assert!(status.success(), "{}", read(log));
        }
    }
}

impl Drop for Actors {
    fn drop(&mut self) {
        for (actor, _) in &mut self.0 {
            let _ = actor.kill();
            let _ = actor.wait();
        }
    }
}

#[test]
fn namespace_hosts_train_through_a_partition_a_100_mbit_link_and_a_50_ms_delay() {
    let Some(cluster) = cluster_or_skip("namespace cluster drills", 3) else { return };
    let dir = tempfile::tempdir().unwrap();
    let config = small_run_config(dir.path());
    // The two near hosts make hundreds of versions a second on this tiny scenario, tens of them while the
    // delayed host's push travels: the staleness bound leaves its gradients in, and the partition's out.
    let args = ["--config", config.as_str(), "--max-staleness", &MAX_STALENESS.to_string(), "--max-push-rate", "0"];
    let learner = LearnerProcess::start_in(&cluster.hub, &dir.path().join("run"), &args);
    let port = learner.port();
    // Host 1 will be partitioned, host 2's link limited to 100 Mbit/s, host 3 reaches the learner through a
    // proxy on its own host that delays every byte by 50 ms each way.
    let proxy = DelayProxy::start_in(
        &cluster.host(3).netns,
        &format!("{}:{port}", cluster.host(3).hub_address),
        Duration::from_millis(50),
    );
    let mut actors = Actors(Vec::new());
    for i in 1..=3 {
        let host = cluster.host(i);
        let uri = if i == 3 { proxy.uri() } else { format!("http://{}:{port}", host.hub_address) };
        let log = dir.path().join(format!("actor-{i}.log"));
        let id = format!("host{i}");
        let seed = i.to_string();
        let child =
            start_actor_in(&host.netns, &uri, &log, &["--id", &id, "--seed", &seed, "--metrics", ACTOR_METRICS]);
        actors.0.push((child, log));
    }
    learner.wait_for("three hosts training", MINUTE, |s| s.actors_connected == 3 && s.updates_applied >= 10);
    wait_until("the delayed host's pushes applied", MINUTE, || applied(&cluster.host(3).netns) >= 3.0);

    // Partition host 1. It notices when its push or its connection's keep-alive fails; the others train on.
    // Whatever it sent before, it computed from weights it had received before the link went down: of at most
    // the version read just after.
    cluster.set_link(1, false);
    let at_cut = learner.status();
    let host1_log = &actors.0[0].1.clone();
    wait_until("the partitioned host to notice", 2 * MINUTE, || read(host1_log).contains("push failed"));
    learner.wait_for("training during the partition past the staleness bound", 2 * MINUTE, |s| {
        s.version > at_cut.version + MAX_STALENESS + 10
    });
    let lines_at_restore = learner.log_text().lines().count();
    cluster.set_link(1, true);
    // Its gradient from before the cut is sent again after reconnecting and is not applied now: dropped as stale
    // (the others moved the weights on by more than the staleness bound meanwhile) when the learner never got
    // it whole, answered with its first outcome when the learner had it and only the reply was lost.
    learner.wait_for_log(
        "the partitioned host's gradient dropped as stale or answered as a duplicate",
        2 * MINUTE,
        |log| {
            log.lines().skip(lines_at_restore).filter(|l| l.contains("actor=host1")).any(|l| {
                (l.contains("stale gradient dropped") && field(l, "base=") <= at_cut.version)
                    || l.contains("duplicate push answered")
            })
        },
    );
    wait_until("the partitioned host to register again", MINUTE, || {
        read(host1_log).matches("registered with the learner").count() >= 2
    });
    let back = applied(&cluster.host(1).netns);
    wait_until("the partitioned host's pushes applied again", MINUTE, || applied(&cluster.host(1).netns) > back);

    // 100 Mbit/s each way on host 2's link: a push and its reply (4 bytes a parameter each, 0.7 MB) take about 56 ms on the wire;
    // training goes on from every host.
    cluster.limit_rate(2, 100);
    let before = [1, 2, 3].map(|i| applied(&cluster.host(i).netns));
    for i in 1..=3 {
        wait_until(&format!("host {i}'s pushes applied with host 2 at 100 Mbit/s"), MINUTE, || {
            applied(&cluster.host(i).netns) >= before[i - 1] + 5.0
        });
    }
    let status = learner.status();
    assert_eq!(status.actors_connected, 3, "{status:?}");
    actors.stop_all();
}

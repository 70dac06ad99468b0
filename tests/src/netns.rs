//! A small cluster of hosts on this machine: network namespaces joined by veth pairs, each host with its own
//! address, for tests and benchmarks of what crosses a network.
//!
//! One hub namespace (the learner's host) and N other hosts; host `i` (from 1) is joined to the hub by its own
//! veth pair, the hub's end `10.231.i.1/24`, the host's end `10.231.i.2/24`. The range `10.231.0.0/16` is used
//! only inside these namespaces: no address of the machine's own namespace is touched, and no route leaves them.
//! Every namespace (and with it every link) is deleted when the cluster is dropped, also when a test fails, and
//! namespaces left behind by a killed test process are swept when the next cluster is made.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};

/// Names of namespaces these tests make start with this.
const PREFIX: &str = "vsnt-";

/// One host besides the hub.
#[derive(Debug, Clone)]
pub struct NetnsHost {
    /// The namespace's name, for `ip netns exec`.
    pub netns: String,
    /// This host's own address.
    pub address: String,
    /// The hub's address on the link to this host: where this host reaches the learner.
    pub hub_address: String,
    /// The veth end inside the hub.
    pub hub_link: String,
    /// The veth end inside this host.
    pub link: String,
}

/// A hub namespace and hosts joined to it, deleted on drop.
#[derive(Debug)]
pub struct NetnsCluster {
    /// The hub's namespace (the learner runs there and listens on every address it has).
    pub hub: String,
    /// The other hosts, host `i + 1` at index `i`.
    pub hosts: Vec<NetnsHost>,
}

/// Why this machine cannot make the cluster, if it cannot: namespaces need root and iproute2's `ip`.
pub fn unavailable() -> Option<String> {
    // The effective uid is the second field of `Uid:` in /proc/self/status.
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let euid = status.lines().find_map(|l| l.strip_prefix("Uid:")).and_then(|l| l.split_whitespace().nth(1));
    if euid != Some("0") {
        return Some("network namespaces need root".into());
    }
    match Command::new("ip").arg("-V").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(status) if status.success() => None,
        _ => Some("iproute2's `ip` is not installed".into()),
    }
}

/// Runs `ip ARGS`, panicking with its stderr when it fails.
fn ip(args: &[&str]) {
    run_checked("ip", args);
}

fn run_checked(program: &str, args: &[&str]) {
    let output = Command::new(program).args(args).output().unwrap_or_else(|e| panic!("{program} does not start: {e}"));
    assert!(
        output.status.success(),
        "`{program} {}` failed: {}",
        args.join(" "),
        String::from_utf8_lossy(&output.stderr).trim()
    );
}

/// Deletes namespaces of this prefix whose creating process is gone.
fn sweep_stale() {
    let Ok(output) = Command::new("ip").args(["netns", "list"]).output() else { return };
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or_default();
        let Some(rest) = name.strip_prefix(PREFIX) else { continue };
        let pid = rest.split('-').next().unwrap_or_default();
        if !pid.is_empty() && !Path::new("/proc").join(pid).exists() {
            let _ = Command::new("ip").args(["netns", "del", name]).status();
        }
    }
}

impl NetnsCluster {
    /// Makes the hub and `hosts` hosts joined to it, loopback up in each.
    ///
    /// # Panics
    /// If a namespace or link cannot be made ([`unavailable`] says why beforehand).
    pub fn create(hosts: usize) -> Self {
        static CLUSTERS: AtomicU32 = AtomicU32::new(0);
        assert!((1..=250).contains(&hosts), "1 to 250 hosts");
        sweep_stale();
        let pid = std::process::id();
        let n = CLUSTERS.fetch_add(1, Ordering::Relaxed);
        // Link names have at most 15 bytes: a short id of this cluster, unique on the machine while it lives.
        let id = format!("{}{n}", pid % 100_000);
        let hub = format!("{PREFIX}{pid}-{n}-hub");
        let mut cluster = Self { hub: hub.clone(), hosts: Vec::new() };
        ip(&["netns", "add", &hub]);
        ip(&["-n", &hub, "link", "set", "lo", "up"]);
        for i in 1..=hosts {
            let netns = format!("{PREFIX}{pid}-{n}-h{i}");
            ip(&["netns", "add", &netns]);
            // Pushed before the links exist, so that a failure below still deletes this namespace.
            let host = NetnsHost {
                netns: netns.clone(),
                address: format!("10.231.{i}.2"),
                hub_address: format!("10.231.{i}.1"),
                hub_link: format!("vh{id}x{i}"),
                link: format!("va{id}x{i}"),
            };
            cluster.hosts.push(host.clone());
            ip(&["-n", &netns, "link", "set", "lo", "up"]);
            ip(&[
                "link",
                "add",
                &host.hub_link,
                "netns",
                &hub,
                "type",
                "veth",
                "peer",
                "name",
                &host.link,
                "netns",
                &netns,
            ]);
            ip(&["-n", &hub, "addr", "add", &format!("{}/24", host.hub_address), "dev", &host.hub_link]);
            ip(&["-n", &netns, "addr", "add", &format!("{}/24", host.address), "dev", &host.link]);
            ip(&["-n", &hub, "link", "set", &host.hub_link, "up"]);
            ip(&["-n", &netns, "link", "set", &host.link, "up"]);
        }
        cluster
    }

    /// Host `i` (from 1).
    pub fn host(&self, i: usize) -> &NetnsHost {
        &self.hosts[i - 1]
    }

    /// Takes the link between the hub and host `i` down (the host is partitioned off) or brings it back up.
    pub fn set_link(&self, i: usize, up: bool) {
        let host = self.host(i);
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.hub, "link", "set", &host.hub_link, state]);
    }

    /// Limits the link between the hub and host `i` to `mbit` Mbit/s in each direction (`tc` with `tbf` on both
    /// veth ends).
    pub fn limit_rate(&self, i: usize, mbit: u32) {
        let host = self.host(i);
        let rate = format!("{mbit}mbit");
        for (netns, link) in [(&self.hub, &host.hub_link), (&host.netns, &host.link)] {
            run_checked(
                "ip",
                &[
                    "netns", "exec", netns, "tc", "qdisc", "replace", "dev", link, "root", "tbf", "rate", &rate,
                    "burst", "256kb", "latency", "200ms",
                ],
            );
        }
    }

    /// A command that runs `program` inside namespace `netns` (`ip netns exec`, which execs it: the child's pid
    /// is the program's own, so signals reach it).
    pub fn command_in(netns: &str, program: &Path) -> Command {
        let mut command = Command::new("ip");
        command.args(["netns", "exec", netns]).arg(program);
        command
    }
}

impl Drop for NetnsCluster {
    fn drop(&mut self) {
        for netns in self.hosts.iter().map(|h| &h.netns).chain([&self.hub]) {
            // Deleting a namespace deletes the veth ends inside it, and with them their peers.
            let _ = Command::new("ip").args(["netns", "del", netns]).status();
        }
    }
}

/// Runs `f` on a thread of its own that has entered namespace `netns`: sockets it opens (and threads it starts,
/// a tokio runtime's among them) are in that namespace.
///
/// # Panics
/// If the namespace cannot be entered, or `f` panics.
pub fn in_netns<T: Send + 'static>(netns: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let path = Path::new("/var/run/netns").join(netns);
    std::thread::spawn(move || {
        let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("cannot open {}: {e}", path.display()));
        nix::sched::setns(&file, nix::sched::CloneFlags::CLONE_NEWNET)
            .unwrap_or_else(|e| panic!("cannot enter {}: {e}", path.display()));
        f()
    })
    .join()
    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
}

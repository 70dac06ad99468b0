//! `learner relay` as a process on a loopback port, killed when dropped.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::*;

/// The relays' credential of the test processes: every [`LearnerProcess`] takes it (`--relay-token-file`) and
/// every [`RelayProcess`] presents it, unless the test names its own.
pub const RELAY_TOKEN: &str = "test-relay-credential";

/// A file holding [`RELAY_TOKEN`], written once per test process (in the temporary directory, which processes in
/// the tests' network namespaces see too).
pub fn relay_token_file() -> &'static Path {
    static FILE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    FILE.get_or_init(|| {
        let path = std::env::temp_dir().join(format!("vsn-test-relay-token-{}", std::process::id()));
        std::fs::write(&path, RELAY_TOKEN).expect("relay token file");
        path
    })
}

/// A `learner relay` process in front of a learner, killed when dropped.
pub struct RelayProcess {
    /// The child process.
    pub child: Child,
    /// `127.0.0.1:PORT`, where its actors connect.
    pub address: String,
    /// The Prometheus endpoint's address (relays in tests always export one).
    pub metrics_address: String,
    /// Where its stderr goes.
    pub log: PathBuf,
    /// The network namespace it runs in; the machine's own when `None`.
    pub netns: Option<String>,
}

impl RelayProcess {
    /// Starts `learner relay --learner LEARNER --listen 127.0.0.1:0 --metrics 127.0.0.1:0 EXTRA…` (with
    /// `--relay-token-file` of [`relay_token_file`] unless `EXTRA` names one), its log in `dir`, and waits until it
    /// registered with the learner and listens.
    pub fn start(dir: &Path, learner: &str, extra: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", dir, learner, extra)
    }

    /// The same on a fixed address (to start a relay again where its actors look for it).
    pub fn start_on(listen: &str, dir: &Path, learner: &str, extra: &[&str]) -> Self {
        Self::start_with(Command::new(binary("learner")), None, listen, dir, learner, extra)
    }

    /// The same inside namespace `netns`, on its `127.0.0.1`: the relay of that host, for the actors there.
    pub fn start_in(netns: &str, dir: &Path, learner: &str, extra: &[&str]) -> Self {
        let command = netns::NetnsCluster::command_in(netns, &binary("learner"));
        Self::start_with(command, Some(netns.to_owned()), "127.0.0.1:0", dir, learner, extra)
    }

    fn start_with(
        mut command: Command,
        netns: Option<String>,
        listen: &str,
        dir: &Path,
        learner: &str,
        extra: &[&str],
    ) -> Self {
        std::fs::create_dir_all(dir).expect("relay dir");
        let log = dir.join(format!("relay-{}.log", listen.replace([':', '.'], "-")));
        let log_file = std::fs::OpenOptions::new().create(true).append(true).open(&log).expect("log file");
        command.args(["relay", "--learner", learner, "--listen", listen, "--metrics", "127.0.0.1:0"]).args(extra);
        if !extra.contains(&"--relay-token-file") {
            command.arg("--relay-token-file").arg(relay_token_file());
        }
        let mut child = command.stdout(Stdio::piped()).stderr(log_file).spawn().expect("relay starts");
        let mut lines = BufReader::new(child.stdout.take().expect("piped stdout")).lines();
        let (mut metrics_address, mut address) = (None, None);
        while address.is_none() || metrics_address.is_none() {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some(found) = line.strip_prefix("metrics on ") {
                        metrics_address = Some(found.to_owned());
                    }
                    if let Some(found) = line.strip_prefix("listening on ") {
                        address = Some(found.to_owned());
                    }
                }
                _ => panic!("relay exited before listening: {}", std::fs::read_to_string(&log).unwrap_or_default()),
            }
        }
        let (address, metrics_address) = (address.unwrap(), metrics_address.unwrap());
        let relay = Self { child, address, metrics_address, log, netns };
        // It listens once it has registered with the learner; its health says so.
        relay.wait_for_log("its registration", std::time::Duration::from_secs(60), |text| {
            text.contains("relay registered with the learner")
        });
        relay
    }

    /// `http://127.0.0.1:PORT`.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }

    /// The Prometheus text of its metrics endpoint.
    pub fn scrape(&self) -> String {
        let address = self.metrics_address.clone();
        match &self.netns {
            Some(netns) => netns::in_netns(netns, move || scrape(&address)),
            None => scrape(&address),
        }
    }

    /// The relay's log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Polls the log until `done` holds for its text, at most `timeout`.
    ///
    /// # Panics
    /// On timeout, with the log.
    pub fn wait_for_log(&self, what: &str, timeout: std::time::Duration, done: impl Fn(&str) -> bool) -> String {
        let start = std::time::Instant::now();
        loop {
            let text = self.log_text();
            if done(&text) {
                return text;
            }
            assert!(start.elapsed() < timeout, "timed out waiting for {what} in the relay's log:\n{text}");
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

impl Drop for RelayProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

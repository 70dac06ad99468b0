//! The learner and actors as processes: a `learner serve` on port 0 with its log, actors started against it,
//! Prometheus scrapes, and the gRPC helpers tests use to read weights and push gradients.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::v1::learner_client::LearnerClient;

use crate::*;

/// The mark in a learner's arguments that [`LearnerProcess::start_shipped`] leaves for `start_with`: add no relay
/// credential (it is not passed on).
const NO_RELAY_TOKEN: &str = "\u{0}no relay token";

/// A `learner serve` process on a loopback port 0, killed when dropped.
pub struct LearnerProcess {
    /// The child process.
    pub child: Child,
    /// `127.0.0.1:PORT`.
    pub address: String,
    /// The Prometheus endpoint's address, when started with `--metrics`.
    pub metrics_address: Option<String>,
    /// Where its stderr goes.
    pub log: PathBuf,
    /// The network namespace it runs in ([`netns::NetnsCluster`]); the machine's own when `None`.
    pub netns: Option<String>,
}

impl LearnerProcess {
    /// Starts `learner serve --listen 127.0.0.1:0 --run-dir RUN_DIR EXTRA…` (with `--relay-token-file` of
    /// [`relay_token_file`] unless `EXTRA` names one: the relays of the tests may send sums) and waits for its
    /// address.
    pub fn start(run_dir: &Path, extra: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", run_dir, extra)
    }

    /// Starts `learner serve --listen LISTEN --run-dir RUN_DIR EXTRA…` (a fixed port, to restart a learner where
    /// its actors look for it) and waits for its address.
    pub fn start_on(listen: &str, run_dir: &Path, extra: &[&str]) -> Self {
        Self::start_with(Command::new(binary("learner")), None, listen, run_dir, extra)
    }

    /// Starts `learner serve --listen 127.0.0.1:0 --run-dir RUN_DIR EXTRA…` with nothing added: the learner as
    /// shipped, with no relay credential unless `EXTRA` names one.
    pub fn start_shipped(run_dir: &Path, extra: &[&str]) -> Self {
        let mut extra = extra.to_vec();
        if !extra.contains(&"--relay-token-file") {
            extra.push(NO_RELAY_TOKEN);
        }
        Self::start_with(Command::new(binary("learner")), None, "127.0.0.1:0", run_dir, &extra)
    }

    /// Starts `learner serve --listen 0.0.0.0:0 …` inside namespace `netns`, listening on every address of
    /// that host; [`LearnerProcess::status`] and [`LearnerProcess::scrape`] then enter the namespace to ask it.
    pub fn start_in(netns: &str, run_dir: &Path, extra: &[&str]) -> Self {
        let command = netns::NetnsCluster::command_in(netns, &binary("learner"));
        Self::start_with(command, Some(netns.to_owned()), "0.0.0.0:0", run_dir, extra)
    }

    fn start_with(mut command: Command, netns: Option<String>, listen: &str, run_dir: &Path, extra: &[&str]) -> Self {
        std::fs::create_dir_all(run_dir).expect("run dir");
        let log = run_dir.join(format!("learner-{}.log", std::process::id()));
        let log_file = std::fs::OpenOptions::new().create(true).append(true).open(&log).expect("log file");
        command.args(["serve", "--listen", listen, "--run-dir"]).arg(run_dir);
        command.args(extra.iter().filter(|arg| **arg != NO_RELAY_TOKEN));
        if !extra.contains(&"--relay-token-file") && !extra.contains(&NO_RELAY_TOKEN) {
            command.arg("--relay-token-file").arg(relay_token_file());
        }
        let mut child = command.stdout(Stdio::piped()).stderr(log_file).spawn().expect("learner starts");
        let mut lines = BufReader::new(child.stdout.take().expect("piped stdout")).lines();
        let mut metrics_address = None;
        let address = loop {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some(address) = line.strip_prefix("metrics on ") {
                        metrics_address = Some(address.to_owned());
                    }
                    if let Some(address) = line.strip_prefix("listening on ") {
                        break address.to_owned();
                    }
                }
                _ => panic!("learner exited before listening: {}", std::fs::read_to_string(&log).unwrap_or_default()),
            }
        };
        Self { child, address, metrics_address, log, netns }
    }

    /// The port it listens on.
    pub fn port(&self) -> u16 {
        self.address.rsplit(':').next().and_then(|p| p.parse().ok()).expect("address with a port")
    }

    /// The Prometheus text of its metrics endpoint.
    ///
    /// # Panics
    /// If it was started without `--metrics`.
    pub fn scrape(&self) -> String {
        let address = self.metrics_address.clone().expect("the learner was started with --metrics");
        match &self.netns {
            Some(netns) => netns::in_netns(netns, move || scrape(&address)),
            None => scrape(&address),
        }
    }

    /// Its status, over gRPC.
    pub fn status(&self) -> vsn_proto::v1::StatusReply {
        let uri = self.uri();
        let ask = move || {
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
            runtime.block_on(async {
                let mut client = connect(&uri).await;
                client.status(vsn_proto::v1::StatusRequest {}).await.expect("status").into_inner()
            })
        };
        match &self.netns {
            Some(netns) => netns::in_netns(netns, ask),
            None => ask(),
        }
    }

    /// Polls the status until `done` holds, at most `timeout`; returns the last status.
    ///
    /// # Panics
    /// On timeout, with the last status and the learner's log.
    pub fn wait_for(
        &self,
        what: &str,
        timeout: Duration,
        done: impl Fn(&vsn_proto::v1::StatusReply) -> bool,
    ) -> vsn_proto::v1::StatusReply {
        let start = Instant::now();
        loop {
            let status = self.status();
            if done(&status) {
                return status;
            }
            assert!(start.elapsed() < timeout, "timed out waiting for {what}: {status:?}\n{}", self.log_text());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Polls the log until `done` holds for its text, at most `timeout`; returns the text.
    ///
    /// # Panics
    /// On timeout, with the log.
    pub fn wait_for_log(&self, what: &str, timeout: Duration, done: impl Fn(&str) -> bool) -> String {
        let start = Instant::now();
        loop {
            let text = self.log_text();
            if done(&text) {
                return text;
            }
            assert!(start.elapsed() < timeout, "timed out waiting for {what} in the learner's log:\n{text}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// `http://127.0.0.1:PORT`.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }

    /// A gRPC client with the project's message limits.
    pub async fn client(&self) -> LearnerClient<tonic::transport::Channel> {
        connect(&self.uri()).await
    }

    /// Sends SIGTERM and waits for the exit; returns whether it exited successfully.
    pub fn terminate(&mut self) -> bool {
        signal(&self.child, nix::sys::signal::Signal::SIGTERM);
        match wait_with_timeout(&mut self.child, Duration::from_secs(30)) {
            Some(status) => status.success(),
            None => panic!("learner still running 30 s after SIGTERM; its log:\n{}", self.log_text()),
        }
    }

    /// The learner's log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for LearnerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A gRPC client of the learner at `uri`, with the project's message limits.
async fn connect(uri: &str) -> LearnerClient<tonic::transport::Channel> {
    let endpoint = tonic::transport::Endpoint::from_shared(uri.to_owned()).expect("uri");
    let channel = vsn_proto::transport::tune(endpoint).connect().await.expect("the learner accepts connections");
    LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// Starts an `actor` against `uri` with extra arguments.
pub fn start_actor(uri: &str, extra: &[&str]) -> Child {
    Command::new(binary("actor"))
        .args(["--learner", uri])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("actor starts")
}

/// Starts an `actor` inside namespace `netns` against `uri`, its stderr (the log) to `log`.
pub fn start_actor_in(netns: &str, uri: &str, log: &Path, extra: &[&str]) -> Child {
    let log = std::fs::File::create(log).expect("actor log");
    netns::NetnsCluster::command_in(netns, &binary("actor"))
        .args(["--learner", uri])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("actor starts")
}

/// `GET /metrics` of a Prometheus endpoint at `address`; the body.
pub fn scrape(address: &str) -> String {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(address).expect("metrics endpoint accepts");
    stream.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
    write!(stream, "GET /metrics HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n").expect("request");
    let mut response = String::new();
    stream.read_to_string(&mut response).expect("response");
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    response.split_once("\r\n\r\n").map(|(_, body)| body.to_owned()).unwrap_or_default()
}

/// The value of one sample line (`name{labels} value`) of Prometheus text, if present.
pub fn metric(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|line| line.strip_prefix(series)?.strip_prefix(' ')?.trim().parse().ok())
}

/// The weights a learner holds now, as the first message of a fresh subscription shows them.
#[derive(Debug, Clone, PartialEq)]
pub struct CurrentWeights {
    /// The learner's weight version.
    pub version: u64,
    /// CRC-32 of their f32 bytes, to compare whole parameter vectors cheaply.
    pub digest: u32,
    /// Decoded, in the model's parameter order.
    pub params: Vec<f32>,
}

/// The learner's current weights: the first message of a fresh f32 subscription (at most 10 s away).
pub async fn current_weights(client: &mut LearnerClient<tonic::transport::Channel>) -> CurrentWeights {
    use vsn_proto::v1::{Codec, SubscribeRequest};
    let request = SubscribeRequest { actor_id: "test".into(), codec: Codec::F32Le as i32, presence_only: false };
    let mut stream = client.subscribe_weights(request).await.expect("subscription").into_inner();
    let weights = tokio::time::timeout(Duration::from_secs(10), stream.message())
        .await
        .expect("weights within 10 s")
        .expect("the stream holds")
        .expect("a first message");
    let params = vsn_proto::codec::decode(&weights.parameters, weights.codec, vsn_common::model::PARAMETER_COUNT)
        .expect("the learner sends whole, finite weights");
    CurrentWeights { version: weights.version, digest: hash(&weights.parameters), params }
}

/// A gradient push from `actor_id` with this build's f32 fingerprint.
pub fn gradient_push(actor_id: &str, base_version: u64, gradient: Vec<u8>) -> vsn_proto::v1::GradientPush {
    vsn_proto::v1::GradientPush {
        actor_id: actor_id.into(),
        fingerprint: Some(vsn_proto::convert::fingerprint(vsn_proto::v1::Codec::F32Le)),
        base_version,
        gradient: gradient.into(),
        stats: None,
        reply_with_weights: false,
        id: None,
        lineage: Default::default(),
        relayed: None,
    }
}

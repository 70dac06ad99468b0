//! Support for the integration tests in `tests/tests/integration/`: they start the project's real binaries as
//! processes.
//!
//! The binaries are the ones cargo built in the same profile as the test itself. `cargo test --workspace` builds
//! them before any test runs, because the `learner` and `actor` packages have integration tests of their own;
//! running this crate alone (`cargo test -p vsn-tests`) needs `cargo build` of the same profile first, and the
//! helper says so.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use vsn_proto::MAX_MESSAGE_BYTES;

pub mod fuzz;
pub mod netns;
use vsn_proto::v1::learner_client::LearnerClient;

/// The path of one of the workspace's binaries, next to the running test's `deps` folder.
///
/// # Panics
/// If the binary has not been built, with a message saying how to build it.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let profile_dir = exe.parent().and_then(|deps| deps.parent()).expect("tests run from target/<profile>/deps");
    let path = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.is_file(),
        "{} is missing: run the suite with `cargo test --release --workspace`, which builds it",
        path.display()
    );
    path
}

/// Runs a binary to completion with these arguments.
pub fn run(name: &str, args: &[&str]) -> Output {
    Command::new(binary(name)).args(args).output().expect("the binary starts")
}

/// The process's standard output as text.
pub fn stdout(output: &Output) -> String {
    String::from_utf8(output.stdout.clone()).expect("stdout is UTF-8")
}

/// The process's standard error as text.
pub fn stderr(output: &Output) -> String {
    String::from_utf8(output.stderr.clone()).expect("stderr is UTF-8")
}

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
    /// Starts `learner serve --listen 127.0.0.1:0 --run-dir RUN_DIR EXTRA…` and waits for its address.
    pub fn start(run_dir: &Path, extra: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", run_dir, extra)
    }

    /// Starts `learner serve --listen LISTEN --run-dir RUN_DIR EXTRA…` (a fixed port, to restart a learner where
    /// its actors look for it) and waits for its address.
    pub fn start_on(listen: &str, run_dir: &Path, extra: &[&str]) -> Self {
        Self::start_with(Command::new(binary("learner")), None, listen, run_dir, extra)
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
        let mut child = command
            .args(["serve", "--listen", listen, "--run-dir"])
            .arg(run_dir)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(log_file)
            .spawn()
            .expect("learner starts");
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

/// Whether `path` is a mount point: in /proc/self/mountinfo's list of mounts.
pub fn is_mount_point(path: &Path) -> bool {
    let Ok(path) = path.canonicalize() else { return false };
    let mounts = std::fs::read_to_string("/proc/self/mountinfo").unwrap_or_default();
    mounts.lines().any(|line| line.split_whitespace().nth(4) == path.to_str())
}

/// Sends a signal to a child process.
pub fn signal(child: &Child, signal: nix::sys::signal::Signal) {
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), signal);
}

/// Waits for a child to exit, at most `timeout`.
pub fn wait_with_timeout(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

/// A child process that gets SIGTERM, and is waited for (10 s at most, then killed), when this is dropped: for
/// a process a test starts itself, so that a failing test leaves nothing running.
pub struct Terminated(pub Child);

impl Drop for Terminated {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            signal(&self.0, nix::sys::signal::Signal::SIGTERM);
            if wait_with_timeout(&mut self.0, Duration::from_secs(10)).is_none() {
                let _ = self.0.kill();
                let _ = self.0.wait();
            }
        }
    }
}

/// The environment variable under which a test whose prerequisite is missing fails instead of skipping: CI sets
/// it (`.ci/run`), since its machine kind has every prerequisite (root, iproute2, tmpfs, the fetched data).
pub const REQUIRE_PREREQUISITES: &str = "VSN_REQUIRE_PREREQUISITES";

/// A test's prerequisite is missing: says so on the real stderr (shown in CI output, not captured by the test
/// harness) and gives `false`, so the test returns; panics instead under [`REQUIRE_PREREQUISITES`].
pub fn skip(test: &str, why: &str) -> bool {
    use std::io::Write;
    if std::env::var(REQUIRE_PREREQUISITES).is_ok_and(|value| !value.is_empty() && value != "0") {
        panic!("{test}: a prerequisite is missing where {REQUIRE_PREREQUISITES} requires every one: {why}");
    }
    let _ = writeln!(std::io::stderr(), "SKIPPED (not passed): {test}: {why}");
    false
}

/// Polls `done` until it holds, at most `timeout`.
///
/// # Panics
/// On timeout, naming `what`.
pub fn wait_until(what: &str, timeout: Duration, done: impl Fn() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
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

/// A TCP proxy on loopback between an actor and a learner whose link a test can cut: [`CutProxy::cut`] drops
/// every open connection and refuses new ones until [`CutProxy::restore`].
pub struct CutProxy {
    /// `127.0.0.1:PORT` to connect to instead of the target.
    pub address: String,
    open: std::sync::Arc<tokio::sync::watch::Sender<bool>>,
    accepted: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Client-to-server bytes forwarded so far, over all connections.
    forwarded: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// The value of `forwarded` at which the link is cut by itself ([`CutProxy::cut_mid_message`]); `u64::MAX`
    /// when not armed.
    cut_at: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Whether the next response the server starts (an HTTP/2 HEADERS frame) is not forwarded but cuts the
    /// link ([`CutProxy::cut_before_reply`]).
    reply_armed: std::sync::Arc<std::sync::atomic::AtomicBool>,
    _runtime: tokio::runtime::Runtime,
}

impl CutProxy {
    /// Starts forwarding to `target` (`HOST:PORT`).
    pub fn start(target: &str) -> Self {
        Self::start_limited(target, None)
    }

    /// Starts forwarding to `target`, cutting each connection once `limit` bytes went from client to server.
    pub fn start_limited(target: &str, limit: Option<u64>) -> Self {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicU64, Ordering};
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("rt");
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("proxy binds");
        let address = listener.local_addr().expect("address").to_string();
        let open = Arc::new(tokio::sync::watch::channel(true).0);
        let accepted = Arc::new(AtomicU64::new(0));
        let forwarded = Arc::new(AtomicU64::new(0));
        let cut_at = Arc::new(AtomicU64::new(u64::MAX));
        let reply_armed = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (target, state, count) = (target.to_owned(), open.clone(), accepted.clone());
        let (total, threshold, armed) = (forwarded.clone(), cut_at.clone(), reply_armed.clone());
        runtime.spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                if !*state.borrow() {
                    continue; // dropped: the connection is refused while cut
                }
                count.fetch_add(1, Ordering::Relaxed);
                let mut cut = state.subscribe();
                let target = target.clone();
                let (total, threshold, state) = (total.clone(), threshold.clone(), state.clone());
                let reply_armed = armed.clone();
                tokio::spawn(async move {
                    use tokio::io::{AsyncReadExt, AsyncWriteExt};
                    let Ok(mut outbound) = tokio::net::TcpStream::connect(&target).await else { return };
                    let (mut from_client, mut to_client) = inbound.split();
                    let (mut from_server, mut to_server) = outbound.split();
                    let upstream = async {
                        let (mut sent, mut buffer) = (0u64, vec![0u8; 64 * 1024]);
                        loop {
                            let n = from_client.read(&mut buffer).await?;
                            let n = limit.map_or(n, |limit| n.min((limit - sent) as usize));
                            if n == 0 {
                                return Ok::<_, std::io::Error>(());
                            }
                            // Armed: forward up to the threshold, then cut every connection, this one mid-message.
                            let before = total.fetch_add(n as u64, Ordering::SeqCst);
                            let at = threshold.load(Ordering::SeqCst);
                            if before + n as u64 >= at {
                                let head = at.saturating_sub(before) as usize;
                                to_server.write_all(&buffer[..head]).await?;
                                threshold.store(u64::MAX, Ordering::SeqCst);
                                state.send_replace(false);
                                return Ok(());
                            }
                            to_server.write_all(&buffer[..n]).await?;
                            sent += n as u64;
                        }
                    };
                    // Server-to-client bytes go through whole HTTP/2 frames (the server's side of a plaintext
                    // connection is frames from its first byte), so an armed reply cut can tell a response's
                    // HEADERS (sent once the handler has answered) from flow control and settings.
                    let downstream = async {
                        let (mut frames, mut buffer) = (Vec::<u8>::new(), vec![0u8; 64 * 1024]);
                        loop {
                            let n = from_server.read(&mut buffer).await?;
                            if n == 0 {
                                return Ok::<_, std::io::Error>(());
                            }
                            frames.extend_from_slice(&buffer[..n]);
                            let mut whole = 0;
                            while frames.len() - whole >= 9 {
                                let header = &frames[whole..whole + 9];
                                let length = u32::from_be_bytes([0, header[0], header[1], header[2]]) as usize;
                                const HEADERS: u8 = 0x1;
                                if header[3] == HEADERS && reply_armed.swap(false, Ordering::SeqCst) {
                                    // The server has the whole request and has answered it: the answer is lost.
                                    to_client.write_all(&frames[..whole]).await?;
                                    state.send_replace(false);
                                    return Ok(());
                                }
                                if frames.len() - whole < 9 + length {
                                    break;
                                }
                                whole += 9 + length;
                            }
                            to_client.write_all(&frames[..whole]).await?;
                            frames.drain(..whole);
                        }
                    };
                    // Whichever ends first (a close, the byte limit, a cut) drops both connections.
                    tokio::select! {
                        _ = upstream => {}
                        _ = downstream => {}
                        _ = cut.wait_for(|open| !open) => {}
                    }
                });
            }
        });
        Self { address, open, accepted, forwarded, cut_at, reply_armed, _runtime: runtime }
    }

    /// `http://` and the proxy's address.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }

    /// Drops every open connection and refuses new ones.
    pub fn cut(&self) {
        self.open.send_replace(false);
    }

    /// Arms a cut in the middle of the next large client message: once `bytes` more bytes went from clients to
    /// the server, the proxy forwards no more and cuts every connection, as [`CutProxy::cut`] does. With `bytes`
    /// above every small message (a registration, a subscription) and below a gradient push, the cut lands while
    /// a push is on the wire, so the actor has a push to send again. [`CutProxy::is_cut`] tells when it happened.
    pub fn cut_mid_message(&self, bytes: u64) {
        let now = self.forwarded.load(std::sync::atomic::Ordering::SeqCst);
        self.cut_at.store(now + bytes, std::sync::atomic::Ordering::SeqCst);
    }

    /// Arms a cut between a request and its reply: the next response the server starts (its HEADERS frame,
    /// which a gRPC server sends only once the handler has answered, so after it had the whole request) is not
    /// forwarded, and every connection is cut, as [`CutProxy::cut`] does. The client never sees the answer.
    /// Settings, pings and window updates still go through, so a large request is not held up.
    pub fn cut_before_reply(&self) {
        self.reply_armed.store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// Whether the link is cut now.
    pub fn is_cut(&self) -> bool {
        !*self.open.borrow()
    }

    /// Accepts connections again.
    pub fn restore(&self) {
        self.open.send_replace(true);
    }

    /// Connections accepted and forwarded so far.
    pub fn connections(&self) -> u64 {
        self.accepted.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// A run config with a tiny scenario (1–2 sensors, 1–6 objects, 10–20 steps) and short rollouts, written to
/// `dir/run.toml`; its path. Actors on it push many times a second.
pub fn small_run_config(dir: &Path) -> String {
    let path = dir.join("run.toml");
    std::fs::write(
        &path,
        "[scenario.sensors]\ncount = [1, 2]\n[scenario.objects]\ncount = [1, 6]\n\
         [scenario.episode]\nagent_steps = [10, 20]\n[training]\nt_max = 5\nenvs_per_actor = 2\n",
    )
    .expect("run config written");
    path.to_str().expect("UTF-8 path").to_owned()
}

/// A TCP proxy on loopback that delays every byte by a fixed time in each direction, as a link between hosts
/// far apart would: latency without a bandwidth limit (data keeps flowing while earlier data waits). This kernel
/// has no `netem`; this stands in for it.
pub struct DelayProxy {
    /// `127.0.0.1:PORT` to connect to instead of the target.
    pub address: String,
    _runtime: tokio::runtime::Runtime,
}

impl DelayProxy {
    /// Starts forwarding to `target` (`HOST:PORT`) with `delay` added one way, so a round trip takes `2 × delay`
    /// more.
    pub fn start(target: &str, delay: Duration) -> Self {
        Self::start_on("127.0.0.1:0", target, delay)
    }

    /// The same inside namespace `netns`, listening there on `127.0.0.1`: a process of that host connects to
    /// the proxy, and the proxy to `target` across the host's link.
    pub fn start_in(netns: &str, target: &str, delay: Duration) -> Self {
        let target = target.to_owned();
        netns::in_netns(netns, move || Self::start_on("127.0.0.1:0", &target, delay))
    }

    fn start_on(listen: &str, target: &str, delay: Duration) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("rt");
        let listener = runtime.block_on(tokio::net::TcpListener::bind(listen)).expect("proxy binds");
        let address = listener.local_addr().expect("address").to_string();
        let target = target.to_owned();
        runtime.spawn(async move {
            while let Ok((inbound, _)) = listener.accept().await {
                let target = target.clone();
                tokio::spawn(async move {
                    let Ok(outbound) = tokio::net::TcpStream::connect(&target).await else { return };
                    let _ = inbound.set_nodelay(true);
                    let _ = outbound.set_nodelay(true);
                    let (from_client, to_client) = inbound.into_split();
                    let (from_server, to_server) = outbound.into_split();
                    // Whichever direction ends first drops both connections.
                    tokio::select! {
                        _ = delayed_copy(from_client, to_server, delay) => {}
                        _ = delayed_copy(from_server, to_client, delay) => {}
                    }
                });
            }
        });
        Self { address, _runtime: runtime }
    }

    /// `http://` and the proxy's address.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }
}

/// Copies `from` to `to`, each chunk written `delay` after it was read, in order.
async fn delayed_copy(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    delay: Duration,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (chunks, mut due) = tokio::sync::mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
    let writer = async move {
        while let Some((at, chunk)) = due.recv().await {
            tokio::time::sleep_until(at).await;
            if to.write_all(&chunk).await.is_err() {
                break;
            }
        }
    };
    let reader = async move {
        let mut buffer = vec![0u8; 64 * 1024];
        loop {
            match from.read(&mut buffer).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if chunks.send((tokio::time::Instant::now() + delay, buffer[..n].to_vec())).is_err() {
                        break;
                    }
                }
            }
        }
    };
    // The reader ending (a close) still lets what it read arrive: the writer drains the queue, then ends.
    tokio::join!(reader, writer);
}

/// A single-threaded tokio runtime for a test's gRPC client.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime")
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
    }
}

/// An animated GIF's frames: (frame count, width, height, every palette index used).
pub fn gif_summary(path: &Path) -> (usize, u16, u16, std::collections::BTreeSet<u8>) {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut decoder = options.read_info(file).expect("a GIF");
    let (width, height) = (decoder.width(), decoder.height());
    let (mut frames, mut colours) = (0, std::collections::BTreeSet::new());
    while let Some(frame) = decoder.read_next_frame().expect("a GIF frame") {
        colours.extend(frame.buffer.iter().copied());
        frames += 1;
    }
    (frames, width, height, colours)
}

/// CRC-32 of bytes, to compare parameter vectors compactly.
pub fn hash(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

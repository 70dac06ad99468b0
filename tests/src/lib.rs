//! Support for the integration tests in `tests/tests/`: they start the project's real binaries as processes.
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
    /// Where its stderr goes.
    pub log: PathBuf,
}

impl LearnerProcess {
    /// Starts `learner serve --listen 127.0.0.1:0 --run-dir RUN_DIR EXTRA…` and waits for its address.
    pub fn start(run_dir: &Path, extra: &[&str]) -> Self {
        std::fs::create_dir_all(run_dir).expect("run dir");
        let log = run_dir.join(format!("learner-{}.log", std::process::id()));
        let log_file = std::fs::OpenOptions::new().create(true).append(true).open(&log).expect("log file");
        let mut child = Command::new(binary("learner"))
            .args(["serve", "--listen", "127.0.0.1:0", "--run-dir"])
            .arg(run_dir)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(log_file)
            .spawn()
            .expect("learner starts");
        let mut lines = BufReader::new(child.stdout.take().expect("piped stdout")).lines();
        let address = loop {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some(address) = line.strip_prefix("listening on ") {
                        break address.to_owned();
                    }
                }
                _ => panic!("learner exited before listening: {}", std::fs::read_to_string(&log).unwrap_or_default()),
            }
        };
        Self { child, address, log }
    }

    /// `http://127.0.0.1:PORT`.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }

    /// A gRPC client with the project's message limits.
    pub async fn client(&self) -> LearnerClient<tonic::transport::Channel> {
        let endpoint = tonic::transport::Endpoint::from_shared(self.uri()).expect("uri");
        let channel = vsn_proto::transport::tune(endpoint)
            .connect()
            .await
            .expect("the learner accepts connections");
        LearnerClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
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

/// CRC-32 of bytes, to compare parameter vectors compactly.
pub fn hash(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

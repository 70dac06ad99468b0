//! Support for the integration tests in `tests/tests/integration/`: they start the project's real binaries as
//! processes.
//!
//! The binaries are the ones cargo built in the same profile as the test itself. `cargo test --workspace` builds
//! them before any test runs, because the `learner` and `actor` packages have integration tests of their own;
//! running this crate alone (`cargo test -p vsn-tests`) needs `cargo build` of the same profile first, and the
//! helper says so.
//!
//! This file holds the process helpers (binaries, waits, signals, skips); `learner` the learner and actor
//! processes and the gRPC helpers; `proxy` the cutting and delaying proxies; `netns` the namespace hosts;
//! `hostile` the clients that hold idle streams or flood beside real actors; `fuzz` the fuzz targets' bodies.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

pub mod fuzz;
pub mod hostile;
mod learner;
pub mod netns;
mod proxy;
mod relay;

pub use learner::*;
pub use proxy::*;
pub use relay::*;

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

/// A single-threaded tokio runtime for a test's gRPC client.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime")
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

//! Support for the integration tests in `tests/tests/`: they start the project's real binaries as processes.
//!
//! The binaries are the ones cargo built in the same profile as the test itself. `cargo test --workspace` builds
//! them before any test runs, because the `learner` package has integration tests of its own; running this crate
//! alone (`cargo test -p vsn-tests`) needs `cargo build` of the same profile first, and the helper says so.

use std::path::PathBuf;
use std::process::{Command, Output};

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

//! Smoke test of the built `learner` binary. Its presence also makes `cargo test --workspace` build the binary
//! before the `vsn-tests` integration tests run.

use std::process::Command;

#[test]
fn help_lists_the_eval_command() {
    let output = Command::new(env!("CARGO_BIN_EXE_learner")).arg("--help").output().unwrap();
    assert!(output.status.success());
    assert!(String::from_utf8_lossy(&output.stdout).contains("eval"));
}

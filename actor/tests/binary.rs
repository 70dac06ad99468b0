//! Smoke test of the built `actor` binary; its presence also makes `cargo test --workspace` build the binary
//! before the `vsn-tests` integration tests run.

use std::process::Command;

#[test]
fn refuses_an_invalid_learner_address() {
    let output = Command::new(env!("CARGO_BIN_EXE_actor")).args(["--learner", "not a uri"]).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("invalid learner address"));
}

//! The integration tests, one binary (as rust-analyzer's `slow-tests`): one link of the whole stack instead of
//! one per file. Each module starts the project's real binaries as processes and talks to them over real gRPC,
//! HTTP and files; the support code they share is the `vsn_tests` library (`tests/src/lib.rs`).

mod architecture;
mod emulate_cli;
mod eval_cli;
mod explain_cli;
mod faults;
mod fit_cli;
mod fuzz_corpus;
mod learner_grpc;
mod netns_cluster;
mod plot_cli;
mod relay;
mod render_cli;
mod replay_cli;
mod security_and_telemetry;
mod sweep_cli;
mod tls;
mod train_cli;
mod trust;

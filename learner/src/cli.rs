//! The `learner` command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use vsn_runtime::cli::LogOption;

use crate::cmd;

/// The learner of the visual sensor network: trains, serves and evaluates the relational A3C policy.
#[derive(Debug, Parser)]
#[command(name = "learner", version, about)]
pub struct Cli {
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub log: LogOption,
    #[allow(missing_docs)] // the subcommands' docs are the help
    #[command(subcommand)]
    pub command: Command,
}

/// What `learner` does: one variant a subcommand, its options and `run` in `cmd/`.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Trains locally: a learner and actor processes on loopback, then the evaluation against the baselines.
    Train(cmd::train::TrainArgs),
    /// Serves the global parameters to actors over gRPC.
    Serve(cmd::serve::ServeArgs),
    /// Relays one host's actors to a learner: sums their gradients for each batch into one push and hands them
    /// the weights of its reply.
    Relay(cmd::relay::RelayArgs),
    /// Trains as N machines would, in virtual time, on this machine: every gradient computed, the learner's own
    /// batch rule and optimizer, rollout, link and learner times from a cluster model.
    Emulate(cmd::emulate::EmulateArgs),
    /// Runs policies on the same episode seeds and prints the paper's Table 1 layout.
    Eval(cmd::eval::EvalArgs),
    /// Relation contributions of a learned policy at chosen steps of an episode (the paper's Fig. 4, as numbers).
    Explain(cmd::explain::ExplainArgs),
    /// Hyperparameter search: trials with random lr, entropy β and γ, trained, evaluated and ranked.
    Sweep(cmd::sweep::SweepArgs),
    /// Real tracker output (MOTChallenge) as the scene: policies control simulated sensors over tracked objects.
    Replay(cmd::replay::ReplayArgs),
    /// Fits a scenario to a site's tracker output (entry zones, rates, platoons, motion, exits, sizes), writes it
    /// and checks its statistics against the tracks'.
    Fit(cmd::fit::FitArgs),
    /// Draws an episode as an animated GIF or PNG frames (the paper's Fig. 1).
    Render(cmd::render::RenderArgs),
    /// Training curves of run dirs as a PNG (the paper's Fig. 3).
    Plot(cmd::plot::PlotArgs),
    /// Asks a learner's gRPC health service whether it serves; exits 0 when it does (for container probes).
    Health(cmd::health::HealthArgs),
    /// Makes a cluster's shared-secret token file once (random, or from an environment variable); keeps it after.
    Token(cmd::token::TokenArgs),
}

/// Parses the process arguments, runs the command, and maps errors to a message and a non-zero exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    cli.log.init();
    let mut stdout = std::io::stdout().lock();
    let result = match cli.command {
        Command::Train(args) => cmd::train::run(&args, &mut stdout).map(|_| ()),
        Command::Serve(args) => cmd::serve::run(&args),
        Command::Relay(args) => cmd::relay::run(&args),
        Command::Emulate(args) => cmd::emulate::run(&args, &mut stdout),
        Command::Eval(args) => cmd::eval::run(&args, &mut stdout),
        Command::Explain(args) => cmd::explain::run(&args, &mut stdout),
        Command::Sweep(args) => cmd::sweep::run(&args, &mut stdout).map(|_| ()),
        Command::Replay(args) => cmd::replay::run(&args, &mut stdout).map(|_| ()),
        Command::Fit(args) => cmd::fit::run(&args, &mut stdout),
        Command::Render(args) => cmd::render::run(&args, &mut stdout).map(|_| ()),
        Command::Plot(args) => cmd::plot::run(&args, &mut stdout),
        Command::Health(args) => cmd::health::run(&args, &mut stdout),
        Command::Token(args) => cmd::token::run(&args, &mut stdout),
    };
    vsn_runtime::cli::exit_code(result)
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    #[test]
    fn every_subcommand_parses_its_options_without_clashes() {
        // clap's own consistency checks, over every subcommand with the flattened shared options and the global
        // --log-format.
        super::Cli::command().debug_assert();
        for args in [
            &["learner", "--log-format", "json", "eval", "--policy", "greedy"][..],
            &["learner", "replay", "--tracks", "t.txt", "--format", "mot", "--log-format", "json"],
            &["learner", "fit", "--tracks", "t.txt", "--frame-size", "640x480", "--out", "site.toml"],
            &["learner", "serve", "--run-dir", "r", "--codec", "bf16", "--metrics", "127.0.0.1:0"],
            &["learner", "health", "--address", "http://127.0.0.1:1", "--tls-ca", "ca.pem"],
        ] {
            super::Cli::try_parse_from(args).unwrap_or_else(|error| panic!("{args:?}: {error}"));
        }
    }
}

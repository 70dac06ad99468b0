//! The `learner` command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::eval_cmd::EvalArgs;
use crate::serve_cmd::ServeArgs;
use crate::train_cmd::TrainArgs;

/// The learner of the visual sensor network: trains, serves and evaluates the relational A3C policy.
#[derive(Debug, Parser)]
#[command(name = "learner", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Trains locally: a learner and actor processes on loopback, then the evaluation against the baselines.
    Train(TrainArgs),
    /// Serves the global parameters to actors over gRPC.
    Serve(ServeArgs),
    /// Runs policies on the same episode seeds and prints the paper's Table 1 layout.
    Eval(EvalArgs),
}

/// Parses the process arguments, runs the command, and maps errors to a message and a non-zero exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let mut stdout = std::io::stdout().lock();
    let result = match cli.command {
        Command::Train(args) => crate::train_cmd::run(&args, &mut stdout).map(|_| ()),
        Command::Serve(args) => crate::serve_cmd::run(&args),
        Command::Eval(args) => crate::eval_cmd::run(&args, &mut stdout),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

//! The `learner` command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::eval_cmd::EvalArgs;

/// The learner of the visual sensor network: evaluates policies (and, later, trains and serves them).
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
    /// Runs policies on the same episode seeds and prints the paper's Table 1 layout.
    Eval(EvalArgs),
}

/// Parses the process arguments, runs the command, and maps errors to a message and a non-zero exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Eval(args) => crate::eval_cmd::run(&args, &mut std::io::stdout().lock()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

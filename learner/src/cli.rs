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
    /// Log lines as text or as JSON objects (RUST_LOG filters them).
    #[arg(long, value_enum, global = true, default_value = "text")]
    pub log_format: LogFormatArg,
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
    /// Relation contributions of a learned policy at chosen steps of an episode (the paper's Fig. 4, as numbers).
    Explain(crate::explain_cmd::ExplainArgs),
    /// Hyperparameter search: trials with random lr, entropy β and γ, trained, evaluated and ranked.
    Sweep(crate::sweep_cmd::SweepArgs),
    /// Real tracker output (MOTChallenge) as the scene: policies control simulated sensors over tracked objects.
    Replay(crate::replay_cmd::ReplayArgs),
    /// Draws an episode as an animated GIF or PNG frames (the paper's Fig. 1).
    Render(crate::render_cmd::RenderArgs),
    /// Training curves of run dirs as a PNG (the paper's Fig. 3).
    Plot(crate::plot_cmd::PlotArgs),
    /// Asks a learner's gRPC health service whether it serves; exits 0 when it does (for container probes).
    Health(crate::health_cmd::HealthArgs),
}

/// The log format, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormatArg {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

/// Parses the process arguments, runs the command, and maps errors to a message and a non-zero exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    vsn_common::telemetry::init_logging(match cli.log_format {
        LogFormatArg::Text => vsn_common::telemetry::LogFormat::Text,
        LogFormatArg::Json => vsn_common::telemetry::LogFormat::Json,
    });
    let mut stdout = std::io::stdout().lock();
    let result = match cli.command {
        Command::Train(args) => crate::train_cmd::run(&args, &mut stdout).map(|_| ()),
        Command::Serve(args) => crate::serve_cmd::run(&args),
        Command::Eval(args) => crate::eval_cmd::run(&args, &mut stdout),
        Command::Explain(args) => crate::explain_cmd::run(&args, &mut stdout),
        Command::Sweep(args) => crate::sweep_cmd::run(&args, &mut stdout).map(|_| ()),
        Command::Replay(args) => crate::replay_cmd::run(&args, &mut stdout).map(|_| ()),
        Command::Render(args) => crate::render_cmd::run(&args, &mut stdout).map(|_| ()),
        Command::Plot(args) => crate::plot_cmd::run(&args, &mut stdout),
        Command::Health(args) => crate::health_cmd::run(&args, &mut stdout),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

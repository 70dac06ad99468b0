//! `learner eval`: baselines and learned policies on shared episode seeds, as the paper's Table 1.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use clap::Args;

use super::support::{
    PolicyName, evaluate_on_pool, load_weights, resolve_policies, scenario_or_default, seed_range, write_summaries,
};

/// Options of `learner eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policies to run, comma-separated: random, random-no-stay, lawn-mower, greedy, rl-deterministic,
    /// rl-stochastic (the last two need --checkpoint).
    #[arg(long, value_delimiter = ',', default_value = "random,random-no-stay,lawn-mower,greedy")]
    pub policy: Vec<PolicyName>,
    /// Episodes per policy; episode seeds are SEED, SEED+1, ….
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// The first episode seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Scenario config (TOML); the calibrated defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Prints the figures as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Writes every simulation tick of every episode to this file as JSON Lines.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// A checkpoint file, or a run dir (its newest valid checkpoint), for the rl-* policies.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Worker threads; all cores by default.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..))]
    pub threads: Option<u16>,
}

/// Runs `learner eval`, writing the table or JSON to `out`.
pub fn run(args: &EvalArgs, out: &mut dyn Write) -> Result<()> {
    let config = scenario_or_default(args.config.as_deref())?;
    let weights = match &args.checkpoint {
        Some(path) => Some(Arc::new(load_weights(path)?)),
        None => None,
    };
    let policies = resolve_policies(&args.policy, weights)?;
    let seeds = seed_range(args.seed, args.episodes, "--seed + --episodes")?;
    let summaries = evaluate_on_pool(&config, &policies, &seeds, args.threads, args.trace.as_deref())?;

    write_summaries(out, &summaries, args.json)
}

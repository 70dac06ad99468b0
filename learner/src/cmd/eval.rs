//! `learner eval`: baselines and learned policies on shared episode seeds, as the paper's Table 1.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use vsn_common::eval::PolicySummary;
use vsn_common::oracle::reachable;

use super::tables::{
    PolicyName, add_versus, evaluate_on_pool, load_weights, resolve_policies, scenario_or_default, seed_range,
    versus_index, write_summaries,
};

/// Options of `learner eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policies to run, comma-separated: random, random-no-stay, lawn-mower, greedy, rl-deterministic,
    /// rl-stochastic (these two need --checkpoint), and oracle (a planner that sees the future: not a real policy).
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
    /// Adds the bound no policy can pass: per episode, the objects some sensor could hold wholly in view at all
    /// (from where it starts, while the object is in the scene), over those that appeared.
    #[arg(long)]
    pub bound: bool,
    /// Adds a column with every other policy's paired difference from this one over the same episodes (the mean
    /// of the per-episode differences, with its 95% interval); it must be among --policy.
    #[arg(long)]
    pub versus: Option<PolicyName>,
    /// Worker threads; all cores by default.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..))]
    pub threads: Option<u16>,
}

/// The label of the bound's row.
pub const BOUND_LABEL: &str = "reachable (upper bound)";

/// The bound's row: the episodes' reachable objects (`vsn_common::oracle::reachable`) as if captured.
fn bound(config: &vsn_common::ScenarioConfig, seeds: &[u64]) -> Result<PolicySummary> {
    use rayon::prelude::*;
    let outcomes: Option<Vec<_>> = seeds.par_iter().map(|&seed| reachable(config, seed)).collect();
    let outcomes = outcomes
        .context("--bound works out the reach for the whole-box capture rule only (capture.required_fraction = 1)")?;
    Ok(PolicySummary::from_outcomes(BOUND_LABEL, &outcomes))
}

/// Runs `learner eval`, writing the table or JSON to `out`.
pub fn run(args: &EvalArgs, out: &mut dyn Write) -> Result<()> {
    let versus = versus_index(args.versus, &args.policy)?;
    let config = scenario_or_default(args.config.as_deref())?;
    let weights = match &args.checkpoint {
        Some(path) => Some(Arc::new(load_weights(path)?)),
        None => None,
    };
    let policies = resolve_policies(&args.policy, weights)?;
    let seeds = seed_range(args.seed, args.episodes, "--seed + --episodes")?;
    let mut summaries = evaluate_on_pool(&config, &policies, &seeds, args.threads, args.trace.as_deref())?;
    if args.bound {
        summaries.push(bound(&config, &seeds)?);
    }
    add_versus(&mut summaries, versus)?;

    write_summaries(out, &summaries, args.json)
}

//! `learner eval`: baselines and learned policies on shared episode seeds, as the paper's Table 1.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vsn_common::eval::PolicySummary;
use vsn_common::oracle::reachable;

use super::tables::{PolicyTableArgs, ScenarioArgs, evaluate_on_pool, seed_range};

/// Options of `learner eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The policies and how the table is printed.
    #[command(flatten)]
    pub table: PolicyTableArgs,
    /// The scenario and the first episode seed.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Episodes per policy; episode seeds are SEED, SEED+1, ….
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Writes every simulation tick of every episode to this file as JSON Lines.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Adds the bound no policy can pass: per episode, the objects some sensor could hold wholly in view at all
    /// (from where it starts, while the object is in the scene), over those that appeared.
    #[arg(long)]
    pub bound: bool,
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
    let (policies, versus) = args.table.resolve()?;
    let config = args.scenario.scenario()?;
    let seeds = seed_range(args.scenario.seed, args.episodes, "--seed + --episodes")?;
    let mut summaries = evaluate_on_pool(&config, &policies, &seeds, args.threads, args.trace.as_deref())?;
    if args.bound {
        summaries.push(bound(&config, &seeds)?);
    }
    args.table.write(out, &mut summaries, versus)
}

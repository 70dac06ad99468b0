//! `learner eval`: the baselines (and later learned policies) on shared episode seeds.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::NetworkPolicy;
use vsn_common::eval::{NamedPolicy, PolicyFactory, PolicySummary, evaluate, format_table};
use vsn_common::policy::Baseline;

use crate::checkpoint;

/// Options of `learner eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policies to run, comma-separated: random, random-no-stay, lawn-mower, greedy, rl-deterministic,
    /// rl-stochastic (the last two need --checkpoint).
    #[arg(long, value_delimiter = ',', default_value = "random,random-no-stay,lawn-mower,greedy")]
    pub policy: Vec<String>,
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

/// The learned policy that takes the most likely action.
pub const RL_DETERMINISTIC: &str = "rl-deterministic";
/// The learned policy that samples its actions.
pub const RL_STOCHASTIC: &str = "rl-stochastic";

/// Resolves the policy names, refusing unknown ones by name. The `rl-*` policies need `weights`.
pub fn resolve_policies(names: &[String], weights: Option<Arc<Vec<f32>>>) -> Result<Vec<NamedPolicy>> {
    let mut policies = Vec::with_capacity(names.len());
    for name in names {
        let name = name.trim();
        if policies.iter().any(|p: &NamedPolicy| p.name == name) {
            bail!("policy {name:?} is listed twice");
        }
        let factory: PolicyFactory = if let Some(baseline) = Baseline::from_name(name) {
            Box::new(move || baseline.build())
        } else if name == RL_DETERMINISTIC || name == RL_STOCHASTIC {
            let Some(weights) = weights.clone() else {
                bail!("policy {name:?} needs --checkpoint");
            };
            let deterministic = name == RL_DETERMINISTIC;
            // Checked once here, so that the factory cannot fail.
            NetworkPolicy::new(&weights, deterministic)?;
            Box::new(move || Box::new(NetworkPolicy::new(&weights, deterministic).expect("weights checked")))
        } else {
            let mut known: Vec<&str> = Baseline::ALL.iter().map(|b| b.name()).collect();
            known.extend([RL_DETERMINISTIC, RL_STOCHASTIC]);
            bail!("unknown policy {name:?}; known policies: {}", known.join(", "));
        };
        policies.push(NamedPolicy { name: name.to_owned(), factory });
    }
    if policies.is_empty() {
        bail!("no policy given");
    }
    Ok(policies)
}

/// The flat weights of a checkpoint file, or of the newest valid checkpoint of a run dir.
pub fn load_weights(path: &Path) -> Result<Vec<f32>> {
    if path.is_dir() {
        let dir = if path.join("checkpoints").is_dir() { path.join("checkpoints") } else { path.to_owned() };
        let (found, refused) = checkpoint::load_newest_valid(&dir)?;
        for error in &refused {
            tracing::warn!(%error, "checkpoint refused");
        }
        let Some((_, checkpoint)) = found else {
            bail!("{} holds no readable checkpoint", dir.display());
        };
        return Ok(checkpoint.params);
    }
    Ok(checkpoint::load(path)?.params)
}

/// Evaluates `policies` on `seeds`, on `threads` threads (all cores when `None`), tracing to `trace` if given.
pub fn evaluate_on_pool(
    config: &ScenarioConfig,
    policies: &[NamedPolicy],
    seeds: &[u64],
    threads: Option<u16>,
    trace: Option<&Path>,
) -> Result<Vec<PolicySummary>> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = threads {
        pool = pool.num_threads(usize::from(threads));
    }
    let pool = pool.build().context("cannot start the worker threads")?;
    let mut trace = match trace {
        Some(path) => Some(BufWriter::new(
            File::create(path).with_context(|| format!("cannot create trace file {}", path.display()))?,
        )),
        None => None,
    };
    let summaries = pool.install(|| evaluate(config, policies, seeds, trace.as_mut().map(|t| t as &mut dyn Write)));
    let summaries = summaries.context("cannot write the trace")?;
    if let Some(mut trace) = trace {
        trace.flush().context("cannot write the trace")?;
    }
    Ok(summaries)
}

/// The scenario of `--config`, or the calibrated defaults without one.
pub fn scenario_or_default(path: Option<&Path>) -> Result<ScenarioConfig> {
    Ok(match path {
        Some(path) => ScenarioConfig::from_file(path)?,
        None => ScenarioConfig::default(),
    })
}

/// Writes policy summaries as pretty JSON or as the Table 1 layout.
pub fn write_summaries(out: &mut dyn Write, summaries: &[PolicySummary], json: bool) -> Result<()> {
    if json {
        serde_json::to_writer_pretty(&mut *out, summaries)?;
        writeln!(out)?;
    } else {
        write!(out, "{}", format_table(summaries))?;
    }
    Ok(())
}

/// Runs `learner eval`, writing the table or JSON to `out`.
pub fn run(args: &EvalArgs, out: &mut dyn Write) -> Result<()> {
    let config = scenario_or_default(args.config.as_deref())?;
    let weights = match &args.checkpoint {
        Some(path) => Some(Arc::new(load_weights(path)?)),
        None => None,
    };
    let policies = resolve_policies(&args.policy, weights)?;
    let last = args.seed.checked_add(args.episodes - 1).context("--seed + --episodes overflows u64")?;
    let seeds: Vec<u64> = (args.seed..=last).collect();
    let summaries = evaluate_on_pool(&config, &policies, &seeds, args.threads, args.trace.as_deref())?;

    write_summaries(out, &summaries, args.json)
}

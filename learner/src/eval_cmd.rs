//! `learner eval`: the baselines (and later learned policies) on shared episode seeds.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use vsn_common::ScenarioConfig;
use vsn_common::eval::{NamedPolicy, evaluate, format_table};
use vsn_common::policy::Baseline;

/// Options of `learner eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policies to run, comma-separated: random, random-no-stay, lawn-mower, greedy.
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
    /// Worker threads; all cores by default.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..))]
    pub threads: Option<u16>,
}

/// Resolves the policy names, refusing unknown ones by name.
pub fn resolve_policies(names: &[String]) -> Result<Vec<NamedPolicy>> {
    let mut policies = Vec::with_capacity(names.len());
    for name in names {
        let name = name.trim();
        let Some(baseline) = Baseline::from_name(name) else {
            let known: Vec<&str> = Baseline::ALL.iter().map(|b| b.name()).collect();
            bail!("unknown policy {name:?}; known policies: {}", known.join(", "));
        };
        if policies.iter().any(|p: &NamedPolicy| p.name == name) {
            bail!("policy {name:?} is listed twice");
        }
        policies.push(NamedPolicy { name: name.to_owned(), factory: Box::new(move || baseline.build()) });
    }
    if policies.is_empty() {
        bail!("no policy given");
    }
    Ok(policies)
}

/// Runs `learner eval`, writing the table or JSON to `out`.
pub fn run(args: &EvalArgs, out: &mut dyn Write) -> Result<()> {
    let config = match &args.config {
        Some(path) => ScenarioConfig::from_file(path)?,
        None => ScenarioConfig::default(),
    };
    let policies = resolve_policies(&args.policy)?;
    let last = args.seed.checked_add(args.episodes - 1).context("--seed + --episodes overflows u64")?;
    let seeds: Vec<u64> = (args.seed..=last).collect();

    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = args.threads {
        pool = pool.num_threads(usize::from(threads));
    }
    let pool = pool.build().context("cannot start the worker threads")?;

    let mut trace = match &args.trace {
        Some(path) => Some(BufWriter::new(
            File::create(path).with_context(|| format!("cannot create trace file {}", path.display()))?,
        )),
        None => None,
    };
    let summaries = pool.install(|| evaluate(&config, &policies, &seeds, trace.as_mut().map(|t| t as &mut dyn Write)));
    let summaries = summaries.context("cannot write the trace")?;
    if let Some(mut trace) = trace {
        trace.flush().context("cannot write the trace")?;
    }

    if args.json {
        serde_json::to_writer_pretty(&mut *out, &summaries)?;
        writeln!(out)?;
    } else {
        write!(out, "{}", format_table(&summaries))?;
    }
    Ok(())
}

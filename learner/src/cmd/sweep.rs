//! `learner sweep`: the paper's hyperparameter search (section 5): trials with a random learning rate, entropy
//! β and γ, each trained, ranked on one set of held-out seeds (`--select-seed`), and reported on another
//! (`--eval-seed`), so that the best trial's reported figure is not the maximum of noisy draws on the seeds that
//! chose it; the best checkpoint is kept.
//!
//! Trials run one after another on this machine (each uses every core). On a cluster, run each trial as its own
//! `learner serve` with its own actors and run dir, then `learner eval --checkpoint` each; see the README.

use std::io::Write;
use std::ops::RangeInclusive;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use vsn_common::a3c::PolicyPrior;
use vsn_common::eval::PolicySummary;

use super::learner_args::LearnerArgs;
use super::tables::{PolicyName, evaluate_on_pool, resolve_policies, seed_range};
use super::train::{self, TrainArgs};
use vsn_artifacts::checkpoint;

/// Options of `learner sweep`.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Trials to run.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..))]
    pub trials: u32,
    /// Minutes of training per trial.
    #[arg(long, conflicts_with = "updates")]
    pub minutes: Option<f64>,
    /// Updates of training per trial.
    #[arg(long)]
    pub updates: Option<u64>,
    /// Where the trials' run dirs, `sweep.json` and `best.safetensors` go.
    #[arg(long, default_value = "runs/sweep")]
    pub sweep_dir: PathBuf,
    /// Learning-rate range, drawn log-uniformly (the A3C paper's 1e-4 to 1e-2).
    #[arg(long, default_value = "1e-4..1e-2", value_parser = parse_range)]
    pub lr_range: RangeInclusive<f64>,
    /// Entropy β range, drawn log-uniformly.
    #[arg(long, default_value = "1e-3..1e-1", value_parser = parse_range)]
    pub entropy_beta_range: RangeInclusive<f64>,
    /// Discount γ range, drawn uniformly.
    #[arg(long, default_value = "0.9..0.99", value_parser = parse_range)]
    pub gamma_range: RangeInclusive<f64>,
    /// Seed of the draws.
    #[arg(long, default_value_t = 0)]
    pub sweep_seed: u64,
    /// Actor processes per trial; one per core by default.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub actors: Option<u32>,
    /// Episodes of each trial's evaluation, on each of the two seed sets.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub eval_episodes: u64,
    /// First seed of the set the trials are ranked on (the best is chosen here).
    #[arg(long, default_value_t = 100_001)]
    pub select_seed: u64,
    /// First seed of the set the trials are reported on (the README's held-out seeds by default); it must not
    /// overlap the selection set.
    #[arg(long, default_value_t = 1)]
    pub eval_seed: u64,
    /// The learner settings every trial shares (the drawn values override lr, β and γ).
    #[command(flatten)]
    pub learner: LearnerArgs,
}

/// `LOW..HIGH` with 0 < LOW ≤ HIGH.
fn parse_range(text: &str) -> Result<RangeInclusive<f64>, String> {
    let (low, high) = text.split_once("..").ok_or_else(|| format!("{text:?} is not LOW..HIGH, e.g. 1e-4..1e-2"))?;
    let parse = |v: &str| v.trim().parse::<f64>().map_err(|_| format!("{v:?} in {text:?} is not a number"));
    let (low, high) = (parse(low)?, parse(high)?);
    if !(low > 0.0 && low <= high && high.is_finite()) {
        return Err(format!("{text:?} must have 0 < LOW <= HIGH"));
    }
    Ok(low..=high)
}

fn log_uniform(rng: &mut Pcg64Mcg, range: &RangeInclusive<f64>) -> f64 {
    let (low, high) = (range.start().ln(), range.end().ln());
    (low + (high - low) * rng.random::<f64>()).exp()
}

/// One trial's settings and result.
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    /// Trial number, from 0.
    pub trial: u32,
    /// Learning rate.
    pub lr: f64,
    /// Entropy β.
    pub entropy_beta: f64,
    /// Discount γ.
    pub gamma: f64,
    /// Deterministic policy, % captured on the selection seeds (what the ranking uses).
    pub select_rl_deterministic_pct: f64,
    /// Deterministic policy, % captured on the report seeds.
    pub rl_deterministic_pct: f64,
    /// Stochastic policy, % captured on the report seeds.
    pub rl_stochastic_pct: f64,
    /// The trial's run dir.
    pub run_dir: PathBuf,
}

/// Runs `learner sweep`: trains and evaluates every trial, prints the ranked table, keeps the best checkpoint.
pub fn run(args: &SweepArgs, out: &mut dyn Write) -> Result<Vec<Trial>> {
    if args.minutes.is_none() && args.updates.is_none() {
        bail!("give --minutes or --updates (per trial)");
    }
    let select = seed_range(args.select_seed, args.eval_episodes, "--select-seed + --eval-episodes")?;
    let report = seed_range(args.eval_seed, args.eval_episodes, "--eval-seed + --eval-episodes")?;
    if select.first() <= report.last() && report.first() <= select.last() {
        bail!(
            "the selection seeds ({}..={}) and the report seeds ({}..={}) overlap: choose --select-seed and \
             --eval-seed further apart than --eval-episodes",
            select[0],
            select[select.len() - 1],
            report[0],
            report[report.len() - 1]
        );
    }
    let config = args.learner.run_config(&args.sweep_dir)?;
    let prior = PolicyPrior::of(&config.training);
    let scenario = config.scenario;
    std::fs::create_dir_all(&args.sweep_dir)
        .with_context(|| format!("cannot create sweep dir {}", args.sweep_dir.display()))?;
    let mut rng = Pcg64Mcg::seed_from_u64(args.sweep_seed);
    let mut trials = Vec::new();
    for trial in 0..args.trials {
        let lr = log_uniform(&mut rng, &args.lr_range);
        let entropy_beta = log_uniform(&mut rng, &args.entropy_beta_range);
        let gamma =
            args.gamma_range.start() + (args.gamma_range.end() - args.gamma_range.start()) * rng.random::<f64>();
        let mut learner = args.learner.clone();
        learner.training.lr = Some(lr);
        learner.training.entropy_beta = Some(entropy_beta);
        learner.training.gamma = Some(gamma);
        // A trial's run dir from an earlier sweep holds other hyperparameters' weights: never resume it.
        learner.fresh = true;
        let run_dir = args.sweep_dir.join(format!("trial-{trial}"));
        writeln!(
            out,
            "trial {trial}: lr {lr:.3e}, entropy β {entropy_beta:.3e}, γ {gamma:.4} → {}",
            run_dir.display()
        )?;
        let train = TrainArgs {
            run_dir: run_dir.clone(),
            minutes: args.minutes,
            updates: args.updates,
            actors: args.actors,
            learner,
            eval_episodes: args.eval_episodes,
            eval_seed: args.select_seed,
            actor_bin: None,
            json: false,
        };
        let selection = train::run(&train, &mut std::io::sink())
            .with_context(|| format!("trial {trial} failed (its logs are in {})", run_dir.display()))?;
        let newest = checkpoint::list(&run_dir.join("checkpoints"))?;
        let (_, trained) = newest.first().with_context(|| format!("trial {trial} left no checkpoint"))?;
        let params = Arc::new(checkpoint::load(trained)?.params);
        let policies = resolve_policies(&[PolicyName::RlDeterministic, PolicyName::RlStochastic], Some(params), prior)?;
        let reported = evaluate_on_pool(&scenario, &policies, &report, None, None)?;
        let pct = |summaries: &[PolicySummary], name: PolicyName| {
            summaries.iter().find(|s| s.policy == name.as_str()).map_or(f64::NAN, |s| s.mean_capture_pct)
        };
        let result = Trial {
            trial,
            lr,
            entropy_beta,
            gamma,
            select_rl_deterministic_pct: pct(&selection, PolicyName::RlDeterministic),
            rl_deterministic_pct: pct(&reported, PolicyName::RlDeterministic),
            rl_stochastic_pct: pct(&reported, PolicyName::RlStochastic),
            run_dir,
        };
        writeln!(
            out,
            "trial {trial}: rl-deterministic {:.2}% on the selection seeds; on the report seeds rl-deterministic \
             {:.2}%, rl-stochastic {:.2}%",
            result.select_rl_deterministic_pct, result.rl_deterministic_pct, result.rl_stochastic_pct
        )?;
        trials.push(result);
    }
    trials.sort_by(|a, b| b.select_rl_deterministic_pct.total_cmp(&a.select_rl_deterministic_pct));

    let best = &trials[0];
    let newest = checkpoint::list(&best.run_dir.join("checkpoints"))?;
    let (_, source) = newest.first().context("the best trial left no checkpoint")?;
    let kept = args.sweep_dir.join("best.safetensors");
    std::fs::copy(source, &kept).with_context(|| format!("cannot copy {} to {}", source.display(), kept.display()))?;
    let summary = args.sweep_dir.join("sweep.json");
    std::fs::write(&summary, serde_json::to_string_pretty(&trials)?)
        .with_context(|| format!("cannot write {}", summary.display()))?;

    writeln!(
        out,
        "trials ranked on seeds {}..={}, reported on seeds {}..={}",
        select[0],
        select[select.len() - 1],
        report[0],
        report[report.len() - 1]
    )?;
    writeln!(out, "rank  trial  lr          entropy β   γ       selection det.  rl-deterministic  rl-stochastic")?;
    for (rank, t) in trials.iter().enumerate() {
        writeln!(
            out,
            "{:>4}  {:>5}  {:<10.3e}  {:<10.3e}  {:<6.4}  {:>13.2}%  {:>15.2}%  {:>12.2}%",
            rank + 1,
            t.trial,
            t.lr,
            t.entropy_beta,
            t.gamma,
            t.select_rl_deterministic_pct,
            t.rl_deterministic_pct,
            t.rl_stochastic_pct
        )?;
    }
    writeln!(out, "best: trial {} → {}", best.trial, kept.display())?;
    Ok(trials)
}

//! What the commands that print policy tables share (`eval`, `replay`, `train`, `sweep`, …): the options of a
//! table of policies ([`PolicyTableArgs`]) and of a scenario ([`ScenarioArgs`]), flattened into each command's,
//! the `--versus` pairing, the seed ranges and the table or JSON output. The policies by name and their
//! evaluation are `vsn_common::registry`'s, re-exported here for the commands.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;

use super::learner_args::PriorArg;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::PolicyPrior;
use vsn_common::config::TrainingConfig;
use vsn_common::eval::{NamedPolicy, PolicySummary, format_table, pair_with};

pub use vsn_artifacts::checkpoint::{load_averaged_weights, load_weights, recorded_training};
pub use vsn_common::registry::{PolicyName, evaluate_on_pool, resolve_policies};

/// The policies a table compares and how it is printed (`eval`, `replay`).
#[derive(Debug, Args)]
pub struct PolicyTableArgs {
    /// Policies to run, comma-separated: random, random-no-stay, lawn-mower, greedy, planner (the oracle's
    /// assignment over the present alone), rl-deterministic, rl-stochastic (these two need --checkpoint), and
    /// oracle (a planner that sees the future: not a real policy).
    #[arg(long, value_delimiter = ',', default_value = "random,random-no-stay,lawn-mower,greedy")]
    pub policy: Vec<PolicyName>,
    /// A checkpoint file, or a run dir (its newest valid checkpoint), for the rl-* policies.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The rl-* policies' weights are the mean of the newest N valid checkpoints of --checkpoint's run dir
    /// (checkpoint averaging: a run's single checkpoints differ by more than an evaluation's interval); 1, the
    /// default, is the newest alone.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..), requires = "checkpoint")]
    pub average_last: u32,
    /// The rule the rl-* policies are tilted towards.
    #[command(flatten)]
    pub prior: PriorArgs,
    /// Adds a column with every other policy's paired difference from this one over the same episodes (the mean
    /// of the per-episode differences, with its 95% interval); it must be among --policy.
    #[arg(long)]
    pub versus: Option<PolicyName>,
    /// Prints the figures as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

impl PolicyTableArgs {
    /// The policies, the rl-* ones with the checkpoint's weights, and the position of `--versus` among them:
    /// everything refused here is refused before an episode runs.
    pub fn resolve(&self) -> Result<(Vec<NamedPolicy>, Option<usize>)> {
        let versus = versus_index(self.versus, &self.policy)?;
        let prior = match &self.checkpoint {
            Some(path) => self.prior.resolve(path)?,
            None => PolicyPrior::NONE,
        };
        let weights = match &self.checkpoint {
            Some(path) => {
                let (weights, versions) = load_averaged_weights(path, self.average_last as usize)?;
                if versions.len() > 1 {
                    tracing::info!(
                        newest = versions[0],
                        oldest = versions[versions.len() - 1],
                        checkpoints = versions.len(),
                        "the rl-* policies' weights are the mean of the newest checkpoints"
                    );
                }
                Some(Arc::new(weights))
            }
            None => None,
        };
        Ok((resolve_policies(&self.policy, weights, prior)?, versus))
    }

    /// Adds the paired differences from the `versus` position and writes the table or JSON to `out`.
    pub fn write(&self, out: &mut dyn Write, summaries: &mut [PolicySummary], versus: Option<usize>) -> Result<()> {
        add_versus(summaries, versus)?;
        write_summaries(out, summaries, self.json)
    }
}

/// The prior rule of a checkpoint's policy (`eval`, `replay`, `render`, `explain`): the one its run was trained
/// with unless given.
#[derive(Debug, Clone, Args)]
pub struct PriorArgs {
    /// The rule the rl-* policies are tilted towards (none, greedy or planner); by default the run's, from the
    /// config.toml of --checkpoint's run dir (or of the run dir a checkpoint file is in), else none.
    #[arg(long, value_enum, requires = "checkpoint")]
    pub prior: Option<PriorArg>,
    /// The tilt of the prior rule's action's logit; by default the run's, else 2.
    #[arg(long, requires = "checkpoint")]
    pub prior_weight: Option<f64>,
}

impl PriorArgs {
    /// The prior of the policy at `checkpoint`: the flags over what its run's config.toml recorded.
    pub fn resolve(&self, checkpoint: &Path) -> Result<PolicyPrior> {
        let mut training = TrainingConfig::default();
        if (self.prior.is_none() || self.prior_weight.is_none())
            && let Some(recorded) = recorded_training(checkpoint)?
        {
            training = recorded;
        }
        if let Some(prior) = self.prior {
            training.prior = prior.into();
        }
        if let Some(weight) = self.prior_weight {
            if !(weight >= 0.0 && weight.is_finite()) {
                bail!("--prior-weight {weight} is not a finite value of at least 0");
            }
            training.prior_weight = weight;
        }
        let prior = PolicyPrior::of(&training);
        if prior != PolicyPrior::NONE {
            tracing::info!(prior = ?prior.rule, weight = prior.weight, "the rl-* policies are tilted towards a rule");
        }
        Ok(prior)
    }
}

/// The scenario of `--config` and the first episode seed (`eval`, `replay`, `render`, `explain`).
#[derive(Debug, Args)]
pub struct ScenarioArgs {
    /// Scenario config (TOML); the calibrated defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The first episode seed (of the sensor draws, for `replay`).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl ScenarioArgs {
    /// The scenario of `--config`, or the calibrated defaults.
    pub fn scenario(&self) -> Result<ScenarioConfig> {
        scenario_or_default(self.config.as_deref())
    }
}

/// The position of the `--versus` policy among `policies`; refused before anything runs when it is not there.
pub fn versus_index(versus: Option<PolicyName>, policies: &[PolicyName]) -> Result<Option<usize>> {
    let Some(reference) = versus else { return Ok(None) };
    match policies.iter().position(|&p| p == reference) {
        Some(index) => Ok(Some(index)),
        None => {
            let listed: Vec<&str> = policies.iter().map(|p| p.as_str()).collect();
            bail!(
                "--versus {reference} is not among --policy ({}): a paired difference needs both run",
                listed.join(",")
            )
        }
    }
}

/// With a `--versus` position ([`versus_index`]), sets every other summary's paired difference from the one
/// there; `summaries` start with one per policy in `--policy` order (a row's label may differ from its flag name,
/// as the oracle's does).
pub fn add_versus(summaries: &mut [PolicySummary], reference: Option<usize>) -> Result<()> {
    if let Some(index) = reference {
        let label = summaries[index].policy.clone();
        pair_with(summaries, &label).context("--versus")?;
    }
    Ok(())
}

/// The episode seeds `first`, `first + 1`, … of `episodes` episodes; `flags` names the options in the error.
pub fn seed_range(first: u64, episodes: u64, flags: &str) -> Result<Vec<u64>> {
    let last = first.checked_add(episodes.saturating_sub(1)).with_context(|| format!("{flags} overflows u64"))?;
    Ok((first..=last).collect())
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

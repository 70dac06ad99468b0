//! What several commands share: the policy names and their controllers, weights from a checkpoint or run dir,
//! the scenario of `--config`, the parallel evaluation and the summary output.

use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use vsn_common::ScenarioConfig;
use vsn_common::a3c::NetworkPolicy;
use vsn_common::eval::{NamedPolicy, PolicyFactory, PolicySummary, evaluate, format_table, pair_with};
use vsn_common::oracle::Oracle;
use vsn_common::policy::Baseline;

use crate::checkpoint;

/// A policy as the command line and the tables name it: a baseline, or the learned policy taking its most
/// likely action (`rl-deterministic`) or sampling (`rl-stochastic`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyName {
    /// One of the paper's baselines or the greedy rule.
    Baseline(Baseline),
    /// The learned policy, most likely action.
    RlDeterministic,
    /// The learned policy, sampled actions.
    RlStochastic,
    /// The planner that sees the future (`vsn_common::oracle`): a reference, not a policy a camera could run.
    Oracle,
}

impl PolicyName {
    /// The policies of the paper's Table 1 and the greedy rule, learned ones first: what `learner train` reports.
    pub const TABLE_1: [PolicyName; 6] = [
        PolicyName::RlDeterministic,
        PolicyName::RlStochastic,
        PolicyName::Baseline(Baseline::Random),
        PolicyName::Baseline(Baseline::RandomNoStay),
        PolicyName::Baseline(Baseline::LawnMower),
        PolicyName::Baseline(Baseline::Greedy),
    ];

    /// The name, e.g. `lawn-mower` or `rl-deterministic`.
    pub fn as_str(self) -> &'static str {
        match self {
            PolicyName::Baseline(baseline) => baseline.name(),
            PolicyName::RlDeterministic => "rl-deterministic",
            PolicyName::RlStochastic => "rl-stochastic",
            PolicyName::Oracle => "oracle",
        }
    }
}

impl fmt::Display for PolicyName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A policy name this build does not know.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown policy {name:?}; known policies: {}", known_names())]
pub struct UnknownPolicy {
    /// The name given.
    pub name: String,
}

/// Every policy name, the baselines first.
fn known_names() -> String {
    let learned = [PolicyName::RlDeterministic, PolicyName::RlStochastic, PolicyName::Oracle].map(PolicyName::as_str);
    Baseline::ALL.map(Baseline::name).iter().chain(&learned).copied().collect::<Vec<_>>().join(", ")
}

impl FromStr for PolicyName {
    type Err = UnknownPolicy;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        let name = name.trim();
        match name {
            "rl-deterministic" => Ok(PolicyName::RlDeterministic),
            "rl-stochastic" => Ok(PolicyName::RlStochastic),
            "oracle" => Ok(PolicyName::Oracle),
            _ => Baseline::from_name(name).map(PolicyName::Baseline).ok_or(UnknownPolicy { name: name.to_owned() }),
        }
    }
}

/// The controllers of `names`, each listed once; the learned ones need `weights`.
pub fn resolve_policies(names: &[PolicyName], weights: Option<Arc<Vec<f32>>>) -> Result<Vec<NamedPolicy>> {
    let mut policies = Vec::with_capacity(names.len());
    for (index, &name) in names.iter().enumerate() {
        if names[..index].contains(&name) {
            bail!("policy {:?} is listed twice", name.as_str());
        }
        let mut label = name.as_str();
        let factory: PolicyFactory = match name {
            PolicyName::Baseline(baseline) => Box::new(move || baseline.build()),
            PolicyName::Oracle => {
                label = Oracle::LABEL;
                Box::new(|| Box::new(Oracle::default()))
            }
            PolicyName::RlDeterministic | PolicyName::RlStochastic => {
                let Some(weights) = weights.clone() else {
                    bail!("policy {:?} needs --checkpoint", name.as_str());
                };
                let deterministic = name == PolicyName::RlDeterministic;
                // Checked once here, so that the factory cannot fail.
                NetworkPolicy::new(&weights, deterministic)?;
                Box::new(move || Box::new(NetworkPolicy::new(&weights, deterministic).expect("weights checked")))
            }
        };
        policies.push(NamedPolicy { name: label.to_owned(), factory });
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
        let Some((_, checkpoint)) = checkpoint::load_newest_valid(&dir)?.logged().found else {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_ones_list_the_known() {
        for name in PolicyName::TABLE_1 {
            assert_eq!(name.as_str().parse::<PolicyName>(), Ok(name));
        }
        assert_eq!(" greedy ".parse(), Ok(PolicyName::Baseline(Baseline::Greedy)));
        let message = "wizard".parse::<PolicyName>().unwrap_err().to_string();
        assert!(message.contains("unknown policy \"wizard\"") && message.contains("lawn-mower"), "{message}");
    }

    #[test]
    fn duplicates_and_learned_policies_without_weights_are_refused() {
        let greedy = PolicyName::Baseline(Baseline::Greedy);
        let refusal = |names: &[PolicyName]| resolve_policies(names, None).err().expect("refused").to_string();
        assert!(refusal(&[greedy, greedy]).contains("listed twice"));
        let message = refusal(&[PolicyName::RlStochastic]);
        assert!(message.contains("needs --checkpoint"), "{message}");
        assert_eq!(resolve_policies(&[greedy], None).unwrap()[0].name, "greedy");
    }
}

//! The policies by name, as the command lines, the tables and the Python package call them: the baselines,
//! the learned policy (most likely action or sampled) and the oracle planner, each built into the
//! [`NamedPolicy`] that [`crate::eval`] runs; and [`evaluate_on_pool`], an evaluation on a thread pool of a given
//! size with an optional trace file.

use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use thiserror::Error;

use crate::ScenarioConfig;
use crate::a3c::{NetworkPolicy, PolicyPrior};
use crate::eval::{NamedPolicy, PolicyFactory, PolicySummary, evaluate};
use crate::model::LayoutMismatch;
use crate::oracle::{MixedTeacher, Oracle};
use crate::planner::Planner;
use crate::policy::Baseline;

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
    /// The planner that sees the future ([`crate::oracle`]): a reference, not a policy a camera could run.
    Oracle,
    /// The oracle's assignment over tracks predicted from the present alone ([`crate::planner`]): a hand-made
    /// policy a camera network could run.
    Planner,
    /// The mixed teacher ([`crate::oracle::MixedTeacher`]): the oracle's action where it waits for an arrival,
    /// the planner's elsewhere; sees the future, so a reference like the oracle (what its labels are worth).
    Mixed,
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
            PolicyName::Planner => "planner",
            PolicyName::Mixed => "mixed",
        }
    }

    /// Whether the policy is the learned one, so needs weights.
    pub fn is_learned(self) -> bool {
        matches!(self, PolicyName::RlDeterministic | PolicyName::RlStochastic)
    }
}

impl fmt::Display for PolicyName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A policy name this build does not know.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown policy {name:?}; known policies: {}", known_names())]
pub struct UnknownPolicy {
    /// The name given.
    pub name: String,
}

/// Every policy name, the baselines first.
fn known_names() -> String {
    let others = [
        PolicyName::Planner,
        PolicyName::RlDeterministic,
        PolicyName::RlStochastic,
        PolicyName::Oracle,
        PolicyName::Mixed,
    ]
    .map(PolicyName::as_str);
    Baseline::ALL.map(Baseline::name).iter().chain(&others).copied().collect::<Vec<_>>().join(", ")
}

impl FromStr for PolicyName {
    type Err = UnknownPolicy;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        let name = name.trim();
        match name {
            "rl-deterministic" => Ok(PolicyName::RlDeterministic),
            "rl-stochastic" => Ok(PolicyName::RlStochastic),
            "oracle" => Ok(PolicyName::Oracle),
            "planner" => Ok(PolicyName::Planner),
            "mixed" => Ok(PolicyName::Mixed),
            _ => Baseline::from_name(name).map(PolicyName::Baseline).ok_or(UnknownPolicy { name: name.to_owned() }),
        }
    }
}

/// Why a list of policies cannot be built or evaluated.
#[derive(Debug, Error)]
pub enum RegistryError {
    /// A name given twice.
    #[error("policy {0:?} is listed twice")]
    Twice(&'static str),
    /// A learned policy without weights.
    #[error("policy {0:?} needs --checkpoint")]
    NeedsWeights(&'static str),
    /// Weights of another layout.
    #[error("the weights do not fit the model: {0}")]
    Weights(#[from] LayoutMismatch),
    /// An empty list.
    #[error("no policy given")]
    Empty,
    /// The evaluation's worker threads.
    #[error("cannot start the worker threads: {0}")]
    Threads(#[from] rayon::ThreadPoolBuildError),
    /// The trace file.
    #[error("cannot write the trace file {path}: {source}")]
    Trace {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
}

/// The controllers of `names`, each listed once; the learned ones need `weights`, and act tilted towards
/// `prior`'s rule (the prior they were trained with; [`PolicyPrior::NONE`] for the network's own distribution).
pub fn resolve_policies(
    names: &[PolicyName],
    weights: Option<Arc<Vec<f32>>>,
    prior: PolicyPrior,
) -> Result<Vec<NamedPolicy>, RegistryError> {
    let mut policies = Vec::with_capacity(names.len());
    for (index, &name) in names.iter().enumerate() {
        if names[..index].contains(&name) {
            return Err(RegistryError::Twice(name.as_str()));
        }
        let mut label = name.as_str();
        let factory: PolicyFactory = match name {
            PolicyName::Baseline(baseline) => Box::new(move || baseline.build()),
            PolicyName::Oracle => {
                label = Oracle::LABEL;
                Box::new(|| Box::new(Oracle::default()))
            }
            PolicyName::Planner => Box::new(|| Box::new(Planner::default())),
            PolicyName::Mixed => {
                label = MixedTeacher::LABEL;
                Box::new(|| Box::new(MixedTeacher::default()))
            }
            PolicyName::RlDeterministic | PolicyName::RlStochastic => {
                let Some(weights) = weights.clone() else {
                    return Err(RegistryError::NeedsWeights(name.as_str()));
                };
                let deterministic = name == PolicyName::RlDeterministic;
                // Checked once here, so that the factory cannot fail.
                NetworkPolicy::new(&weights, deterministic)?;
                Box::new(move || {
                    Box::new(NetworkPolicy::new(&weights, deterministic).expect("weights checked").with_prior(prior))
                })
            }
        };
        policies.push(NamedPolicy { name: label.to_owned(), factory });
    }
    if policies.is_empty() {
        return Err(RegistryError::Empty);
    }
    Ok(policies)
}

/// Evaluates `policies` on `seeds`, on `threads` threads (all cores when `None`), tracing to `trace` if given.
pub fn evaluate_on_pool(
    config: &ScenarioConfig,
    policies: &[NamedPolicy],
    seeds: &[u64],
    threads: Option<u16>,
    trace: Option<&Path>,
) -> Result<Vec<PolicySummary>, RegistryError> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = threads {
        pool = pool.num_threads(usize::from(threads));
    }
    let pool = pool.build()?;
    let Some(path) = trace else {
        // Without a trace nothing is written, so nothing can fail.
        return Ok(pool.install(|| evaluate(config, policies, seeds, None)).expect("no trace to write"));
    };
    let failed = |source: std::io::Error| RegistryError::Trace { path: path.to_owned(), source };
    let mut out = BufWriter::new(File::create(path).map_err(failed)?);
    let summaries = pool.install(|| evaluate(config, policies, seeds, Some(&mut out))).map_err(failed)?;
    out.flush().map_err(failed)?;
    Ok(summaries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_ones_list_the_known() {
        for name in PolicyName::TABLE_1.into_iter().chain([PolicyName::Oracle, PolicyName::Planner, PolicyName::Mixed])
        {
            assert_eq!(name.as_str().parse::<PolicyName>(), Ok(name));
        }
        assert_eq!(" greedy ".parse(), Ok(PolicyName::Baseline(Baseline::Greedy)));
        let message = "wizard".parse::<PolicyName>().unwrap_err().to_string();
        assert!(message.contains("unknown policy \"wizard\"") && message.contains("lawn-mower"), "{message}");
        assert!(message.contains("mixed"), "{message}");
    }

    #[test]
    fn duplicates_and_learned_policies_without_weights_are_refused() {
        let greedy = PolicyName::Baseline(Baseline::Greedy);
        let refusal =
            |names: &[PolicyName]| resolve_policies(names, None, PolicyPrior::NONE).err().expect("refused").to_string();
        assert!(refusal(&[greedy, greedy]).contains("listed twice"));
        let message = refusal(&[PolicyName::RlStochastic]);
        assert!(message.contains("needs --checkpoint"), "{message}");
        assert_eq!(resolve_policies(&[greedy], None, PolicyPrior::NONE).unwrap()[0].name, "greedy");
        assert!(matches!(resolve_policies(&[], None, PolicyPrior::NONE), Err(RegistryError::Empty)));
    }
}

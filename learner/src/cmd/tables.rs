//! What the commands that print policy tables share (`eval`, `replay`, `train`, `sweep`, …): the `--versus`
//! pairing, the seed ranges, the scenario of `--config` and the table or JSON output. The policies by name and
//! their evaluation are `vsn_common::registry`'s, re-exported here for the commands.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};
use vsn_common::ScenarioConfig;
use vsn_common::eval::{PolicySummary, format_table, pair_with};

pub use vsn_artifacts::checkpoint::load_weights;
pub use vsn_common::registry::{PolicyName, evaluate_on_pool, resolve_policies};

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

//! Evaluation: run policies over the same episode seeds, in parallel, and summarise as the paper's Table 1.
//!
//! The metric of an episode is objects captured divided by objects that appeared. A policy's figure is the mean
//! of that ratio over episodes, with a 95% interval from the normal approximation (1.96 standard errors), beside
//! the pooled ratio (all captures over all appearances).

use std::io::Write;

use rayon::prelude::*;
use serde::Serialize;

use crate::config::ScenarioConfig;
use crate::policy::Policy;
use crate::sim::{Action, Episode, TickReport};

/// Builds a fresh controller for one episode; shared by the worker threads.
pub type PolicyFactory = Box<dyn Fn() -> Box<dyn Policy> + Send + Sync>;

/// A policy to evaluate, by name.
pub struct NamedPolicy {
    /// Name in tables and traces.
    pub name: String,
    /// Makes one controller per episode.
    pub factory: PolicyFactory,
}

/// What one episode scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EpisodeOutcome {
    /// The episode seed.
    pub seed: u64,
    /// Objects captured.
    pub captured: u32,
    /// Objects that appeared.
    pub appeared: u32,
}

impl EpisodeOutcome {
    /// Captured over appeared; `None` for an episode in which nothing appeared.
    pub fn ratio(&self) -> Option<f64> {
        (self.appeared > 0).then(|| f64::from(self.captured) / f64::from(self.appeared))
    }
}

/// One policy's row of the table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicySummary {
    /// The policy's name.
    pub policy: String,
    /// Episodes run.
    pub episodes: usize,
    /// Mean per-episode capture ratio, in percent (episodes where nothing appeared are left out).
    pub mean_capture_pct: f64,
    /// Half-width of the 95% interval of the mean, in percentage points.
    pub ci95_pct: f64,
    /// Captures over all episodes.
    pub captured: u64,
    /// Appearances over all episodes.
    pub appeared: u64,
    /// All captures over all appearances, in percent.
    pub pooled_capture_pct: f64,
}

impl PolicySummary {
    /// Summarises a policy's episodes.
    pub fn from_outcomes(policy: &str, outcomes: &[EpisodeOutcome]) -> Self {
        let ratios: Vec<f64> = outcomes.iter().filter_map(EpisodeOutcome::ratio).collect();
        let n = ratios.len() as f64;
        let mean = if ratios.is_empty() { 0.0 } else { ratios.iter().sum::<f64>() / n };
        let half_width = if ratios.len() > 1 {
            let variance = ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
            1.96 * (variance / n).sqrt()
        } else {
            0.0
        };
        let captured: u64 = outcomes.iter().map(|o| u64::from(o.captured)).sum();
        let appeared: u64 = outcomes.iter().map(|o| u64::from(o.appeared)).sum();
        Self {
            policy: policy.to_owned(),
            episodes: outcomes.len(),
            mean_capture_pct: 100.0 * mean,
            ci95_pct: 100.0 * half_width,
            captured,
            appeared,
            pooled_capture_pct: if appeared == 0 { 0.0 } else { 100.0 * captured as f64 / appeared as f64 },
        }
    }
}

/// The seed a policy's own randomness gets in an episode: mixed so that it shares no stream with the scene's.
pub fn policy_seed(episode_seed: u64) -> u64 {
    // SplitMix64's finaliser.
    let mut z = episode_seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Runs one episode to its end under `policy`, calling `on_tick` after every tick.
pub fn run_episode(
    config: &ScenarioConfig,
    seed: u64,
    policy: &mut dyn Policy,
    mut on_tick: impl FnMut(&Episode, TickReport),
) -> EpisodeOutcome {
    let mut episode = Episode::new(config, seed);
    policy.begin_episode(&episode, policy_seed(seed));
    let mut actions = vec![Action::Stay; episode.sensors().len()];
    while !episode.is_done() {
        policy.act(&episode, &mut actions);
        episode.step_observed(&actions, &mut on_tick);
    }
    EpisodeOutcome { seed, captured: episode.captured(), appeared: episode.appeared() }
}

/// One line of a trace file: the scene after one tick.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraceLine<'a> {
    /// The episode seed.
    pub episode: u64,
    /// The policy in control.
    pub policy: &'a str,
    /// Tick index, from 0.
    pub tick: u64,
    /// Agent step index, from 0.
    pub agent_step: u32,
    /// Sensor views as `[x0, y0, x1, y1]`.
    pub sensors: Vec<[f64; 4]>,
    /// Objects in the scene after the tick's movement.
    pub objects: Vec<TraceObject>,
    /// First captures in this tick.
    pub reward: u32,
}

/// An object in a trace line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceObject {
    /// Object id within the episode.
    pub id: u32,
    /// Box as `[x0, y0, x1, y1]`.
    #[serde(rename = "box")]
    pub bbox: [f64; 4],
    /// Captured at or before this tick.
    pub captured: bool,
}

impl<'a> TraceLine<'a> {
    /// The trace line for the scene as `report`'s tick left it.
    pub fn new(episode: &Episode, policy: &'a str, report: TickReport) -> Self {
        Self {
            episode: episode.seed(),
            policy,
            tick: report.tick,
            agent_step: report.agent_step,
            sensors: episode.sensors().iter().map(|s| s.view.corners()).collect(),
            objects: episode
                .present_objects()
                .map(|o| TraceObject { id: o.id, bbox: o.bbox.corners(), captured: o.captured })
                .collect(),
            reward: report.reward,
        }
    }
}

/// Runs every policy on every seed, in parallel on rayon's pool, and returns one summary per policy in the order
/// given. With `trace`, writes every tick of every episode as JSON Lines, ordered by policy, then seed, then tick.
pub fn evaluate(
    config: &ScenarioConfig,
    policies: &[NamedPolicy],
    seeds: &[u64],
    mut trace: Option<&mut dyn Write>,
) -> std::io::Result<Vec<PolicySummary>> {
    let tracing = trace.is_some();
    let mut summaries = Vec::with_capacity(policies.len());
    for policy in policies {
        let mut outcomes = Vec::with_capacity(seeds.len());
        // Without a trace, one parallel pass; with one, chunks, so that trace buffers stay small and the file is
        // written in order.
        let chunk = if tracing { 4 * rayon::current_num_threads() } else { seeds.len().max(1) };
        for seeds in seeds.chunks(chunk) {
            let results: Vec<(EpisodeOutcome, Vec<u8>)> = seeds
                .par_iter()
                .map(|&seed| {
                    let mut controller = (policy.factory)();
                    let mut lines = Vec::new();
                    let outcome = run_episode(config, seed, controller.as_mut(), |episode, report| {
                        if tracing {
                            serde_json::to_writer(&mut lines, &TraceLine::new(episode, &policy.name, report))
                                .expect("trace lines serialise");
                            lines.push(b'\n');
                        }
                    });
                    (outcome, lines)
                })
                .collect();
            for (outcome, lines) in results {
                if let Some(out) = trace.as_mut() {
                    out.write_all(&lines)?;
                }
                outcomes.push(outcome);
            }
        }
        summaries.push(PolicySummary::from_outcomes(&policy.name, &outcomes));
    }
    Ok(summaries)
}

/// The summaries in the layout of the paper's Table 1.
pub fn format_table(summaries: &[PolicySummary]) -> String {
    let width = summaries.iter().map(|s| s.policy.len()).max().unwrap_or(0).max("policy".len());
    let mut table =
        format!("{:<width$}  {:>16}  {:>17}  {:>8}\n", "policy", "% captured", "captured/appeared", "episodes");
    for s in summaries {
        let pct = format!("{:.2} ± {:.2}", s.mean_capture_pct, s.ci95_pct);
        let ratio = format!("{}/{}", s.captured, s.appeared);
        table.push_str(&format!("{:<width$}  {:>16}  {:>17}  {:>8}\n", s.policy, pct, ratio, s.episodes));
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_of_known_ratios() {
        let outcomes = [
            EpisodeOutcome { seed: 0, captured: 1, appeared: 2 },
            EpisodeOutcome { seed: 1, captured: 3, appeared: 4 },
            EpisodeOutcome { seed: 2, captured: 0, appeared: 0 },
        ];
        let summary = PolicySummary::from_outcomes("p", &outcomes);
        assert_eq!(summary.episodes, 3);
        assert!((summary.mean_capture_pct - 62.5).abs() < 1e-9);
        // Sample sd of {0.5, 0.75} is 0.1768; 1.96 · 0.1768 / √2 = 0.245.
        assert!((summary.ci95_pct - 24.5).abs() < 0.01, "{}", summary.ci95_pct);
        assert!((summary.pooled_capture_pct - 66.666).abs() < 0.01);
    }
}

//! Evaluation: run policies over the same episode seeds, in parallel, and summarise as the paper's Table 1.
//!
//! The metric of an episode is objects captured divided by objects that appeared. A policy's figure is the mean
//! of that ratio over episodes, with a 95% interval from the normal approximation (1.96 standard errors), beside
//! the pooled ratio (all captures over all appearances). Two policies run on the same seeds can also be compared
//! pair by pair ([`PairedDifference`]): the mean of their per-episode differences, whose interval leaves out the
//! spread between episodes that both policies share.

use std::io::Write;

use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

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
    /// This policy against a reference run on the same episodes, when one was asked for ([`pair_with`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub versus: Option<PairedDifference>,
    /// Every episode's outcome, in the order run (not serialised: the trace has them).
    #[serde(skip)]
    pub outcomes: Vec<EpisodeOutcome>,
}

/// A policy's lead over a reference policy on the same episodes: the mean, over episodes where something
/// appeared, of the difference of the two capture ratios, with the 95% interval of that mean. Where both
/// policies find the same episodes easy or hard, this interval is much narrower than the two policies' own.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedDifference {
    /// The reference policy's name.
    pub reference: String,
    /// Episodes paired (those where something appeared).
    pub episodes: usize,
    /// Mean of (this policy's ratio − the reference's), in percentage points.
    pub mean_pct: f64,
    /// Half-width of its 95% interval, in percentage points.
    pub ci95_pct: f64,
}

/// Why two summaries cannot be paired.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum PairingError {
    /// The reference is not among the policies run.
    #[error("the reference policy {reference:?} is not among those run ({})", .run.join(", "))]
    UnknownReference {
        /// The name asked for.
        reference: String,
        /// The policies run.
        run: Vec<String>,
    },
    /// The two were run on other episodes (seeds, or objects that appeared, differ).
    #[error("{policy} and {reference} were not run on the same episodes (episode {index} differs)")]
    OtherEpisodes {
        /// The policy compared.
        policy: String,
        /// The reference.
        reference: String,
        /// The first episode, by position, that differs.
        index: usize,
    },
}

/// The mean of `values` and the half-width of its 95% interval (normal approximation; 0 for fewer than two).
fn mean_and_half_width(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = if values.is_empty() { 0.0 } else { values.iter().sum::<f64>() / n };
    let half_width = if values.len() > 1 {
        let variance = values.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
        1.96 * (variance / n).sqrt()
    } else {
        0.0
    };
    (mean, half_width)
}

/// Sets [`PolicySummary::versus`] of every summary but `reference`'s to its paired difference from it.
pub fn pair_with(summaries: &mut [PolicySummary], reference: &str) -> Result<(), PairingError> {
    let reference =
        summaries.iter().find(|s| s.policy == reference).cloned().ok_or_else(|| PairingError::UnknownReference {
            reference: reference.to_owned(),
            run: summaries.iter().map(|s| s.policy.clone()).collect(),
        })?;
    for summary in summaries.iter_mut().filter(|s| s.policy != reference.policy) {
        summary.versus = Some(summary.paired_with(&reference)?);
    }
    Ok(())
}

impl PolicySummary {
    /// Summarises a policy's episodes.
    pub fn from_outcomes(policy: &str, outcomes: &[EpisodeOutcome]) -> Self {
        let ratios: Vec<f64> = outcomes.iter().filter_map(EpisodeOutcome::ratio).collect();
        let (mean, half_width) = mean_and_half_width(&ratios);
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
            versus: None,
            outcomes: outcomes.to_vec(),
        }
    }

    /// This policy's paired difference from `reference`, episode by episode; both must have run the same
    /// episodes (the same seeds, in the same order, with the same objects appearing).
    pub fn paired_with(&self, reference: &PolicySummary) -> Result<PairedDifference, PairingError> {
        let other = |index| PairingError::OtherEpisodes {
            policy: self.policy.clone(),
            reference: reference.policy.clone(),
            index,
        };
        if self.outcomes.len() != reference.outcomes.len() {
            return Err(other(self.outcomes.len().min(reference.outcomes.len())));
        }
        let mut differences = Vec::with_capacity(self.outcomes.len());
        for (index, (mine, theirs)) in self.outcomes.iter().zip(&reference.outcomes).enumerate() {
            if (mine.seed, mine.appeared) != (theirs.seed, theirs.appeared) {
                return Err(other(index));
            }
            if let (Some(a), Some(b)) = (mine.ratio(), theirs.ratio()) {
                differences.push(a - b);
            }
        }
        let (mean, half_width) = mean_and_half_width(&differences);
        Ok(PairedDifference {
            reference: reference.policy.clone(),
            episodes: differences.len(),
            mean_pct: 100.0 * mean,
            ci95_pct: 100.0 * half_width,
        })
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

/// The summaries in the layout of the paper's Table 1, with a column of paired differences when any summary has
/// one (the reference's own cell is `—`).
pub fn format_table(summaries: &[PolicySummary]) -> String {
    let width = summaries.iter().map(|s| s.policy.len()).max().unwrap_or(0).max("policy".len());
    let paired = summaries.iter().find_map(|s| s.versus.as_ref()).map(|v| format!("vs {}", v.reference));
    let mut table =
        format!("{:<width$}  {:>16}  {:>17}  {:>8}", "policy", "% captured", "captured/appeared", "episodes");
    if let Some(header) = &paired {
        table.push_str(&format!("  {header:>16}"));
    }
    table.push('\n');
    for s in summaries {
        let pct = format!("{:.2} ± {:.2}", s.mean_capture_pct, s.ci95_pct);
        let ratio = format!("{}/{}", s.captured, s.appeared);
        table.push_str(&format!("{:<width$}  {:>16}  {:>17}  {:>8}", s.policy, pct, ratio, s.episodes));
        if paired.is_some() {
            let cell =
                s.versus.as_ref().map_or("—".to_owned(), |v| format!("{:+.2} ± {:.2}", v.mean_pct, v.ci95_pct));
            table.push_str(&format!("  {cell:>16}"));
        }
        table.push('\n');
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

    fn outcome(seed: u64, captured: u32, appeared: u32) -> EpisodeOutcome {
        EpisodeOutcome { seed, captured, appeared }
    }

    #[test]
    fn paired_difference_of_known_episodes() {
        let reference = PolicySummary::from_outcomes("b", &[outcome(0, 1, 2), outcome(1, 2, 4), outcome(2, 0, 0)]);
        let policy = PolicySummary::from_outcomes("a", &[outcome(0, 2, 2), outcome(1, 3, 4), outcome(2, 0, 0)]);
        let paired = policy.paired_with(&reference).unwrap();
        // Differences 0.5 and 0.25: mean 37.5 points, sd 0.1768, 1.96 · 0.1768 / √2 = 24.5 points.
        assert_eq!((paired.reference.as_str(), paired.episodes), ("b", 2));
        assert!((paired.mean_pct - 37.5).abs() < 1e-9, "{paired:?}");
        assert!((paired.ci95_pct - 24.5).abs() < 0.01, "{paired:?}");
        let mut summaries = vec![policy, reference];
        pair_with(&mut summaries, "b").unwrap();
        assert!(summaries[0].versus.is_some() && summaries[1].versus.is_none());
        let table = format_table(&summaries);
        assert!(table.lines().next().unwrap().ends_with("vs b"), "{table}");
        assert!(table.contains("+37.50 ± 24.50") && table.lines().nth(2).unwrap().ends_with('—'), "{table}");
    }

    #[test]
    fn other_episodes_and_unknown_references_are_refused() {
        let reference = PolicySummary::from_outcomes("b", &[outcome(0, 1, 2), outcome(1, 2, 4)]);
        let shifted = PolicySummary::from_outcomes("a", &[outcome(0, 1, 2), outcome(2, 2, 4)]);
        let shorter = PolicySummary::from_outcomes("a", &[outcome(0, 1, 2)]);
        let other = |index| PairingError::OtherEpisodes { policy: "a".into(), reference: "b".into(), index };
        assert_eq!(shifted.paired_with(&reference), Err(other(1)));
        assert_eq!(shorter.paired_with(&reference), Err(other(1)));
        let message = pair_with(&mut [reference], "greedy").unwrap_err().to_string();
        assert!(message.contains("\"greedy\" is not among those run (b)"), "{message}");
    }

    proptest::proptest! {
        /// On the same episodes the mean paired difference is the difference of the means, a policy against
        /// itself is 0 ± 0, and swapping the two negates the mean and keeps the interval.
        #[test]
        fn paired_differences_agree_with_the_two_means(
            episodes in proptest::collection::vec((0u32..20, 0u32..20, 0u32..20), 1..40),
        ) {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for (seed, &(x, y, extra)) in episodes.iter().enumerate() {
                let appeared = x.max(y) + extra % 3;
                a.push(outcome(seed as u64, x.min(appeared), appeared));
                b.push(outcome(seed as u64, y.min(appeared), appeared));
            }
            let (a, b) = (PolicySummary::from_outcomes("a", &a), PolicySummary::from_outcomes("b", &b));
            let ab = a.paired_with(&b).unwrap();
            let ba = b.paired_with(&a).unwrap();
            proptest::prop_assert!((ab.mean_pct - (a.mean_capture_pct - b.mean_capture_pct)).abs() < 1e-9);
            proptest::prop_assert!((ab.mean_pct + ba.mean_pct).abs() < 1e-9 && (ab.ci95_pct - ba.ci95_pct).abs() < 1e-9);
            let same = a.paired_with(&a).unwrap();
            proptest::prop_assert_eq!((same.mean_pct, same.ci95_pct), (0.0, 0.0));
        }
    }
}

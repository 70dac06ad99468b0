//! `learner explain`: relation contributions of a learned policy (the paper's section 5, Fig. 4), as numbers.

use std::io::Write;
use std::ops::Range;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use vsn_artifacts::draw::{self, Canvas, GifWriter};
use vsn_common::explain::{StepExplanation, explain_episode, explain_played};
use vsn_common::replay::ReplaySettings;
use vsn_common::sim::Aabb;

use super::replay::{TrackFormat, load_tracks};
use super::tables::{PriorArgs, ScenarioArgs};

/// Options of `learner explain`.
#[derive(Debug, Args)]
pub struct ExplainArgs {
    /// A checkpoint file, or a run dir (its newest valid checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The scenario and the episode's seed.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// The rule the policy is tilted towards while it plays the episode.
    #[command(flatten)]
    pub prior: PriorArgs,
    /// Agent steps to explain, `FIRST..END` (END excluded), e.g. 10..20.
    #[arg(long, default_value = "10..20", value_parser = parse_steps)]
    pub steps: Range<u32>,
    /// The sensor whose relations are explained.
    #[arg(long, default_value_t = 0)]
    pub sensor: usize,
    /// Sample the actions instead of taking the most likely one.
    #[arg(long)]
    pub stochastic: bool,
    /// Prints every relation's contribution as JSON (one object a step, in an array).
    #[arg(long)]
    pub json: bool,
    /// Draws the steps as an animated GIF: relations as lines, green positive and red negative, width by
    /// magnitude; the explained sensor cyan, the others blue; uncaptured objects black, captured ones hidden.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Side of the scene in pixels, for --out.
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u32).range(64..=4096))]
    pub size: u32,
    /// Explains the policy over real tracker output (the MOTChallenge files `replay` reads) instead of a simulated
    /// episode: the objects follow the tracks, sensors are drawn from the scenario with `--seed` and scaled as
    /// `replay` scales them.
    #[arg(long)]
    pub tracks: Option<PathBuf>,
    /// Frame size of `--tracks` in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480", value_parser = super::replay::parse_frame_size, requires = "tracks")]
    pub frame_size: (f64, f64),
}

/// Parses `FIRST..END` with FIRST < END.
fn parse_steps(text: &str) -> Result<Range<u32>, String> {
    let (first, end) = text.split_once("..").ok_or_else(|| format!("{text:?} is not FIRST..END, e.g. 10..20"))?;
    let first: u32 = first.trim().parse().map_err(|_| format!("{first:?} in {text:?} is not a step number"))?;
    let end: u32 = end.trim().parse().map_err(|_| format!("{end:?} in {text:?} is not a step number"))?;
    if first >= end {
        return Err(format!("{text:?} holds no step: FIRST must be below END"));
    }
    Ok(first..end)
}

/// Runs `learner explain`.
pub fn run(args: &ExplainArgs, out: &mut dyn Write) -> Result<()> {
    let config = args.scenario.scenario()?;
    let weights = super::tables::load_weights(&args.checkpoint)?;
    let policy = (!args.stochastic, args.prior.resolve(&args.checkpoint)?);
    let explained = match &args.tracks {
        None => explain_episode(&weights, &config, args.scenario.seed, args.steps.clone(), args.sensor, policy),
        Some(path) => {
            let (tracks, _) = load_tracks(path, TrackFormat::Mot, args.frame_size, 10)?;
            let settings = ReplaySettings { scenario: config, ticks_per_step: 1, view_scale: None };
            let episode = tracks.episode(&settings, args.scenario.seed);
            explain_played(&weights, episode, args.steps.clone(), args.sensor, policy)
        }
    }
    .context("cannot explain the episode")?;
    if explained.is_empty() {
        bail!("episode {} ends before step {}", args.scenario.seed, args.steps.start);
    }
    if let Some(path) = &args.out {
        let mut gif = GifWriter::create(path, Canvas::new(args.size).dimensions(), 50)?;
        for step in &explained {
            gif.push(&draw_step(step, args.size))?;
        }
    }
    if args.json {
        serde_json::to_writer_pretty(&mut *out, &explained)?;
        writeln!(out)?;
    } else {
        for step in &explained {
            write_summary(step, out)?;
        }
    }
    Ok(())
}

/// One step as the paper's Fig. 4 draws it.
fn draw_step(step: &StepExplanation, size: u32) -> Canvas {
    let mut canvas = Canvas::new(size);
    let corners = |c: &[f64; 4]| Aabb { x0: c[0], y0: c[1], x1: c[2], y1: c[3] };
    for (index, view) in step.sensor_views.iter().enumerate() {
        let colour = if index == step.sensor { draw::CYAN } else { draw::BLUE };
        canvas.draw_box(&corners(view), None, Some(colour));
    }
    for object in &step.object_boxes {
        canvas.draw_box(&corners(object), Some(draw::BLACK), None);
    }
    let largest = step.relations.iter().map(|r| r.contribution.abs()).fold(0.0f32, f32::max);
    if largest > 0.0 {
        for relation in &step.relations {
            let share = relation.contribution.abs() / largest;
            if share < 0.05 {
                continue; // too faint to see; keeps the picture readable
            }
            let colour = if relation.contribution > 0.0 { draw::GREEN } else { draw::RED };
            canvas.draw_line(relation.from_centre, relation.to_centre, colour, 1 + (share * 4.0).round() as u32);
        }
    }
    canvas.caption(&format!("step {:>3}  sensor {}  action {}", step.step, step.sensor, step.action));
    canvas
}

/// One line a step: the action, and the three relations that contribute most either way.
fn write_summary(step: &StepExplanation, out: &mut dyn Write) -> Result<()> {
    let mut ranked: Vec<_> = step.relations.iter().collect();
    ranked.sort_by(|a, b| b.contribution.abs().total_cmp(&a.contribution.abs()));
    let top: Vec<String> =
        ranked.iter().take(3).map(|r| format!("{:?}→{:?} {:+.3e}", r.from, r.to, r.contribution)).collect();
    writeln!(
        out,
        "step {:>3} sensor {} {:<5} {} relations; strongest: {}",
        step.step,
        step.sensor,
        step.action,
        step.relations.len(),
        top.join(", ")
    )?;
    Ok(())
}

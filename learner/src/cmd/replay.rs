//! `learner replay`: real tracker output (MOTChallenge format) as the overview camera; policies control simulated
//! sensors over the tracked objects (the paper's section 5, Fig. 5). The mapping is in `vsn_common::replay`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use vsn_common::eval::{EpisodeOutcome, PolicySummary, policy_seed};
use vsn_common::replay::{ReplaySettings, Tracks, build_tracks, parse_mot};
use vsn_common::sim::Action;

use super::tables::{PolicyTableArgs, ScenarioArgs, seed_range};
use vsn_artifacts::draw::{Canvas, GifWriter};

/// Tracker file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TrackFormat {
    /// MOTChallenge: `frame,id,x,y,w,h,conf,…`, pixels, frames from 1.
    Mot,
}

/// Options of `learner replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The tracker output file.
    #[arg(long)]
    pub tracks: PathBuf,
    /// Its format.
    #[arg(long, value_enum, default_value = "mot")]
    pub format: TrackFormat,
    /// Frame size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480", value_parser = parse_frame_size)]
    pub frame_size: (f64, f64),
    /// The policies and how the table is printed.
    #[command(flatten)]
    pub table: PolicyTableArgs,
    /// The scenario of the sensors (count, view sizes, speeds) and the first seed of their draws.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Episodes per policy: the same tracks, with sensors drawn from seeds SEED, SEED+1, ….
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Frames per agent step.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub ticks_per_step: u32,
    /// Frames an id may go unseen before it counts as a new object when it comes back (at most 1,000).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(..=i64::from(vsn_common::replay::MAX_GAP)))]
    pub max_gap: u32,
    /// Factor for the drawn view sizes and sensor speeds; by default the mean view side is twice the median
    /// tracked box side.
    #[arg(long)]
    pub view_scale: Option<f64>,
    /// Draws the first policy's first episode over the tracks as an animated GIF (one frame an agent step).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_frame_size(text: &str) -> Result<(f64, f64), String> {
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT, e.g. 640x480"))?;
    let parse = |v: &str| v.trim().parse::<f64>().ok().filter(|v| *v > 0.0 && v.is_finite());
    match (parse(w), parse(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!("{text:?}: width and height must be positive numbers")),
    }
}

/// Reads a tracker file of `format` into tracks (what `replay`, `fit` and `explain --tracks` share); returns them
/// with the number of detections read. Errors name the file, and a malformed line its number.
pub fn load_tracks(
    path: &std::path::Path,
    format: TrackFormat,
    (frame_width, frame_height): (f64, f64),
    max_gap: u32,
) -> Result<(Tracks, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read tracker output {}", path.display()))?;
    let TrackFormat::Mot = format;
    let detections = parse_mot(&text).with_context(|| format!("{}", path.display()))?;
    let tracks = build_tracks(&detections, frame_width, frame_height, max_gap)?;
    Ok((tracks, detections.len()))
}

/// Runs `learner replay`; returns one summary a policy.
pub fn run(args: &ReplayArgs, out: &mut dyn Write) -> Result<Vec<PolicySummary>> {
    let (policies, versus) = args.table.resolve()?;
    let scenario = args.scenario.scenario()?;
    let (tracks, detections) = load_tracks(&args.tracks, args.format, args.frame_size, args.max_gap)?;
    tracing::info!(
        detections,
        objects = tracks.tracks.len(),
        frames = tracks.ticks,
        view_scale = args.view_scale.unwrap_or_else(|| tracks.view_scale(&scenario)),
        "tracks loaded"
    );
    if let Some(scale) = args.view_scale {
        anyhow::ensure!(scale > 0.0 && scale.is_finite(), "--view-scale must be a positive number, got {scale}");
    }
    let settings = ReplaySettings { scenario, ticks_per_step: args.ticks_per_step, view_scale: args.view_scale };
    let seeds = seed_range(args.scenario.seed, args.episodes, "--seed + --episodes")?;
    let mut summaries = Vec::new();
    let mut overlay = match &args.out {
        Some(path) => Some(GifWriter::create(path, Canvas::new(400).dimensions(), 8)?),
        None => None,
    };
    for named in &policies {
        let mut outcomes = Vec::new();
        for &seed in &seeds {
            let mut episode = tracks.episode(&settings, seed);
            let mut policy = (named.factory)();
            policy.begin_episode(&episode, policy_seed(seed));
            let mut actions = vec![Action::Stay; episode.sensors().len()];
            let mut drawing = overlay.take();
            loop {
                if let Some(gif) = &mut drawing {
                    let mut canvas = Canvas::new(400);
                    canvas.draw_scene(&episode);
                    canvas.caption(&format!(
                        "{} on tracks  frame {:>4}  captured {}/{}",
                        named.name,
                        episode.tick() + 1,
                        episode.captured(),
                        episode.appeared()
                    ));
                    gif.push(&canvas)?;
                }
                if episode.is_done() {
                    break;
                }
                policy.act(&episode, &mut actions);
                episode.step(&actions);
            }
            // Only the first episode is drawn; `overlay` stays empty after it.
            drop(drawing);
            outcomes.push(EpisodeOutcome { seed, captured: episode.captured(), appeared: episode.appeared() });
        }
        summaries.push(PolicySummary::from_outcomes(&named.name, &outcomes));
    }
    if summaries.iter().all(|s| s.appeared == 0) {
        bail!("no object appeared in the replay");
    }
    args.table.write(out, &mut summaries, versus)?;
    Ok(summaries)
}

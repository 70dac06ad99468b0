//! `learner fit`: a scenario fitted to a site. Reads tracker output (the MOTChallenge files `replay` reads),
//! measures its traffic (entry zones and their rates, platoons, speeds, heading and speed changes, stops, exits,
//! object sizes), writes the scenario config that has those statistics, and prints the check: each statistic of
//! the tracks beside the same statistic of simulated episodes of the written config. The measures and the fit are
//! `vsn_common::fit`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vsn_common::fit::{SiteStats, check_table, frame_site};

use super::replay::{TrackFormat, load_tracks, parse_frame_size};
use super::tables::scenario_or_default;

/// Options of `learner fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// The tracker output file.
    #[arg(long)]
    pub tracks: PathBuf,
    /// Its format.
    #[arg(long, value_enum, default_value = "mot")]
    pub format: TrackFormat,
    /// Frame size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480", value_parser = parse_frame_size)]
    pub frame_size: (f64, f64),
    /// Frames an id may go unseen before it counts as a new object when it comes back (at most 1,000).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(..=i64::from(vsn_common::replay::MAX_GAP)))]
    pub max_gap: u32,
    /// The scenario whose sensors (count, view sizes, speeds) and capture rule the fitted one keeps, its views
    /// scaled to the tracked objects as `replay` scales them; the calibrated defaults otherwise.
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// Where the fitted scenario config (TOML) is written.
    #[arg(long)]
    pub out: PathBuf,
    /// Simulated episodes of the written config the check measures.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub check_episodes: u64,
}

/// Runs `learner fit`.
pub fn run(args: &FitArgs, out: &mut dyn Write) -> Result<()> {
    let base = scenario_or_default(args.base.as_deref())?;
    let (tracks, _) = load_tracks(&args.tracks, args.format, args.frame_size, args.max_gap)?;
    let site = frame_site(args.frame_size.0, args.frame_size.1);
    let stats = SiteStats::measure(std::slice::from_ref(&tracks), &site);
    let fitted = stats.fit(&base, &site, tracks.median_side);
    fitted.validate().context("the fitted scenario is not a valid config (a bug of the fitter)")?;
    let header = format!(
        "# Fitted by `learner fit --tracks {} --frame-size {}x{}` to {} tracks over {} frames.\n\
         # Lengths are scene-side fractions, positions scene coordinates (-1 to 1, y up), headings radians.\n",
        args.tracks.display(),
        args.frame_size.0,
        args.frame_size.1,
        tracks.tracks.len(),
        tracks.ticks
    );
    std::fs::write(&args.out, header + &fitted.to_toml_string())
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    writeln!(out, "wrote {}", args.out.display())?;
    writeln!(out)?;
    write!(out, "{}", check_table(&stats, &fitted, &site, args.check_episodes))?;
    Ok(())
}

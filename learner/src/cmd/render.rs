//! `learner render`: one episode as an animated GIF (the paper's Fig. 1) or as PNG frames.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Result, bail};
use clap::Args;
use vsn_common::eval::policy_seed;
use vsn_common::sim::{Action, Episode};

use super::tables::{PolicyName, PriorArgs, ScenarioArgs, load_weights, resolve_policies};
use vsn_artifacts::draw::{Canvas, GifWriter};
use vsn_common::a3c::PolicyPrior;

/// Options of `learner render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// The policy in control: a baseline, rl-deterministic or rl-stochastic (rl-deterministic with --checkpoint).
    #[arg(long)]
    pub policy: Option<PolicyName>,
    /// A checkpoint file or run dir for the rl-* policies.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Write an animated GIF here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write one PNG a frame into this directory (frame-0000.png, …).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Stop after this many agent steps (the whole episode by default).
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Side of the scene in pixels.
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u32).range(64..=4096))]
    pub size: u32,
    /// Hundredths of a second a frame is shown.
    #[arg(long, default_value_t = 10)]
    pub delay_cs: u16,
    /// The scenario and the episode's seed.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// The rule the learned policy is tilted towards.
    #[command(flatten)]
    pub prior: PriorArgs,
}

/// Runs `learner render`; returns the number of frames.
pub fn run(args: &RenderArgs, out: &mut dyn Write) -> Result<usize> {
    if args.out.is_none() && args.frames.is_none() {
        bail!("give --out FILE.gif or --frames DIR (or both)");
    }
    let config = args.scenario.scenario()?;
    let name = match (&args.policy, &args.checkpoint) {
        (Some(name), _) => *name,
        (None, Some(_)) => PolicyName::RlDeterministic,
        (None, None) => bail!("give --policy NAME or --checkpoint C"),
    };
    let weights = args.checkpoint.as_deref().map(load_weights).transpose()?.map(Arc::new);
    let prior = args.checkpoint.as_deref().map(|path| args.prior.resolve(path)).transpose()?;
    let policy = resolve_policies(&[name], weights, prior.unwrap_or(PolicyPrior::NONE))?.remove(0);
    let mut controller = (policy.factory)();
    if let Some(dir) = &args.frames {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
    }
    let mut episode = Episode::new(&config, args.scenario.seed);
    controller.begin_episode(&episode, policy_seed(args.scenario.seed));
    let mut gif = match &args.out {
        Some(path) => Some(GifWriter::create(path, Canvas::new(args.size).dimensions(), args.delay_cs)?),
        None => None,
    };
    let mut actions = vec![Action::Stay; episode.sensors().len()];
    let mut frames = 0usize;
    loop {
        let mut canvas = Canvas::new(args.size);
        canvas.draw_scene(&episode);
        let pct = if episode.appeared() > 0 {
            100.0 * f64::from(episode.captured()) / f64::from(episode.appeared())
        } else {
            0.0
        };
        canvas.caption(&format!(
            "{name}  seed {}  step {:>3}  captured {}/{} ({pct:.1}%)",
            args.scenario.seed,
            episode.agent_step(),
            episode.captured(),
            episode.appeared()
        ));
        if let Some(gif) = &mut gif {
            gif.push(&canvas)?;
        }
        if let Some(dir) = &args.frames {
            canvas.save_png(&dir.join(format!("frame-{frames:04}.png")))?;
        }
        frames += 1;
        if episode.is_done() || args.max_steps.is_some_and(|m| episode.agent_step() >= m) {
            break;
        }
        controller.act(&episode, &mut actions);
        episode.step(&actions);
    }
    writeln!(out, "{frames} frames, {} of {} objects captured", episode.captured(), episode.appeared())?;
    Ok(frames)
}

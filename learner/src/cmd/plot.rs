//! `learner plot`: training curves (the paper's Fig. 3) from run dirs: the smoothed capture % of training
//! episodes against env steps and against wall time, runs overlaid, the evaluations made while training
//! (`--eval-every`) as marked points beside them, the baselines' figures as horizontal lines.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::Point;

use vsn_artifacts::draw::{self, Canvas};

/// Options of `learner plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Run dirs (each with its metrics.jsonl; eval.json, when there, gives the baselines).
    #[arg(required = true)]
    pub run_dirs: Vec<PathBuf>,
    /// The PNG to write.
    #[arg(long, default_value = "curves.png")]
    pub out: PathBuf,
    /// Smoothing: an exponential moving average over about this many metrics records (2 s apart).
    #[arg(long, default_value_t = 30.0)]
    pub smooth: f64,
}

/// One run's curve.
struct Curve {
    /// The run dir's name, for the legend.
    name: String,
    points: Vec<CurvePoint>,
    /// The evaluations on held-out seeds made while training; `capture_pct` unsmoothed.
    evals: Vec<CurvePoint>,
}

/// One point of a curve, at a metrics record where episodes had finished since the previous one.
struct CurvePoint {
    env_steps: f64,
    minutes: f64,
    /// The smoothed training capture %.
    capture_pct: f64,
}

fn read_curve(dir: &Path, smooth: f64) -> Result<Curve> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let alpha = 1.0 / smooth.max(1.0);
    // Captures and appearances at the previous record, for the capture ratio in between.
    let (mut last_captured, mut last_appeared) = (0.0, 0.0);
    let (mut average, mut points, mut evals) = (None::<f64>, Vec::new(), Vec::new());
    for (number, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let record: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{} line {}: not JSON", path.display(), number + 1))?;
        let field = |name: &str| {
            record[name].as_f64().with_context(|| format!("{} line {}: no number {name:?}", path.display(), number + 1))
        };
        let (captured, appeared) = (field("captured")?, field("appeared")?);
        // Across resumes when the record has it.
        let env_steps = match record["total_agent_steps"].as_f64() {
            Some(total) => total,
            None => field("agent_steps")?,
        };
        for pct in record["evals"].as_array().into_iter().flatten().filter_map(|e| e["capture_pct"].as_f64()) {
            evals.push(CurvePoint { env_steps, minutes: field("elapsed_s")? / 60.0, capture_pct: pct });
        }
        if appeared > last_appeared {
            let recent = 100.0 * (captured - last_captured) / (appeared - last_appeared);
            let smoothed = average.map_or(recent, |a| a + alpha * (recent - a));
            average = Some(smoothed);
            points.push(CurvePoint { env_steps, minutes: field("elapsed_s")? / 60.0, capture_pct: smoothed });
        }
        (last_captured, last_appeared) = (captured, appeared);
    }
    if points.is_empty() {
        bail!("{} holds no finished episode", path.display());
    }
    let name = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
    Ok(Curve { name, points, evals })
}

/// The baselines of a run's eval.json: (name, mean capture %).
fn read_baselines(dir: &Path) -> Vec<(String, f64)> {
    let Ok(text) = std::fs::read_to_string(dir.join("eval.json")) else { return Vec::new() };
    let Ok(serde_json::Value::Array(summaries)) = serde_json::from_str::<serde_json::Value>(&text) else {
        return Vec::new();
    };
    summaries
        .iter()
        .filter_map(|s| Some((s["policy"].as_str()?.to_owned(), s["mean_capture_pct"].as_f64()?)))
        .filter(|(name, _)| !name.starts_with("rl-"))
        .collect()
}

/// One colour a run, so that five runs (say, a cluster at five sizes) read apart.
const RUN_COLOURS: [Rgb888; 5] = [draw::BLUE, draw::GREEN, draw::RED, draw::CYAN, draw::BLACK];
const PANEL: (i32, i32) = (380, 300);
const MARGIN: (i32, i32) = (40, 30);

/// Draws one panel at x offset `left`, x values picked by `x`.
fn panel(
    canvas: &mut Canvas,
    left: i32,
    label: &str,
    curves: &[Curve],
    baselines: &[(String, f64)],
    x: fn(&CurvePoint) -> f64,
) {
    let (width, height) = PANEL;
    let (x0, y0) = (left + MARGIN.0, MARGIN.1);
    let x_max = curves.iter().flat_map(|c| c.points.iter().map(x)).fold(0.0f64, f64::max).max(1e-9);
    let to_px = |xv: f64, pct: f64| {
        Point::new(
            x0 + (xv / x_max * f64::from(width)) as i32,
            y0 + ((100.0 - pct.clamp(0.0, 100.0)) / 100.0 * f64::from(height)) as i32,
        )
    };
    canvas.polyline(&[to_px(0.0, 100.0), to_px(0.0, 0.0), to_px(x_max, 0.0)], draw::GREY, 1);
    for pct in [0.0, 25.0, 50.0, 75.0, 100.0] {
        let at = to_px(0.0, pct);
        canvas.text(Point::new(at.x - 24, at.y - 4), &format!("{pct:>3.0}%"), draw::GREY);
    }
    for (name, pct) in baselines {
        canvas.polyline(&[to_px(0.0, *pct), to_px(x_max, *pct)], draw::GREY, 1);
        let end = to_px(x_max, *pct);
        canvas.text(Point::new(end.x - 6 * name.len() as i32, end.y - 11), name, draw::GREY);
    }
    for (curve, colour) in curves.iter().zip(RUN_COLOURS.iter().cycle()) {
        let points: Vec<Point> = curve.points.iter().map(|p| to_px(x(p), p.capture_pct)).collect();
        canvas.polyline(&points, *colour, 2);
        // Evaluations: a thin line through small squares.
        let marks: Vec<Point> = curve.evals.iter().map(|p| to_px(x(p), p.capture_pct)).collect();
        canvas.polyline(&marks, *colour, 1);
        for mark in &marks {
            let corners =
                [(-2, -2), (2, -2), (2, 2), (-2, 2), (-2, -2)].map(|(dx, dy)| Point::new(mark.x + dx, mark.y + dy));
            canvas.polyline(&corners, *colour, 1);
        }
    }
    canvas.text(Point::new(x0, y0 + height + 6), &format!("{label} (0 to {})", format_max(x_max)), draw::GREY);
}

fn format_max(value: f64) -> String {
    if value >= 1e6 {
        format!("{:.2} M", value / 1e6)
    } else if value >= 1e3 {
        format!("{:.0} k", value / 1e3)
    } else {
        format!("{value:.1}")
    }
}

/// Runs `learner plot`.
pub fn run(args: &PlotArgs, out: &mut dyn Write) -> Result<()> {
    anyhow::ensure!(args.smooth.is_finite() && args.smooth >= 1.0, "--smooth must be at least 1, got {}", args.smooth);
    let curves: Vec<Curve> = args.run_dirs.iter().map(|dir| read_curve(dir, args.smooth)).collect::<Result<_>>()?;
    let baselines = args.run_dirs.iter().map(|d| read_baselines(d)).find(|b| !b.is_empty()).unwrap_or_default();
    let mut canvas = Canvas::blank(2 * (PANEL.0 + MARGIN.0 + 20) as u32, (PANEL.1 + MARGIN.1 + 40) as u32);
    canvas.text(Point::new(MARGIN.0, 8), "capture %: training (smoothed), held-out (boxes)", draw::GREY);
    let mut legend_x = MARGIN.0 + 310;
    for (curve, colour) in curves.iter().zip(RUN_COLOURS.iter().cycle()) {
        canvas.text(Point::new(legend_x, 8), &curve.name, *colour);
        legend_x += 6 * curve.name.len() as i32 + 18;
    }
    panel(&mut canvas, 0, "env steps", &curves, &baselines, |p| p.env_steps);
    panel(&mut canvas, PANEL.0 + MARGIN.0 + 20, "minutes", &curves, &baselines, |p| p.minutes);
    canvas.save_png(&args.out)?;
    let (width, height) = canvas.dimensions();
    writeln!(
        out,
        "wrote {} ({width}x{height}, {} runs, {} baselines, {} evaluations while training)",
        args.out.display(),
        curves.len(),
        baselines.len(),
        curves.iter().map(|curve| curve.evals.len()).sum::<usize>()
    )?;
    Ok(())
}

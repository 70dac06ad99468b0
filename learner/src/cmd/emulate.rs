//! `learner emulate`: trains as N machines would, in virtual time, on this machine (`server::emulate`), then
//! evaluates the final policy as `learner train` does.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use clap::Args;
use vsn_common::ScenarioConfig;
use vsn_common::a3c::A3cWorker;
use vsn_common::config::TrainingConfig;

use super::learner_args::LearnerArgs;
use super::tables::write_summaries;
use crate::server::emulate::{self, ClusterModel, EmulateOptions};
use crate::server::sums::SumRule;

/// Options of `learner emulate`.
#[derive(Debug, Args)]
pub struct EmulateArgs {
    /// Run dir for the config, checkpoints, metrics (virtual seconds), `emulation.json` and the evaluation; its
    /// earlier checkpoints and metrics are replaced.
    #[arg(long, default_value = "runs/emulated")]
    pub run_dir: PathBuf,
    /// Machines, each one actor with a core of its own.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub machines: u32,
    /// Hosts the machines are spread over (machine m on host m mod H), each with a relay its machines push to
    /// (0: no relays, every machine pushes to the learner).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=4096))]
    pub hosts: u32,
    /// Virtual minutes to train for.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Gradients to use (pushes applied), whichever of this and --minutes comes first.
    #[arg(long)]
    pub updates: Option<u64>,
    /// Environments each machine's actor runs (the run config's envs_per_actor by default); the schedules count
    /// each push's share of envs_per_actor, as `learner serve`'s do.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=vsn_common::config::MAX_ENVS_PER_ACTOR as i64))]
    pub envs: Option<u32>,
    /// Pushes a machine keeps unanswered while its next rollout runs (the actor's --pushes-in-flight).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=8))]
    pub pushes_in_flight: u32,
    /// Microseconds a rollout takes for each relation row it runs through g, on a machine of speed 1, the rest
    /// of the rollout and its gradient included; measured on this machine's core before the run when not given
    /// (give it for a run that depends only on its seed).
    #[arg(long)]
    pub row_us: Option<f64>,
    /// Each machine's speed against the core of the calibration (0.5: two actors sharing a core).
    #[arg(long, default_value_t = 1.0)]
    pub machine_speed: f64,
    /// The spread of rollout times: each is multiplied by exp(σ·z), z standard normal, seeded per machine.
    #[arg(long, default_value_t = 0.1)]
    pub jitter: f64,
    /// One-way latency of each machine's link to the learner, in milliseconds.
    #[arg(long, default_value_t = 1.0)]
    pub link_latency_ms: f64,
    /// Each link's bandwidth, Gbit/s each way.
    #[arg(long, default_value_t = 10.0)]
    pub link_gbit: f64,
    /// The learner's time to take one push (receive, decode, check), in milliseconds.
    #[arg(long, default_value_t = 0.75)]
    pub learner_push_ms: f64,
    /// The learner's time to apply one update (optimizer step and weight snapshot), in milliseconds.
    #[arg(long, default_value_t = 1.0)]
    pub learner_update_ms: f64,
    /// The learner's time for each gradient a relay's sum names, beyond the sum's own --learner-push-ms, in
    /// milliseconds.
    #[arg(long, default_value_t = 0.04)]
    pub learner_member_ms: f64,
    /// A relay's time to take one of its machines' pushes (receive, decode, check, clip, add, answer with the
    /// weights), in milliseconds.
    #[arg(long, default_value_t = 0.9)]
    pub relay_push_ms: f64,
    /// One-way latency between a machine and its host's relay, in milliseconds.
    #[arg(long, default_value_t = 0.05)]
    pub host_latency_ms: f64,
    /// Bandwidth between a machine and its host's relay, Gbit/s each way.
    #[arg(long, default_value_t = 40.0)]
    pub host_gbit: f64,
    /// The longest the first gradient of a relay's sum waits for the others, in milliseconds (`learner relay
    /// --max-sum-wait-ms`).
    #[arg(long, default_value_t = SumRule::default().max_wait.as_millis() as u64)]
    pub max_sum_wait_ms: u64,
    /// Sums a relay may have unanswered at once (`learner relay --sums-in-flight`).
    #[arg(long, default_value_t = SumRule::default().in_flight as u32, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub sums_in_flight: u32,
    /// Virtual seconds between two lines of metrics.jsonl.
    #[arg(long, default_value_t = 2.0)]
    pub record_every: f64,
    #[allow(missing_docs)] // a flattened option group: its own fields' docs are the help
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Episodes of the final evaluation, on seeds from --eval-seed (0: none).
    #[arg(long, default_value_t = 100)]
    pub eval_episodes: u64,
    /// First seed of the final evaluation.
    #[arg(long, default_value_t = 1)]
    pub eval_seed: u64,
    /// Prints the summary and the final evaluation as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `learner emulate`.
pub fn run(args: &EmulateArgs, out: &mut dyn std::io::Write) -> Result<()> {
    if args.minutes.is_none() && args.updates.is_none() {
        bail!("give --minutes (virtual) or --updates");
    }
    if args.minutes.is_some_and(|m| !(m > 0.0 && m.is_finite())) {
        bail!("--minutes must be a positive number");
    }
    if args.learner.reproducible {
        bail!("--reproducible does not apply: an emulated run is reproducible for its seed (give --row-us)");
    }
    let config = args.learner.run_config(&args.run_dir)?;
    let mut training = config.training.clone();
    if let Some(envs) = args.envs {
        training.envs_per_actor = envs;
    }
    let row_s = match args.row_us {
        Some(us) => us / 1e6,
        None => {
            let measured = calibrate(&config.scenario, &training, args.learner.seed);
            eprintln!("calibrated: {:.4} µs a relation row on this machine's core (--row-us)", measured * 1e6);
            measured
        }
    };
    let cluster = ClusterModel {
        row_s,
        machine_speed: args.machine_speed,
        jitter_sigma: args.jitter,
        link_latency_s: args.link_latency_ms / 1e3,
        link_bytes_per_s: args.link_gbit * 1e9 / 8.0,
        learner_push_s: args.learner_push_ms / 1e3,
        learner_update_s: args.learner_update_ms / 1e3,
        learner_member_s: args.learner_member_ms / 1e3,
        relay_push_s: args.relay_push_ms / 1e3,
        host_latency_s: args.host_latency_ms / 1e3,
        host_bytes_per_s: args.host_gbit * 1e9 / 8.0,
    };
    let serve = args.learner.serve_options(&args.run_dir, config.clone(), None);
    let options = EmulateOptions {
        run_dir: args.run_dir.clone(),
        config: config.clone(),
        aggregation: serve.aggregation,
        seed: args.learner.seed,
        machines: args.machines as usize,
        hosts: args.hosts as usize,
        // The relays aim at the learner's own target staleness, as `learner relay --target-staleness` does by default.
        sum_rule: SumRule {
            target_staleness: serve.aggregation.target_staleness,
            max_wait: std::time::Duration::from_millis(args.max_sum_wait_ms),
            fixed_wait: None,
            in_flight: args.sums_in_flight as usize,
        },
        envs: args.envs,
        pushes_in_flight: args.pushes_in_flight as usize,
        cluster,
        virtual_seconds: args.minutes.map(|m| m * 60.0),
        gradients: args.updates,
        checkpoint_every: args.learner.checkpoint_every,
        keep_checkpoints: args.learner.keep_checkpoints,
        record_every_s: args.record_every,
        tensorboard: !args.learner.no_tensorboard,
    };
    let (trained, summary) = emulate::run(&options)?;
    let relays = if summary.hosts == 0 {
        String::new()
    } else {
        let mean = summary.relay_gradients as f64 / summary.relay_sums.max(1) as f64;
        format!(" on {} hosts ({} sums of {mean:.1} gradients)", summary.hosts, summary.relay_sums)
    };
    eprintln!(
        "emulated {} machines{relays} for {:.1} virtual s in {:.1} wall s: {} gradients in {} updates (mean batch \
         {:.2}, mean staleness {:.2}, {} at the deadline; learner {:.0}% busy)",
        summary.machines,
        summary.virtual_s,
        summary.wall_s,
        summary.gradients,
        summary.updates,
        summary.mean_batch,
        summary.mean_staleness,
        summary.batches_at_deadline,
        100.0 * summary.learner_utilisation
    );
    if args.eval_episodes == 0 {
        return Ok(());
    }
    let held_out = super::train::HeldOut { run_dir: &args.run_dir, seed: args.eval_seed, episodes: args.eval_episodes };
    let summaries = super::train::final_evaluation(&config, trained, held_out, !args.learner.no_tensorboard)?;
    write_summaries(out, &summaries, args.json)?;
    Ok(())
}

/// Seconds a rollout takes for each relation row on one core here: a worker's rollouts (imitating, as a run's
/// first are) timed after two to warm up, over the rows they ran.
fn calibrate(scenario: &ScenarioConfig, training: &TrainingConfig, seed: u64) -> f64 {
    let mut worker = A3cWorker::new(scenario.clone(), training.clone(), seed);
    for _ in 0..2 {
        worker.rollout_for(0.0);
    }
    let (started, rows) = (Instant::now(), worker.relation_rows());
    for _ in 0..20 {
        worker.rollout_for(0.0);
    }
    started.elapsed().as_secs_f64() / (worker.relation_rows() - rows).max(1) as f64
}

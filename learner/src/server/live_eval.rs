//! Evaluation during training (the paper's Fig. 3, live): a thread at the lowest CPU priority that, every
//! `--eval-every`, runs `rl-deterministic` with the newest weights on held-out seeds, and every `--render-every`
//! draws one episode of it, and hands each result to the metrics writer (`metrics.jsonl` and TensorBoard).
//!
//! It takes the weights the actors get (the published snapshot), so what it measures is the policy being
//! trained at that version. A version already evaluated is not evaluated again (a learner without actors).

use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tokio::sync::watch;
use vsn_common::ScenarioConfig;
use vsn_common::eval::evaluate;

use super::board::EvalReport;
use super::counters::EvalPoint;
use super::weights::WeightSnapshot;
use vsn_artifacts::draw::episode_strip;
use vsn_common::a3c::PolicyPrior;
use vsn_common::registry::{PolicyName, resolve_policies};

/// Frames in an episode image, and the side of each.
const STRIP_TILES: usize = 8;
const STRIP_SIDE: u32 = 200;

/// What the learner evaluates while it trains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveEval {
    /// Between evaluations; none when `None`.
    pub every: Option<Duration>,
    /// Between episode images; none when `None`.
    pub render_every: Option<Duration>,
    /// Episodes of an evaluation, on the seeds `first_seed`, `first_seed + 1`, …
    pub episodes: u64,
    /// The first held-out seed (the final evaluation's and `learner eval`'s first seed by default).
    pub first_seed: u64,
}

impl LiveEval {
    /// Whether anything is to be done.
    pub fn is_on(&self) -> bool {
        self.every.is_some() || self.render_every.is_some()
    }
}

/// Starts the thread; it ends when `stop`'s sender is dropped or nobody takes its reports any more.
pub(super) fn spawn(
    settings: LiveEval,
    (scenario, prior): (ScenarioConfig, PolicyPrior),
    weights: watch::Receiver<Arc<WeightSnapshot>>,
    reports: mpsc::Sender<EvalReport>,
    stop: mpsc::Receiver<()>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("live-eval".into()).spawn(move || {
        lower_priority();
        // One worker, at the same priority: the evaluation takes what training leaves.
        let pool = match rayon::ThreadPoolBuilder::new().num_threads(1).start_handler(|_| lower_priority()).build() {
            Ok(pool) => pool,
            Err(error) => {
                tracing::warn!(%error, "cannot start the live evaluation's worker; no evaluation during training");
                return;
            }
        };
        let start = Instant::now();
        let mut next_eval = settings.every.map(|every| start + every);
        let mut next_render = settings.render_every.map(|every| start + every);
        let (mut evaluated, mut rendered) = (None, None);
        loop {
            let Some(due) = [next_eval, next_render].into_iter().flatten().min() else { return };
            match stop.recv_timeout(due.saturating_duration_since(Instant::now())) {
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                _ => return,
            }
            let snapshot = weights.borrow().clone();
            // Decoded once, for the evaluation and the image alike, and only when one of them is due again.
            let mut params: Option<Arc<Vec<f32>>> = None;
            let mut decoded = || params.get_or_insert_with(|| Arc::new(snapshot.params())).clone();
            let now = Instant::now();
            let mut report = EvalReport { version: snapshot.version, point: None, frames: None };
            if let (Some(at), Some(every)) = (next_eval, settings.every)
                && at <= now
            {
                next_eval = Some(now + every);
                if evaluated != Some(snapshot.version) {
                    evaluated = Some(snapshot.version);
                    let params = decoded();
                    report.point =
                        pool.install(|| evaluate_now(&settings, (&scenario, prior), snapshot.version, params));
                }
            }
            if let (Some(at), Some(every)) = (next_render, settings.render_every)
                && at <= now
            {
                next_render = Some(now + every);
                if rendered != Some(snapshot.version) {
                    rendered = Some(snapshot.version);
                    report.frames = draw_now(&settings, (&scenario, prior), decoded());
                }
            }
            if (report.point.is_some() || report.frames.is_some()) && reports.send(report).is_err() {
                return;
            }
        }
    })
}

/// `rl-deterministic` with the weights `params` of `version` (tilted towards the run's prior) on the held-out
/// seeds.
fn evaluate_now(
    settings: &LiveEval,
    (scenario, prior): (&ScenarioConfig, PolicyPrior),
    version: u64,
    params: Arc<Vec<f32>>,
) -> Option<EvalPoint> {
    let started = Instant::now();
    let policies = match resolve_policies(&[PolicyName::RlDeterministic], Some(params), prior) {
        Ok(policies) => policies,
        Err(error) => {
            tracing::warn!(error = %format!("{error:#}"), "live evaluation skipped");
            return None;
        }
    };
    let seeds: Vec<u64> = (0..settings.episodes).map(|i| settings.first_seed.saturating_add(i)).collect();
    let summary = evaluate(scenario, &policies, &seeds, None).ok()?.remove(0);
    let point = EvalPoint {
        version,
        episodes: settings.episodes,
        capture_pct: summary.mean_capture_pct,
        ci95_pct: summary.ci95_pct,
        seconds: started.elapsed().as_secs_f64(),
    };
    tracing::info!(
        version = point.version,
        capture_pct = format!("{:.1}", point.capture_pct),
        ci95 = format!("{:.1}", point.ci95_pct),
        seconds = format!("{:.1}", point.seconds),
        "live evaluation"
    );
    Some(point)
}

/// One episode (the first held-out seed) of `rl-deterministic` with the weights `params`, as a strip of frames.
fn draw_now(
    settings: &LiveEval,
    (scenario, prior): (&ScenarioConfig, PolicyPrior),
    params: Arc<Vec<f32>>,
) -> Option<vsn_artifacts::tensorboard::Png> {
    let name = PolicyName::RlDeterministic;
    let drawn = resolve_policies(&[name], Some(params), prior).map_err(anyhow::Error::from).and_then(|mut policies| {
        let mut policy = (policies.remove(0).factory)();
        let strip =
            episode_strip(scenario, policy.as_mut(), name.as_str(), settings.first_seed, STRIP_TILES, STRIP_SIDE);
        Ok(strip?)
    });
    drawn.map_err(|error| tracing::warn!(error = %format!("{error:#}"), "episode image skipped")).ok()
}

/// Puts the calling thread at the lowest CPU priority (nice 19), so that it runs on what training leaves.
#[allow(unsafe_code)] // setpriority(2) has no safe wrapper in nix.
fn lower_priority() {
    // SAFETY: plain system calls on the calling thread's id; no memory is handed to the kernel.
    let failed = unsafe {
        let thread = nix::libc::gettid();
        nix::libc::setpriority(nix::libc::PRIO_PROCESS, thread as nix::libc::id_t, 19) != 0
    };
    if failed {
        tracing::debug!("cannot lower the live evaluation's priority; it runs at the learner's");
    }
}

//! A cluster in virtual time: N machines, each one actor with a virtual clock of its own, training one learner as
//! N real machines would, on this machine.
//!
//! Every gradient is really computed (each machine has its own `A3cWorker`, seeded from the run's seed); only time
//! is emulated, by the [`ClusterModel`]: a rollout costs what a machine of the stated speed takes for the relation
//! rows it runs through g (its machine's previous rollout's rows: a rollout's time is known when it starts, its
//! rows once it is acted; the first rollout's own), with seeded jitter, a push and its reply cross a link of
//! stated latency and bandwidth, and the learner takes pushes one at a time and applies updates at its own stated
//! costs, so a learner that cannot keep up is a queue here as it is on a network. Each machine follows the
//! actor's protocol: it pushes each gradient with the newest weights it has, keeps at most `pushes_in_flight`
//! pushes unanswered while its next rollout runs, and takes the weights of every reply.
//!
//! **Architecture invariant:** the learner side is [`Applier`], the apply thread's own state and code (the batch
//! rule from the actors that push, the deadline, the one-push-per-actor rule, the clients' shares, staleness
//! weights, the optimizer, checkpoints), driven at virtual instants instead of the wall clock: no copy of the
//! rule exists here, so each gradient has the staleness and the batch that N machines would give it.
//!
//! With `hosts`, the machines are spread over that many hosts (machine m on host m mod H), each host's machines
//! push to its relay over the host's own link, and the relay sums them with [`Sums`], the relay's own state and
//! code (`server::sums`: the batch rule for its actors, its deadline, one gradient an actor a sum, sums in flight),
//! driven at virtual instants: it takes pushes one at a time at its own cost a push on a core of its own, clips
//! each to the run's `max_grad_norm` as a relay does, and sends each sum over its link to the learner, which
//! takes it at its cost a push and a relayed gradient, and answers every member from the reply with the newest
//! weights the relay holds.
//!
//! What it does not model: the learner's own CPU shared with anything (it is a single server of fixed costs), the
//! network's congestion beyond each link's own bandwidth (every machine, and every relay, has its own link to the
//! learner, and the learner's card is not shared among them), losses and reconnections, and how a real machine's speed varies with
//! what else runs on it beyond the jitter. The rollouts under way are acted and their gradients computed in
//! parallel on this machine's cores, whenever one is needed (each worker draws its episodes, actions and
//! dropout masks from generators of its own), so a run's results depend only on its seed and settings.

mod model;

use std::collections::{BinaryHeap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use rayon::prelude::*;
use tokio::sync::{oneshot, watch};
use vsn_common::a3c::{A3cWorker, Acted, RolloutGradient};
use vsn_common::config::RunConfig;
use vsn_common::optim::{clip_to_norm, global_norm};

pub use model::{ClusterModel, ModelError, machine_rng};

use super::aggregate::AggregationRule;
use super::apply::{Applier, ApplySettings, Due, Outcome};
use super::counters::{CaptureMark, Counters, MetricsRecord};
use super::run_files::METRICS_FILE;
use super::sums::{SumRule, Sums};
use super::validate::{Accepted, RelayedMember, member_totals};
use super::weights::WeightSnapshot;
use super::writer;
use vsn_artifacts::checkpoint::{self, Checkpoint};
use vsn_artifacts::run_dir;

/// What an emulated run is: the run, the cluster and when it ends.
#[derive(Debug, Clone)]
pub struct EmulateOptions {
    /// The run dir: config, checkpoints, `metrics.jsonl`, `emulation.json`.
    pub run_dir: PathBuf,
    /// The scenario and training settings.
    pub config: RunConfig,
    /// How pushes become updates: the learner's own rule.
    pub aggregation: AggregationRule,
    /// Seed of the initial weights and of every machine's episodes, draws and jitter.
    pub seed: u64,
    /// Machines to emulate, one actor and one link to the learner (or to its host's relay) each.
    pub machines: usize,
    /// Hosts the machines are spread over, one relay each (0: no relays, every machine pushes to the learner).
    pub hosts: usize,
    /// When a relay sends its sum (the relay's own rule; unused without hosts).
    pub sum_rule: SumRule,
    /// Environments each machine's actor runs (the run config's `envs_per_actor` when `None`).
    pub envs: Option<u32>,
    /// Pushes a machine keeps unanswered while its next rollout runs (the actor's default is 1).
    pub pushes_in_flight: usize,
    /// The time costs.
    pub cluster: ClusterModel,
    /// Virtual seconds to train for.
    pub virtual_seconds: Option<f64>,
    /// Gradients to use (pushes applied), whichever of the two comes first.
    pub gradients: Option<u64>,
    /// Versions between checkpoints.
    pub checkpoint_every: u64,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Virtual seconds between two lines of `metrics.jsonl`.
    pub record_every_s: f64,
    /// Whether the records go to a TensorBoard event file too, as `learner serve`'s do.
    pub tensorboard: bool,
}

/// What an emulated run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EmulateSummary {
    /// Machines emulated, one actor each.
    pub machines: usize,
    /// Hosts, one relay each (0: none).
    pub hosts: usize,
    /// Relays' sums the learner took.
    pub relay_sums: u64,
    /// The gradients those sums named.
    pub relay_gradients: u64,
    /// The share of the virtual time the learner was busy taking pushes and applying updates.
    pub learner_utilisation: f64,
    /// The mean share of the virtual time a relay was busy taking its machines' pushes.
    pub relay_utilisation: f64,
    /// Virtual seconds trained.
    pub virtual_s: f64,
    /// Wall seconds the emulation took.
    pub wall_s: f64,
    /// Gradients used.
    pub gradients: u64,
    /// Updates (optimizer steps).
    pub updates: u64,
    /// Pushes that reached the learner.
    pub pushes: u64,
    /// Mean staleness of the gradients used, in versions.
    pub mean_staleness: f64,
    /// Mean pushes an update.
    pub mean_batch: f64,
    /// Updates applied at their deadline.
    pub batches_at_deadline: u64,
    /// The cluster model.
    pub cluster: ClusterModel,
}

/// Virtual time, in nanoseconds from the start.
type Nanos = u64;

fn nanos(duration: Duration) -> Nanos {
    duration.as_nanos().min(u128::from(u64::MAX)) as u64
}

/// What happens at a virtual instant.
enum Event {
    /// A machine's rollout is done: it pushes.
    RolloutDone(usize),
    /// A push reaches the learner's queue.
    PushArrives(Box<Accepted>, Origin),
    /// The learner has taken a push off its queue.
    LearnerTakes(Box<Accepted>, Origin),
    /// The apply thread's due time (deadline or share wait), if still the one it had.
    Due(Nanos, Due),
    /// A reply reaches its machine.
    ReplyArrives(usize, Arc<WeightSnapshot>),
    /// A machine's push reaches its host's relay (relay, push, machine).
    RelayArrives(usize, Box<Accepted>, usize),
    /// The relay has taken it off its queue.
    RelayTakes(usize, Box<Accepted>, usize),
    /// A relay's due time (its sum's deadline, a parked gradient's pause), if still the one it had.
    RelayDue(usize, Nanos),
    /// The learner's reply to a relay's sum reaches the relay (relay, the sum's sequence, the reply, the weights).
    SumAnswered(usize, u64, vsn_proto::v1::PushReply, Arc<WeightSnapshot>),
}

/// Who sent a push the learner takes: a machine, or a relay's sum of that sequence.
#[derive(Debug, Clone, Copy)]
enum Origin {
    Machine(usize),
    Relay(usize, u64),
}

/// One emulated host's relay.
struct Relay {
    index: usize,
    sums: Sums<usize>,
    actor_id: String,
    client: String,
    /// When its core is free.
    free: Nanos,
    /// Virtual time its core was busy.
    busy: Nanos,
    /// The newest weights it holds.
    weights: Arc<WeightSnapshot>,
    /// Its wake time as last scheduled.
    due: Option<Nanos>,
    /// Sums the learner took, and the gradients they named.
    carried: (u64, u64),
}

/// One emulated machine: its actor's worker and protocol state.
struct Machine {
    worker: A3cWorker,
    actor_id: String,
    client: String,
    rng: rand_pcg::Pcg64Mcg,
    /// The newest weights it has.
    weights: Arc<WeightSnapshot>,
    loaded: Option<u64>,
    /// Pushes sent and not answered.
    in_flight: usize,
    /// Waiting for an answer before its next rollout (at most `pushes_in_flight` unanswered).
    waiting: bool,
    /// The rollout under way: the weights it started from, and how far it is computed.
    rollout: Option<(Arc<WeightSnapshot>, Stage)>,
    /// Relation rows of the last rollout acted: what the next one's time follows.
    last_rows: u64,
}

/// How far a rollout under way is computed.
enum Stage {
    /// Not at all.
    Started,
    /// Acted, its gradient still to compute.
    Acted(Acted),
    /// Acted and its gradient computed.
    Computed(RolloutGradient),
}

impl Machine {
    /// Acts the rollout under way, if not yet.
    fn act(&mut self) {
        let Some((weights, stage @ Stage::Started)) = &mut self.rollout else { return };
        if self.loaded != Some(weights.version) {
            self.worker.set_weights(&weights.params()).expect("the learner's weights have the model's length");
            self.loaded = Some(weights.version);
        }
        let before = self.worker.relation_rows();
        *stage = Stage::Acted(self.worker.act_for(weights.schedule));
        self.last_rows = self.worker.relation_rows() - before;
    }

    /// Acts the rollout under way and computes its gradient, if not yet.
    fn compute(&mut self) {
        self.act();
        let Some((_, stage @ Stage::Acted(_))) = &mut self.rollout else { return };
        let Stage::Acted(acted) = std::mem::replace(stage, Stage::Started) else { unreachable!("matched") };
        *stage = Stage::Computed(self.worker.finish(acted));
    }

    /// The rollout under way, acted and its gradient computed, and the weights it started from.
    fn finish(&mut self) -> (Arc<WeightSnapshot>, RolloutGradient) {
        self.compute();
        let Some((weights, Stage::Computed(result))) = self.rollout.take() else { panic!("a rollout was under way") };
        (weights, result)
    }
}

/// The event queue: earliest first, ties in order of scheduling.
#[derive(Default)]
struct Schedule {
    heap: BinaryHeap<std::cmp::Reverse<(Nanos, u64)>>,
    events: HashMap<u64, Event>,
    next: u64,
}

impl Schedule {
    fn at(&mut self, time: Nanos, event: Event) {
        self.heap.push(std::cmp::Reverse((time, self.next)));
        self.events.insert(self.next, event);
        self.next += 1;
    }

    fn pop(&mut self) -> Option<(Nanos, Event)> {
        let std::cmp::Reverse((time, key)) = self.heap.pop()?;
        Some((time, self.events.remove(&key).expect("every key has its event")))
    }

    fn peek_time(&self) -> Option<Nanos> {
        self.heap.peek().map(|std::cmp::Reverse((time, _))| *time)
    }
}

/// Trains as `options.machines` machines would, in virtual time; writes the run dir and returns the final state.
pub fn run(options: &EmulateOptions) -> Result<(Checkpoint, EmulateSummary)> {
    options.cluster.check()?;
    if options.machines == 0 {
        bail!("an emulated cluster needs at least one machine");
    }
    if options.hosts > options.machines {
        bail!("{} hosts for {} machines: every host needs a machine", options.hosts, options.machines);
    }
    if options.virtual_seconds.is_none() && options.gradients.is_none() {
        bail!("give the virtual time or the gradients to train for");
    }
    if !(options.record_every_s > 0.0 && options.record_every_s.is_finite()) {
        bail!("the virtual seconds between metric lines must be positive, not {}", options.record_every_s);
    }
    let wall = Instant::now();
    let dir = &options.run_dir;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create run dir {}", dir.display()))?;
    let config_text = options.config.to_toml_string();
    run_dir::write_atomic(&dir.join("config.toml"), config_text.as_bytes())
        .with_context(|| format!("cannot write {}", dir.join("config.toml").display()))?;
    let checkpoints = dir.join("checkpoints");
    if checkpoints.exists() {
        std::fs::remove_dir_all(&checkpoints)
            .with_context(|| format!("cannot clear the earlier checkpoints in {}", checkpoints.display()))?;
    }
    let initial = checkpoint::resume(&checkpoints, true, options.seed, options.config.training.optimizer)?;
    let counters = Arc::new(Counters::default());
    let lineage = bytes::Bytes::from_static(b"emulated");
    let max_grad_norm = options.config.training.max_grad_norm;
    let first = Arc::new(WeightSnapshot::new(&initial, lineage.clone()));
    let (publish, _weights) = watch::channel(first.clone());
    // The writer leaves its failure for the apply thread: here, looked for after every event.
    let reporting = writer::Reporting { counters: counters.clone(), max_failures: 10, wake: Box::new(|| ()) };
    let writer = writer::CheckpointWriter::spawn(checkpoints, options.keep_checkpoints, reporting)
        .context("cannot start the checkpoint writer thread")?;
    let settings = ApplySettings {
        training: options.config.training.clone(),
        aggregation: options.aggregation,
        writer,
        checkpoint_every: options.checkpoint_every,
        lineage: lineage.clone(),
        reproducible: None,
        stall_limit: Duration::from_secs(30),
    };
    let mut applier = Applier::new(initial, settings, publish, counters.clone());

    let mut training = options.config.training.clone();
    if let Some(envs) = options.envs {
        training.envs_per_actor = envs;
    }
    let agent_steps = u64::from(training.envs_per_actor) * u64::from(training.t_max);
    let mut machines: Vec<Machine> = (0..options.machines)
        .map(|m| Machine {
            worker: A3cWorker::new(options.config.scenario.clone(), training.clone(), actor_seed(options.seed, m)),
            actor_id: format!("machine-{m}"),
            // Every machine is a host of its own, as on a real network (behind a relay, its relay is the client).
            client: format!("emulated host {m}"),
            rng: machine_rng(options.seed, m),
            weights: first.clone(),
            loaded: None,
            in_flight: 0,
            waiting: false,
            rollout: None,
            last_rows: 0,
        })
        .collect();

    let mut relays: Vec<Relay> = (0..options.hosts)
        .map(|h| Relay {
            index: h,
            sums: Sums::new(options.sum_rule),
            actor_id: format!("relay-{h}"),
            client: format!("emulated relay {h}"),
            free: 0,
            busy: 0,
            weights: first.clone(),
            due: None,
            carried: (0, 0),
        })
        .collect();
    let mut learner_busy: Nanos = 0;
    let base = Instant::now();
    let at = |time: Nanos| base + Duration::from_nanos(time);
    let push_bytes = 4 * vsn_common::model::PARAMETER_COUNT;
    let reply_bytes = push_bytes;
    let cluster = options.cluster;
    let mut schedule = Schedule::default();
    // The first rollouts are acted before they are timed: their rows are their own.
    for machine in &mut machines {
        machine.rollout = Some((first.clone(), Stage::Started));
    }
    machines.par_iter_mut().for_each(Machine::act);
    for (m, machine) in machines.iter_mut().enumerate() {
        let rows = machine.last_rows.max(agent_steps);
        schedule.at(nanos(cluster.rollout(rows, &mut machine.rng)), Event::RolloutDone(m));
    }
    let mut learner_free: Nanos = 0;
    let mut answers: Vec<(Origin, oneshot::Receiver<Result<Outcome, tonic::Status>>)> = Vec::new();
    let mut due: Option<(Nanos, Due)> = None;
    let board = options.tensorboard.then(|| {
        let _ = super::run_files::set_aside_events(&dir.join(super::TENSORBOARD_DIR));
        super::board::StartEvents::create(dir, 0, &config_text)
            .map_err(|error| tracing::warn!(%error, "cannot write TensorBoard events; the emulation goes on without"))
            .ok()
    });
    let mut metrics = MetricsFile::create(&dir.join(METRICS_FILE), board.flatten())?;
    let mut next_record = options.record_every_s;
    let end = options.virtual_seconds.map(|s| nanos(Duration::from_secs_f64(s)));
    let mut now: Nanos = 0;
    // Pushes that reached the learner and wait to be taken.
    let mut line: usize = 0;

    while let Some(next) = schedule.peek_time() {
        if end.is_some_and(|end| next > end) {
            now = end.expect("checked");
            break;
        }
        if options.gradients.is_some_and(|g| counters.pushes_applied.load(Ordering::Relaxed) >= g) {
            break;
        }
        while next as f64 / 1e9 >= next_record {
            metrics.write(&counters, next_record, wall.elapsed().as_secs_f64())?;
            next_record += options.record_every_s;
        }
        let (time, event) = schedule.pop().expect("peeked");
        now = time;
        match event {
            Event::RolloutDone(m) => {
                if !matches!(machines[m].rollout, Some((_, Stage::Computed(_)))) {
                    // Every rollout under way is acted and its gradient computed now, in parallel: each
                    // machine's inputs are fixed when its rollout starts, and each draws from its own generators.
                    machines.par_iter_mut().for_each(Machine::compute);
                }
                let machine = &mut machines[m];
                let (weights, result) = machine.finish();
                let norm = global_norm(&result.gradient);
                let push = Accepted {
                    actor_id: machine.actor_id.clone(),
                    client: machine.client.clone(),
                    gradient: result.gradient,
                    norm,
                    base_version: weights.version,
                    stats: result.stats,
                    id: None,
                    paths: Vec::new(),
                    slot: None,
                    relayed: Vec::new(),
                };
                machine.in_flight += 1;
                if options.hosts == 0 {
                    let arrives = time + nanos(cluster.transfer(push_bytes));
                    schedule.at(arrives, Event::PushArrives(Box::new(push), Origin::Machine(m)));
                } else {
                    let arrives = time + nanos(cluster.host_transfer(push_bytes));
                    schedule.at(arrives, Event::RelayArrives(m % options.hosts, Box::new(push), m));
                }
                if machine.in_flight > options.pushes_in_flight {
                    machine.waiting = true;
                } else {
                    start_rollout(machine, m, time, agent_steps, &cluster, &mut schedule);
                }
            }
            Event::PushArrives(push, from) => {
                // The learner takes pushes one at a time; those not yet taken are its line.
                line += 1;
                let cost = nanos(cluster.learner_take(push.relayed.len()));
                learner_busy += cost;
                learner_free = learner_free.max(time) + cost;
                schedule.at(learner_free, Event::LearnerTakes(push, from));
            }
            Event::LearnerTakes(push, from) => {
                if let Origin::Relay(r, _) = from {
                    relays[r].carried.0 += 1;
                    relays[r].carried.1 += push.relayed.len() as u64;
                }
                let (reply, answer) = oneshot::channel();
                answers.push((from, answer));
                let before = counters.updates_applied.load(Ordering::Relaxed);
                line -= 1;
                applier.arrive(*push, reply, at(time));
                while {
                    let target = applier.target(at(time));
                    applier.ready(target, line)
                } {
                    applier.apply_batch(at(time))?;
                }
                learner_free = charge_updates(&counters, before, time.max(learner_free), &cluster, &mut learner_busy);
            }
            Event::Due(when, why) => {
                if due != Some((when, why)) {
                    continue;
                }
                let before = counters.updates_applied.load(Ordering::Relaxed);
                applier.act_on(why, at(time))?;
                learner_free = charge_updates(&counters, before, time.max(learner_free), &cluster, &mut learner_busy);
            }
            Event::RelayArrives(r, push, m) => {
                let relay = &mut relays[r];
                let cost = nanos(Duration::from_secs_f64(cluster.relay_push_s));
                relay.busy += cost;
                relay.free = relay.free.max(time) + cost;
                schedule.at(relay.free, Event::RelayTakes(r, push, m));
            }
            Event::RelayTakes(r, mut push, m) => {
                // Clipped as the relay clips each gradient before it adds it to a sum.
                clip_to_norm(&mut push.gradient, push.norm, max_grad_norm);
                if let Err((_, status)) = relays[r].sums.add(*push, lineage.clone(), m, at(time)) {
                    bail!("the emulated relay {r} refused machine {m}'s push: {status}");
                }
                send_sums(&mut relays[r], time, base, &lineage, &cluster, push_bytes, &mut schedule)?;
            }
            Event::RelayDue(r, when) => {
                if relays[r].due != Some(when) {
                    continue;
                }
                relays[r].due = None;
                send_sums(&mut relays[r], time, base, &lineage, &cluster, push_bytes, &mut schedule)?;
            }
            Event::SumAnswered(r, sequence, reply, weights) => {
                let relay = &mut relays[r];
                if weights.version > relay.weights.version {
                    relay.weights = weights;
                }
                for (m, answer) in relay.sums.answered(sequence, Ok(reply), at(time)) {
                    if let Err(status) = answer {
                        bail!("the emulated relay {r} refused machine {m}'s push: {status}");
                    }
                    let arrives = time + nanos(cluster.host_transfer(reply_bytes));
                    schedule.at(arrives, Event::ReplyArrives(m, relay.weights.clone()));
                }
                send_sums(relay, time, base, &lineage, &cluster, push_bytes, &mut schedule)?;
            }
            Event::ReplyArrives(m, weights) => {
                let machine = &mut machines[m];
                machine.in_flight -= 1;
                if weights.version > machine.weights.version {
                    machine.weights = weights;
                }
                if machine.waiting && machine.in_flight <= options.pushes_in_flight {
                    machine.waiting = false;
                    start_rollout(machine, m, time, agent_steps, &cluster, &mut schedule);
                }
            }
        }
        if let Some(failed) = applier.writer_failure() {
            return Err(failed.into());
        }
        // Answers leave when the learner is done with the update that made them.
        answers.retain_mut(|(from, answer)| match answer.try_recv() {
            Ok(Ok(outcome)) => {
                let arrives = learner_free.max(time) + nanos(cluster.transfer(reply_bytes));
                let event = match *from {
                    Origin::Machine(m) => Event::ReplyArrives(m, outcome.snapshot),
                    Origin::Relay(r, sequence) => Event::SumAnswered(r, sequence, outcome.reply, outcome.snapshot),
                };
                schedule.at(arrives, event);
                false
            }
            Ok(Err(status)) => panic!("the emulated learner refused a push: {status}"),
            Err(oneshot::error::TryRecvError::Empty) => true,
            Err(oneshot::error::TryRecvError::Closed) => panic!("a push was dropped unanswered"),
        });
        // The apply thread's next due time, as its loop would wait for it.
        let target = applier.target(at(time));
        let wanted = applier.due(target).map(|(instant, why)| (nanos(instant.saturating_duration_since(base)), why));
        if wanted != due {
            due = wanted;
            if let Some((when, why)) = due {
                schedule.at(when.max(time), Event::Due(when, why));
            }
        }
    }
    let virtual_s = now as f64 / 1e9;
    metrics.write(&counters, virtual_s, wall.elapsed().as_secs_f64())?;
    // What is gathered is applied before the final checkpoint, as at a learner's stop.
    applier.drain(at(now))?;
    let state = applier.finish()?;
    let record = counters.record(virtual_s, &mut CaptureMark::default());
    let updates = record.updates.max(1);
    // Busy time is charged as work is queued: what is queued past the end is not the run's.
    let share = |busy: Nanos, free: Nanos| match now {
        0 => 0.0,
        _ => busy.saturating_sub(free.saturating_sub(now)) as f64 / now as f64,
    };
    let relay_busy = relays.iter().map(|relay| share(relay.busy, relay.free)).sum::<f64>() / relays.len().max(1) as f64;
    let (relay_sums, relay_gradients) =
        relays.iter().fold((0, 0), |(s, g), relay| (s + relay.carried.0, g + relay.carried.1));
    let summary = EmulateSummary {
        machines: options.machines,
        hosts: options.hosts,
        relay_sums,
        relay_gradients,
        learner_utilisation: share(learner_busy, learner_free),
        relay_utilisation: relay_busy,
        virtual_s,
        wall_s: wall.elapsed().as_secs_f64(),
        gradients: record.pushes_applied,
        updates: record.updates,
        pushes: record.pushes_received,
        mean_staleness: counters.staleness_sum() / record.pushes_applied.max(1) as f64,
        mean_batch: record.pushes_applied as f64 / updates as f64,
        batches_at_deadline: counters.batches_at_deadline.load(Ordering::Relaxed),
        cluster,
    };
    let json = serde_json::to_string_pretty(&summary)?;
    run_dir::write_atomic(&dir.join("emulation.json"), json.as_bytes())
        .with_context(|| format!("cannot write {}", dir.join("emulation.json").display()))?;
    Ok((state, summary))
}

/// The seed of machine `m`'s actor, as `learner train` seeds its actors from the run's seed.
fn actor_seed(seed: u64, m: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(m as u64 + 1)
}

/// Starts `machine`'s next rollout at `time` from the newest weights it has; its gradient is computed when needed,
/// its time is its previous rollout's rows' (at least one row an agent step).
fn start_rollout(
    machine: &mut Machine,
    m: usize,
    time: Nanos,
    agent_steps: u64,
    cluster: &ClusterModel,
    schedule: &mut Schedule,
) {
    machine.rollout = Some((machine.weights.clone(), Stage::Started));
    let rows = machine.last_rows.max(agent_steps);
    schedule.at(time + nanos(cluster.rollout(rows, &mut machine.rng)), Event::RolloutDone(m));
}

/// The learner's time after the updates applied since `before` (counted in `counters`), starting at `from`; the
/// time is added to `busy`.
fn charge_updates(counters: &Counters, before: u64, from: Nanos, cluster: &ClusterModel, busy: &mut Nanos) -> Nanos {
    let applied = counters.updates_applied.load(Ordering::Relaxed) - before;
    let cost = nanos(Duration::from_secs_f64(cluster.learner_update_s * applied as f64));
    *busy += cost;
    from + cost
}

/// Sends every sum relay `r` is ready to send at `time` (as the relay's task would on waking), each over its link
/// to the learner as one push that names its members, and schedules the relay's next wake.
fn send_sums(
    relay: &mut Relay,
    time: Nanos,
    base: Instant,
    lineage: &[u8],
    cluster: &ClusterModel,
    push_bytes: usize,
    schedule: &mut Schedule,
) -> Result<()> {
    let (now, r) = (base + Duration::from_nanos(time), relay.index);
    relay.sums.unpark(now);
    while relay.sums.ready(now) {
        let mut refused = Vec::new();
        let sum = relay.sums.take(lineage, &mut refused);
        if let Some((m, Err(status))) = refused.pop() {
            bail!("the emulated relay {r} refused machine {m}'s push: {status}");
        }
        let Some(sum) = sum else { continue };
        let relayed: Vec<RelayedMember> = relay
            .sums
            .members(sum.sequence)
            .map(|member| RelayedMember {
                actor_id: member.actor_id.clone(),
                base_version: member.base_version,
                stats: member.stats,
                norm: member.norm,
                id: None,
                paths: Vec::new(),
            })
            .collect();
        let push = Accepted {
            actor_id: relay.actor_id.clone(),
            client: relay.client.clone(),
            norm: global_norm(&sum.gradient),
            gradient: sum.gradient,
            base_version: sum.base_version,
            stats: member_totals(&relayed),
            // A sum carries the relay's own push identity, as `learner relay`'s do: the learner keys a deferred
            // sum by it, so that every waiting sum is offered to the next batch, not one a relay a batch.
            id: Some(super::dedup::PushId {
                client: relay.client.clone(),
                session: relay.actor_id.as_bytes().to_vec(),
                sequence: sum.sequence,
            }),
            paths: Vec::new(),
            slot: None,
            relayed,
        };
        let arrives = time + nanos(cluster.transfer(push_bytes));
        schedule.at(arrives, Event::PushArrives(Box::new(push), Origin::Relay(r, sum.sequence)));
    }
    let wake = relay.sums.wake(now).map(|at| nanos(at.saturating_duration_since(base)).max(time));
    if wake != relay.due {
        relay.due = wake;
        if let Some(when) = wake {
            schedule.at(when, Event::RelayDue(r, when));
        }
    }
    Ok(())
}

/// `metrics.jsonl` of an emulated run: the learner's records at virtual seconds, with the wall seconds beside;
/// and the same records in a TensorBoard event file, when one is open.
struct MetricsFile {
    file: std::io::BufWriter<std::fs::File>,
    mark: CaptureMark,
    board: Option<super::board::StartEvents>,
}

impl MetricsFile {
    fn create(path: &Path, board: Option<super::board::StartEvents>) -> Result<Self> {
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        Ok(Self { file: std::io::BufWriter::new(file), mark: CaptureMark::default(), board })
    }

    fn write(&mut self, counters: &Counters, virtual_s: f64, wall_s: f64) -> Result<()> {
        use std::io::Write;
        let record = MetricsRecord { wall_s: Some(wall_s), ..counters.record(virtual_s, &mut self.mark) };
        writeln!(self.file, "{}", serde_json::to_string(&record)?)?;
        self.file.flush()?;
        if let Some(board) = &mut self.board
            && let Err(error) = board.record(&record)
        {
            tracing::warn!(%error, "cannot write TensorBoard events; the emulation goes on without");
            self.board = None;
        }
        Ok(())
    }
}

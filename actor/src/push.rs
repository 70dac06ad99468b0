//! The push loop of one connection: rollouts on a blocking thread, each gradient pushed with its identity, up to
//! `pushes_in_flight` travelling while the next rollout runs, the newest weights taken from the replies, and
//! what the learner did with each push counted.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tonic::Code;
use vsn_common::a3c::{A3cWorker, RolloutStats};
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::{Codec, GradientPush, PushId, Weights};

use crate::client::{Client, VersionedWeights, decode_weights, fetch_weights, is_transient};
use crate::{ActorOptions, ActorSummary};

/// The identities of this process's pushes: one session for the process, a sequence number per gradient. A push
/// sent again keeps its identity, so the learner applies it at most once.
pub(crate) struct PushIdentity {
    session: Vec<u8>,
    next: u64,
}

impl PushIdentity {
    /// A session unique to this process.
    pub(crate) fn new() -> Self {
        Self { session: vsn_common::unique_bytes(), next: 0 }
    }

    /// The session of every push of this process, as the actor registers it.
    pub(crate) fn session(&self) -> &[u8] {
        &self.session
    }

    /// The next push's identity.
    fn next(&mut self) -> PushId {
        self.next += 1;
        PushId { session: self.session.clone().into(), sequence: self.next }
    }
}

/// One registered connection to the learner: the client, the task that holds the presence stream, and the
/// newest weights the actor has.
pub(crate) struct Connection {
    pub(crate) client: Client,
    pub(crate) presence: tokio::task::JoinHandle<()>,
    pub(crate) weights: Arc<VersionedWeights>,
    /// Pushes that may travel unanswered while a rollout runs: [`ActorOptions::pushes_in_flight`], or 0 in a
    /// reproducible run.
    pub(crate) pushes_in_flight: usize,
}

/// How a connection's push loop ended.
pub(crate) enum PushOutcome {
    /// Stopped or `max_pushes` reached: the actor is done.
    Done,
    /// The learner went away or restarted: register again.
    Reconnect,
}

/// What became of one push.
pub(crate) enum PushAnswer {
    /// The learner answered: applied, dropped, or refused in a way the actor goes on from; with the newest
    /// weights when the reply carried them.
    Answered(Option<Weights>),
    /// The connection failed, or the learner went back to an older checkpoint: register again; the push is kept
    /// and sent again unless the learner's version is now older than its base (see [`run`]).
    Reconnect,
}

/// Sends one push and counts what the learner did with it in `summary`.
pub(crate) async fn send(client: &mut Client, push: &GradientPush, summary: &mut ActorSummary) -> Result<PushAnswer> {
    match client.push_gradients(push.clone()).await {
        Ok(reply) => {
            let reply = reply.into_inner();
            if reply.duplicate {
                tracing::info!(
                    applied = reply.applied,
                    version = reply.version,
                    "push sent again had been settled already"
                );
            }
            if reply.applied {
                summary.applied += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "applied").increment(1);
            } else {
                summary.dropped += 1;
                metrics::counter!("vsn_actor_pushes_total", "outcome" => "stale").increment(1);
            }
            Ok(PushAnswer::Answered(reply.weights))
        }
        Err(status) if is_transient(&status) => {
            tracing::info!(%status, "push failed; reconnecting");
            Ok(PushAnswer::Reconnect)
        }
        Err(status) if status.code() == Code::ResourceExhausted => {
            // Over the learner's per-actor push rate: this gradient is lost, the next one waits a little.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "rate_limited").increment(1);
            tracing::warn!(status = %status.message(), "push refused for rate; slowing down");
            tokio::time::sleep(Duration::from_millis(500)).await;
            Ok(PushAnswer::Answered(None))
        }
        Err(status) if status.code() == Code::FailedPrecondition => {
            // The learner is at an older version than these weights: it restarted from a checkpoint while the
            // channel reconnected underneath. The gradient is meaningless now; register again.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "version_gone").increment(1);
            tracing::info!(status = %status.message(), "the learner restarted or went back to an older checkpoint; reconnecting");
            Ok(PushAnswer::Reconnect)
        }
        Err(status) if status.code() == Code::OutOfRange => {
            // A gradient norm over the learner's limit: one bad rollout, not a broken actor.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "norm_refused").increment(1);
            tracing::warn!(status = %status.message(), "gradient refused; going on");
            Ok(PushAnswer::Answered(None))
        }
        Err(status) if status.code() == Code::PermissionDenied => {
            // A relay's member not registered through it (a relay restarted, a registration expired): register
            // again, through whatever address answers, and send the push again.
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "not_registered").increment(1);
            tracing::warn!(status = %status.message(), "push refused as not registered; registering again");
            tokio::time::sleep(Duration::from_secs(1)).await;
            Ok(PushAnswer::Reconnect)
        }
        Err(status) if status.code() == Code::Unauthenticated => {
            bail!("the learner refused the actor's credential: {}", status.message())
        }
        Err(status) => {
            // A gradient refused (its statistics, its identity, a relay's sum that could not be taken): this one is
            // lost, the actor goes on after a pause and says why.
            summary.dropped += 1;
            metrics::counter!("vsn_actor_pushes_total", "outcome" => "refused").increment(1);
            tracing::warn!(code = ?status.code(), status = %status.message(), "gradient refused; going on");
            tokio::time::sleep(Duration::from_millis(500)).await;
            Ok(PushAnswer::Answered(None))
        }
    }
}

/// Who pushes and how it wants its weights, for the tasks that push and fetch.
#[derive(Debug, Clone)]
pub(crate) struct Identity {
    /// The actor id the learner knows the actor by.
    actor_id: String,
    /// The codec of the weights it asks for.
    codec: Codec,
}

/// What one push, sent and answered, left: its counts, and the newest weights or the push back to resend.
pub(crate) struct PushResult {
    /// What the learner did with it (one of `applied`, `dropped`), to add to the actor's summary.
    counts: ActorSummary,
    /// How it ended.
    next: AfterPush,
}

/// How a settled push ended.
pub(crate) enum AfterPush {
    /// Answered; the newest weights the learner gave with the answer (or fetched after it).
    Weights(Arc<VersionedWeights>),
    /// The connection broke: register again and resend this push.
    Resend(Box<GradientPush>),
}

/// Sends `push` and takes the newest weights: from the reply, or fetched when the reply carried none (`held`
/// tells the learner what the actor has, so that an unchanged version costs no parameters). Runs as a task of
/// its own while the next rollout goes on.
pub(crate) async fn push_and_refresh(
    mut client: Client,
    who: Identity,
    push: GradientPush,
    held: Arc<VersionedWeights>,
) -> Result<PushResult> {
    let mut counts = ActorSummary::default();
    let next = match send(&mut client, &push, &mut counts).await? {
        PushAnswer::Reconnect => AfterPush::Resend(Box::new(push)),
        PushAnswer::Answered(Some(weights)) => AfterPush::Weights(decode_weights(&weights)?),
        PushAnswer::Answered(None) => match fetch_weights(&mut client, &who.actor_id, who.codec, Some(&held)).await? {
            Ok(weights) => AfterPush::Weights(weights),
            Err(status) if is_transient(&status) => AfterPush::Resend(Box::new(push)),
            Err(status) => bail!("the learner refused to send weights: {}", status.message()),
        },
    };
    Ok(PushResult { counts, next })
}

/// The pushes of one connection still waiting for their answers, oldest first, at most
/// [`ActorOptions::pushes_in_flight`] of them while a rollout runs.
pub(crate) struct InFlight {
    tasks: VecDeque<tokio::task::JoinHandle<Result<PushResult>>>,
    /// Pushes whose connection broke, to send again after registering.
    resend: Vec<GradientPush>,
}

impl InFlight {
    pub(crate) fn new() -> Self {
        Self { tasks: VecDeque::new(), resend: Vec::new() }
    }

    /// Sends `push` over the connection as a task of its own, the newest of those in flight.
    fn send(&mut self, connection: &Connection, who: &Identity, push: GradientPush) {
        let task = push_and_refresh(connection.client.clone(), who.clone(), push, connection.weights.clone());
        self.tasks.push_back(tokio::spawn(task));
    }

    /// Waits for the oldest push and takes what it left: the counts into `summary`, newer weights into the
    /// connection. Returns false when there was none.
    async fn settle_oldest(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<bool> {
        let Some(task) = self.tasks.pop_front() else { return Ok(false) };
        let settled = task.await.context("a push task panicked")??;
        summary.applied += settled.counts.applied;
        summary.dropped += settled.counts.dropped;
        match settled.next {
            // Answers can overtake one another; keep the newest weights.
            AfterPush::Weights(weights) if weights.version >= connection.weights.version => {
                connection.weights = weights
            }
            AfterPush::Weights(_) => {}
            AfterPush::Resend(push) => self.resend.push(*push),
        }
        Ok(true)
    }

    /// Settles the pushes already answered, without waiting.
    async fn settle_answered(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<()> {
        while self.tasks.front().is_some_and(|task| task.is_finished()) {
            self.settle_oldest(connection, summary).await?;
        }
        Ok(())
    }

    /// Waits for every push; returns the ones to send again.
    async fn drain(&mut self, connection: &mut Connection, summary: &mut ActorSummary) -> Result<Vec<GradientPush>> {
        while self.settle_oldest(connection, summary).await? {}
        Ok(std::mem::take(&mut self.resend))
    }
}

/// Pushes over one registered connection: the gradients left over from a broken connection first, then one
/// rollout after another from the newest weights, each rollout running while up to
/// [`ActorOptions::pushes_in_flight`] earlier pushes travel, until the actor is done or must reconnect.
pub(crate) async fn push_loop(
    options: &ActorOptions,
    worker_slot: &mut Option<A3cWorker>,
    connection: &mut Connection,
    stop: &AtomicBool,
    summary: &mut ActorSummary,
    pending: &mut Vec<GradientPush>,
    identity: &mut PushIdentity,
) -> Result<PushOutcome> {
    let who = Identity { actor_id: options.actor_id.clone(), codec: options.codec };
    let mut in_flight = InFlight::new();
    // Left over from a broken connection: one at a time, in the order they were computed.
    let mut leftover = std::mem::take(pending).into_iter();
    while let Some(push) = leftover.next() {
        in_flight.send(connection, &who, push);
        in_flight.settle_oldest(connection, summary).await?;
        if !in_flight.resend.is_empty() {
            in_flight.resend.extend(leftover);
            *pending = in_flight.resend;
            return Ok(PushOutcome::Reconnect);
        }
    }
    let mut loaded_version = None;
    let outcome = loop {
        let sent = summary.applied + summary.dropped + in_flight.tasks.len() as u64;
        if stop.load(Ordering::Relaxed) || options.max_pushes.is_some_and(|m| sent >= m) {
            break PushOutcome::Done;
        }
        if connection.presence.is_finished() {
            // The presence stream ended (the learner restarted, say) while pushes may still get through: tonic's
            // channel reconnects on its own, the stream does not. Register again, so the learner counts this
            // actor and any gradient in doubt is settled.
            tracing::info!("presence stream ended; reconnecting");
            break PushOutcome::Reconnect;
        }
        if !in_flight.resend.is_empty() {
            break PushOutcome::Reconnect;
        }
        let weights = connection.weights.clone();
        let mut worker = worker_slot.take().expect("the worker exists");
        let (version, schedule) = (weights.version, weights.schedule);
        let weights_lineage = weights.lineage.clone();
        let started = std::time::Instant::now();
        // The rollout is CPU work: run it off the async threads, while the pushes in flight travel.
        let (worker, result) = tokio::task::spawn_blocking(move || {
            if loaded_version != Some(version) {
                worker.set_weights(&weights.params).expect("decoded weights have the model's length");
            }
            let result = worker.rollout_for(schedule);
            (worker, result)
        })
        .await
        .context("the rollout thread panicked")?;
        *worker_slot = Some(worker);
        loaded_version = Some(version);
        record_rollout(&result.stats, started.elapsed());
        let push = GradientPush {
            actor_id: options.actor_id.clone(),
            fingerprint: Some(fingerprint(options.codec)),
            base_version: version,
            gradient: codec::encode(&result.gradient, options.codec).into(),
            stats: Some((&result.stats).into()),
            reply_with_weights: true,
            id: Some(identity.next()),
            lineage: weights_lineage,
            relayed: None,
        };
        in_flight.settle_answered(connection, summary).await?;
        in_flight.send(connection, &who, push);
        // At most `pushes_in_flight` stay unanswered while the next rollout runs (none: wait for this one).
        while in_flight.tasks.len() > connection.pushes_in_flight {
            in_flight.settle_oldest(connection, summary).await?;
        }
    };
    // Every push sent is settled before the loop ends, so none is lost and the summary counts them all.
    *pending = in_flight.drain(connection, summary).await?;
    Ok(if pending.is_empty() { outcome } else { PushOutcome::Reconnect })
}

/// Exports what only the actor knows of one rollout: how long it took and the env steps it computed (used or
/// not). What the gradients taught (episodes, captures, the gradient norm) is the learner's to export, once,
/// for the gradients it used (`vsn_learner_*`).
pub(crate) fn record_rollout(stats: &RolloutStats, took: Duration) {
    metrics::histogram!("vsn_actor_rollout_seconds").record(took.as_secs_f64());
    metrics::counter!("vsn_actor_env_steps_total").increment(stats.agent_steps);
}

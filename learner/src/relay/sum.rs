//! The relay's sum task: [`Sums`] (the relay's sums as a state machine, `server::sums`) driven at wall-clock
//! instants, its sums sent to the learner over gRPC (up to `SumRule::in_flight` at once, each sent again while
//! the learner is away), its members' pushes answered from the learner's replies with the weights the relay
//! holds.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot, watch};
use tonic::{Code, Status};
use vsn_proto::codec;
use vsn_proto::v1::{Codec, GradientPush, PushId, PushReply, RelayedGradient, RelayedSum, RolloutStats};

use super::upstream::{Upstream, is_transient};
use crate::server::sums::{Answer, Sums};
use crate::server::validate::Accepted;

pub use crate::server::sums::SumRule;

/// Where a member's answer goes, and whether its push asked for the newest weights.
type AnswerTo = (oneshot::Sender<Answer>, bool);

/// One validated push handed to the sum task.
pub(super) struct Gradient {
    /// Validated, its gradient clipped to the run's `max_grad_norm`.
    pub(super) accepted: Accepted,
    /// The lineage it was validated against.
    pub(super) lineage: bytes::Bytes,
    /// Whether the actor asked for the newest weights in the reply.
    pub(super) with_weights: bool,
    pub(super) reply: oneshot::Sender<Answer>,
}

/// The sum task's state: the sums, their pushes to the learner under way, and the relay's push identity.
struct Summer {
    upstream: Arc<Upstream>,
    codec: Codec,
    sums: Sums<AnswerTo>,
    /// The pushes of the sums in flight, each giving its sequence and the learner's answer.
    tasks: tokio::task::JoinSet<(u64, Answer)>,
    /// The relay's own push identity: a session for the process, the sequence a sum's.
    session: bytes::Bytes,
    stop: watch::Receiver<bool>,
}

/// Runs the sum task until `stop` (or until every handler is gone).
pub(super) async fn run(
    upstream: Arc<Upstream>,
    mut gradients: mpsc::Receiver<Gradient>,
    rule: SumRule,
    stop: watch::Receiver<bool>,
) {
    let mut summer = Summer::new(upstream, rule, stop.clone());
    let mut stopping = stop;
    loop {
        let now = Instant::now();
        summer.sums.unpark(now);
        if summer.sums.ready(now) {
            summer.send();
            continue;
        }
        let wake = summer.sums.wake(now);
        let mut tasks = std::mem::take(&mut summer.tasks);
        let sleep = async {
            match wake {
                Some(at) => tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await,
                None => std::future::pending().await,
            }
        };
        let done = async {
            match tasks.is_empty() {
                false => tasks.join_next().await,
                true => std::future::pending().await,
            }
        };
        tokio::select! {
            gradient = gradients.recv() => {
                summer.tasks = tasks;
                match gradient {
                    Some(gradient) => summer.add(gradient, Instant::now()),
                    None => break,
                }
            }
            done = done => {
                summer.tasks = tasks;
                match done {
                    Some(Ok((sequence, result))) => summer.answer(sequence, result).await,
                    Some(Err(error)) => tracing::error!(%error, "a relay's push task failed"),
                    None => {}
                }
            }
            () = sleep => summer.tasks = tasks,
            () = async { let _ = stopping.wait_for(|stopped| *stopped).await; } => {
                summer.tasks = tasks;
                break;
            }
        }
    }
    gradients.close();
    summer.finish(&mut gradients).await;
}

impl Summer {
    /// A summer with nothing pending, in the upstream's codec, with a push session of its own.
    fn new(upstream: Arc<Upstream>, rule: SumRule, stop: watch::Receiver<bool>) -> Summer {
        let codec = Codec::try_from(upstream.fingerprint.codec).unwrap_or(Codec::F32Le);
        Summer {
            upstream,
            codec,
            sums: Sums::new(rule),
            tasks: tokio::task::JoinSet::new(),
            session: vsn_common::unique_bytes().into(),
            stop,
        }
    }

    /// Takes a validated gradient arriving at `now`; a push the relay cannot hold is answered with why.
    fn add(&mut self, gradient: Gradient, now: Instant) {
        let Gradient { accepted, lineage, with_weights, reply } = gradient;
        if let Err(((reply, _), status)) = self.sums.add(accepted, lineage, (reply, with_weights), now) {
            let _ = reply.send(Err(status));
        }
    }

    /// Sends the gathered gradients as one sum.
    fn send(&mut self) {
        let session = self.upstream.session();
        let mut refused = Vec::new();
        let sum = self.sums.take(&session.lineage, &mut refused);
        self.deliver(refused);
        let Some(sum) = sum else { return };
        let relayed: Vec<RelayedGradient> = self
            .sums
            .members(sum.sequence)
            .map(|accepted| RelayedGradient {
                actor_id: accepted.actor_id.clone(),
                base_version: accepted.base_version,
                stats: Some(RolloutStats::from(&accepted.stats)),
                norm: accepted.norm,
                id: accepted.id.as_ref().map(|id| PushId { session: id.session.clone().into(), sequence: id.sequence }),
            })
            .collect();
        let members = relayed.len();
        let push = GradientPush {
            actor_id: self.upstream.relay_id.clone(),
            fingerprint: Some(self.upstream.fingerprint.clone()),
            base_version: sum.base_version,
            gradient: codec::encode(&sum.gradient, self.codec).into(),
            stats: None,
            reply_with_weights: true,
            id: Some(PushId { session: self.session.clone(), sequence: sum.sequence }),
            lineage: session.lineage.clone(),
            relayed: Some(RelayedSum { members: relayed }),
        };
        metrics::counter!("vsn_relay_sums_sent_total").increment(1);
        metrics::histogram!("vsn_relay_sum_gradients").record(members as f64);
        let (upstream, stop, sequence) = (self.upstream.clone(), self.stop.clone(), sum.sequence);
        self.tasks.spawn(async move { (sequence, push_sum(upstream, push, stop).await) });
    }

    /// Answers the members of sum `sequence` from the learner's reply (or refusal).
    async fn answer(&mut self, sequence: u64, result: Answer) {
        match &result {
            Ok(reply) => {
                if let Some(weights) = &reply.weights {
                    self.upstream.offer_weights(weights);
                }
                self.upstream.saw_version(reply.version);
            }
            Err(status) => {
                let gradients = self.sums.members(sequence).count();
                tracing::warn!(code = ?status.code(), status = %status.message(), gradients, "the learner refused a sum; its pushes are told why");
                if status.code() == Code::FailedPrecondition
                    && let Err(error) = self.upstream.register_again().await
                {
                    tracing::warn!(%error, "the relay could not register with the learner again");
                }
            }
        }
        let answers = self.sums.answered(sequence, result, Instant::now());
        self.deliver(answers);
    }

    /// Sends each answer to its push, with the weights the relay holds where the push asked for them.
    fn deliver(&self, answers: Vec<(AnswerTo, Answer)>) {
        if answers.is_empty() {
            return;
        }
        let weights = self.upstream.weights();
        for ((reply, with_weights), answer) in answers {
            let answer =
                answer.map(|reply| PushReply { weights: if with_weights { weights.clone() } else { None }, ..reply });
            let _ = reply.send(answer);
        }
    }

    /// At a stop: what no sum holds is answered UNAVAILABLE, so that its actors send it again wherever they
    /// reconnect; the sums in flight are waited for a moment.
    async fn finish(mut self, gradients: &mut mpsc::Receiver<Gradient>) {
        let stopping = Status::unavailable("the relay is stopping: send the push again");
        while let Ok(gradient) = gradients.try_recv() {
            let _ = gradient.reply.send(Err(stopping.clone()));
        }
        for (reply, _) in self.sums.drain_waiting() {
            let _ = reply.send(Err(stopping.clone()));
        }
        let grace = tokio::time::Instant::now() + super::SHUTDOWN_GRACE;
        while !self.tasks.is_empty() {
            match tokio::time::timeout_at(grace, self.tasks.join_next()).await {
                Ok(Some(Ok((sequence, result)))) => self.answer(sequence, result).await,
                Ok(_) => {}
                Err(_elapsed) => break,
            }
        }
        for (reply, _) in self.sums.drain_all() {
            let _ = reply.send(Err(stopping.clone()));
        }
    }
}

/// Sends one sum, and sends it again, with the same identity, while the learner is away or the connection
/// breaks (its reply may be what was lost: the learner then answers with the first outcome). At a stop it gives
/// up after the first failure.
async fn push_sum(
    upstream: Arc<Upstream>,
    push: GradientPush,
    stop: watch::Receiver<bool>,
) -> Result<PushReply, Status> {
    let mut delay = Duration::from_millis(50);
    loop {
        match upstream.client().push_gradients(push.clone()).await {
            Ok(reply) => return Ok(reply.into_inner()),
            Err(status) if is_transient(&status) && !*stop.borrow() => {
                metrics::counter!("vsn_relay_sums_resent_total").increment(1);
                tracing::info!(status = %status.message(), retry_in_ms = delay.as_millis() as u64, "the learner did not answer a sum; sending it again");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(2));
            }
            Err(status) => return Err(status),
        }
    }
}

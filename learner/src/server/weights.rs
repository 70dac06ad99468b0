//! Weight snapshots and their delivery: each version is encoded once and shared by every subscriber, and each
//! subscription forwards the newest version, skipping the ones a slow subscriber missed.

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};

use bytes::Bytes;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;
use vsn_artifacts::checkpoint::Checkpoint;
use vsn_proto::codec;
use vsn_proto::v1::{Codec, Weights};

use super::counters::Counters;
use super::shutdown::stopped;

/// The weights of one version, encoded once and shared by every subscriber.
pub(super) struct WeightSnapshot {
    /// The weight version.
    pub(super) version: u64,
    /// Gradients used when these weights were made.
    pub(super) gradients_used: u64,
    /// The schedules' position when these weights were made: the experience used, in pushes of the run config's
    /// size (`Checkpoint::schedule`); what the actors' loss and entropy schedules follow.
    pub(super) schedule: f64,
    /// The learner start's lineage.
    lineage: Bytes,
    f32_bytes: Bytes,
    /// Encoded on first request, once.
    bf16_bytes: OnceLock<Bytes>,
}

impl WeightSnapshot {
    /// Encodes straight from the parameters: the apply thread's hot path copies them once, into the bytes.
    pub(super) fn new(state: &Checkpoint, lineage: Bytes) -> Self {
        let f32_bytes = Bytes::from(codec::encode(&state.params, Codec::F32Le));
        let (version, gradients_used, schedule) = (state.version, state.updates, state.schedule);
        Self { version, gradients_used, schedule, lineage, f32_bytes, bf16_bytes: OnceLock::new() }
    }

    /// The parameters, decoded from the snapshot's f32 bytes.
    pub(super) fn params(&self) -> Vec<f32> {
        codec::decode(&self.f32_bytes, Codec::F32Le as i32, self.f32_bytes.len() / 4)
            .expect("the snapshot holds finite f32 values")
    }

    /// The message of this version in `codec`; the bytes are shared, not copied.
    pub(super) fn message(&self, codec: Codec) -> Weights {
        let parameters = match codec {
            Codec::Bf16Le => {
                self.bf16_bytes.get_or_init(|| Bytes::from(codec::encode(&self.params(), Codec::Bf16Le))).clone()
            }
            _ => self.f32_bytes.clone(),
        };
        Weights {
            version: self.version,
            codec: codec as i32,
            parameters,
            lineage: self.lineage.clone(),
            gradients_used: Some(self.gradients_used),
            schedule: Some(self.schedule),
        }
    }
}

/// The stream of a weight subscription.
pub(super) type WeightStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<Weights, Status>> + Send>>;

/// A stream of the newest weights in `codec`, now and after every update, until the subscriber goes or the
/// learner shuts down; with `presence_only`, a stream that sends nothing. Counts the subscriber in `counters`
/// while it is connected, and holds its client's stream `slot` until it ends.
pub(super) fn subscribe(
    slot: super::rate::StreamSlot,
    mut weights: watch::Receiver<Arc<WeightSnapshot>>,
    codec: Codec,
    presence_only: bool,
    actor_id: String,
    counters: Arc<Counters>,
    mut shutdown: watch::Receiver<bool>,
) -> WeightStream {
    // One slot: while a slow subscriber has not taken the last message, newer versions replace each other in
    // the watch channel instead of queueing.
    let (tx, rx) = mpsc::channel(1);
    tokio::spawn(async move {
        // Actors hold presence streams; full ones are observers'. Neither sizes a batch or weighs a client.
        let (open, gauge) = match presence_only {
            true => (&counters.presence_streams, "vsn_learner_actors_connected"),
            false => (&counters.full_streams, "vsn_learner_observers_connected"),
        };
        let connected = open.fetch_add(1, Ordering::Relaxed) + 1;
        metrics::gauge!(gauge).set(connected as f64);
        if presence_only {
            tokio::select! {
                _ = tx.closed() => {}
                _ = stopped(&mut shutdown) => {}
            }
        } else {
            forward(&mut weights, codec, &tx, &counters, &mut shutdown).await;
        }
        let open = if presence_only { &counters.presence_streams } else { &counters.full_streams };
        let connected = open.fetch_sub(1, Ordering::Relaxed) - 1;
        metrics::gauge!(gauge).set(connected as f64);
        tracing::debug!(actor = %actor_id, "weight stream ended");
        drop(slot);
    });
    Box::pin(ReceiverStream::new(rx))
}

/// The shortest time between two messages of one full stream: an observer gets the newest version at most this
/// often, so that full streams cost the learner a bounded share of its time and network card whatever the update
/// rate (actors take their weights from push replies, not from streams).
pub(super) const FULL_STREAM_INTERVAL: std::time::Duration = std::time::Duration::from_millis(100);

/// Sends the newest weights now and after every update, at most one message every [`FULL_STREAM_INTERVAL`]
/// (versions made meanwhile are skipped), until the subscriber goes or the learner shuts down.
async fn forward(
    weights: &mut watch::Receiver<Arc<WeightSnapshot>>,
    codec: Codec,
    tx: &mpsc::Sender<Result<Weights, Status>>,
    counters: &Counters,
    shutdown: &mut watch::Receiver<bool>,
) {
    weights.mark_changed();
    loop {
        tokio::select! {
            changed = weights.changed() => {
                if changed.is_err() { break; }
                let message = weights.borrow_and_update().message(codec);
                let bytes = message.parameters.len();
                tokio::select! {
                    sent = tx.send(Ok(message)) => match sent {
                        Ok(()) => counters.weights_sent(bytes),
                        Err(_) => break,
                    },
                    _ = stopped(shutdown) => break,
                }
                tokio::select! {
                    () = tokio::time::sleep(FULL_STREAM_INTERVAL) => {}
                    () = tx.closed() => break,
                    _ = stopped(shutdown) => break,
                }
            }
            // A subscriber gone between versions frees its stream (and its client's slot) now, not at the next one.
            () = tx.closed() => break,
            _ = stopped(shutdown) => break,
        }
    }
}

//! Learner capacity: gradient pushes per second that one `learner serve` process absorbs from many concurrent
//! actors, and what it sends per applied push, with the actors in this separate process so that their decoding
//! does not count against the learner (both processes still share the machine's cores).
//!
//! Each simulated actor does what a real one does between rollouts: it pushes a real A3C gradient (one of eight
//! computed at the start by rollouts of the default scenario, 4 bytes a parameter in f32, with their rollout statistics) as
//! computed from the newest weights it has, and takes the learner's new weights from the push reply (`reply`,
//! holding a presence-only stream as a real actor does, so the learner aggregates as it would for so many
//! actors); `stream` rows instead hold a full weight stream per actor and push without asking for weights (what
//! actors did before weights came with push replies), for comparison, up to the learner's bound on one host's
//! full streams (`MAX_FULL_STREAMS_PER_CLIENT`: these actors share one host). The learner runs with its default
//! staleness bound. Learner-side figures come from the learner's own Prometheus counters, read before and after
//! each window: pushes received, gradients used and dropped, updates, weight messages and weight bytes sent.
//!
//! `cargo build --release && cargo run --release -p vsn-tests --example push_capacity -- [SECONDS] [ACTORS,…]
//! [real|constant]`: `constant` pushes a constant 1e-6 gradient without statistics instead, as the benchmark
//! did before real gradients, for comparison on one machine.

// The actors' allocator, so that the simulated actors cost what real ones do.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use vsn_common::a3c::A3cWorker;
use vsn_common::model::PARAMETER_COUNT;
use vsn_learner::server::rate::MAX_FULL_STREAMS_PER_CLIENT;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush, RolloutStats, SubscribeRequest};
use vsn_tests::{LearnerProcess, metric};

async fn client(uri: &str) -> LearnerClient<tonic::transport::Channel> {
    let endpoint = vsn_proto::transport::tune(tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap());
    let channel = endpoint.connect().await.unwrap();
    LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// How the simulated actors take their weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Delivery {
    /// A full weight stream per actor; pushes without weights.
    Stream,
    /// Weights in each push reply; a presence-only stream per actor.
    Reply,
}

/// The learner's counters that the benchmark reads.
#[derive(Debug, Clone, Copy)]
struct LearnerCounters {
    received: f64,
    used: f64,
    updates: f64,
    messages: f64,
    bytes: f64,
}

fn read_counters(learner: &LearnerProcess) -> LearnerCounters {
    let text = learner.scrape();
    let read = |series: &str| metric(&text, series).unwrap_or(0.0);
    LearnerCounters {
        received: read("vsn_learner_pushes_received_total"),
        used: read("vsn_learner_gradients_used_total"),
        updates: read("vsn_learner_updates_applied_total"),
        messages: read("vsn_learner_weight_messages_sent_total"),
        bytes: read("vsn_learner_weight_bytes_sent_total"),
    }
}

/// One row: pushes received and gradients used per second, their share, pushes an update, weight messages and
/// weight MB the learner sent per push.
struct Row {
    pushes_per_s: f64,
    used_per_s: f64,
    used_share: f64,
    per_update: f64,
    messages_per_push: f64,
    mb_per_push: f64,
}

/// A constant gradient without statistics (the benchmark's earlier load).
fn constant_gradient() -> Vec<(bytes::Bytes, Option<RolloutStats>)> {
    vec![(codec::encode(&vec![1e-6; PARAMETER_COUNT], Codec::F32Le).into(), None)]
}

/// Eight real gradients of the default scenario and their rollout statistics, from fresh weights.
fn real_gradients() -> Vec<(bytes::Bytes, Option<RolloutStats>)> {
    let mut worker = A3cWorker::new(Default::default(), Default::default(), 1);
    (0..8)
        .map(|_| {
            let rollout = worker.rollout();
            (codec::encode(&rollout.gradient, Codec::F32Le).into(), Some((&rollout.stats).into()))
        })
        .collect()
}

async fn measure(
    seconds: f64,
    actors: usize,
    delivery: Delivery,
    gradients: &[(bytes::Bytes, Option<RolloutStats>)],
) -> Row {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(
        dir.path(),
        &[
            "--metrics",
            "127.0.0.1:0",
            "--max-push-rate",
            "0",
            "--max-host-push-rate",
            "0",
            "--checkpoint-every",
            "0",
            "--fresh",
            "--log-format",
            "json",
        ],
    );
    let uri = learner.uri();
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for index in 0..actors {
        let mut subscriber = client(&uri).await;
        let stop = stop.clone();
        tasks.push(tokio::spawn(async move {
            let presence_only = delivery == Delivery::Reply;
            let request =
                SubscribeRequest { actor_id: format!("bench-{index}"), codec: Codec::F32Le as i32, presence_only };
            let mut stream = subscriber.subscribe_weights(request).await.unwrap().into_inner();
            while !stop.load(Ordering::Relaxed) {
                match stream.message().await {
                    Ok(Some(weights)) => {
                        // Decode as an actor would, so a stream costs its subscriber what it costs a real one.
                        std::hint::black_box(codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).ok());
                    }
                    _ => break,
                }
            }
        }));
    }
    let start_gate = Arc::new(tokio::sync::Barrier::new(actors + 1));
    for index in 0..actors {
        let mut pusher = client(&uri).await;
        let (stop, gradients, gate) = (stop.clone(), gradients.to_vec(), start_gate.clone());
        tasks.push(tokio::spawn(async move {
            gate.wait().await;
            let mut version = 0;
            let mut next = index;
            while !stop.load(Ordering::Relaxed) {
                let (gradient, stats) = &gradients[next % gradients.len()];
                next += 1;
                let push = GradientPush {
                    actor_id: format!("bench-{index}"),
                    fingerprint: Some(fingerprint(Codec::F32Le)),
                    base_version: version,
                    gradient: gradient.clone(),
                    stats: *stats,
                    reply_with_weights: delivery == Delivery::Reply,
                    id: None,
                    lineage: Default::default(),
                    relayed: None,
                };
                let Ok(reply) = pusher.push_gradients(push).await else { break };
                let reply = reply.into_inner();
                version = reply.version;
                if let Some(weights) = reply.weights {
                    version = weights.version;
                    std::hint::black_box(codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).ok());
                }
            }
        }));
    }
    // Let every connection open and the first pushes through before the window starts.
    start_gate.wait().await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = read_counters(&learner);
    let start = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let after = read_counters(&learner);
    let elapsed = start.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for task in tasks {
        task.abort();
    }
    drop(learner);
    let received = (after.received - before.received).max(1.0);
    let used = after.used - before.used;
    Row {
        pushes_per_s: received / elapsed,
        used_per_s: used / elapsed,
        used_share: used / received,
        per_update: used / (after.updates - before.updates).max(1.0),
        messages_per_push: (after.messages - before.messages) / received,
        mb_per_push: (after.bytes - before.bytes) / received / 1e6,
    }
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let mut args = std::env::args().skip(1);
    let seconds: f64 = args.next().map_or(5.0, |s| s.parse().expect("SECONDS is a number"));
    let counts: Vec<usize> = args.next().map_or_else(
        || vec![1, 8, 16, 64, 256],
        |list| list.split(',').map(|n| n.parse().expect("ACTORS is a comma-separated list of counts")).collect(),
    );
    let gradients = match args.next().as_deref() {
        None | Some("real") => real_gradients(),
        Some("constant") => constant_gradient(),
        Some(other) => panic!("the load is real or constant, not {other:?}"),
    };
    println!(
        "| actors | delivery | pushes/s | gradients used/s | used | pushes an update | weight messages sent per push | weight MB sent per push |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for &actors in &counts {
        for delivery in [Delivery::Stream, Delivery::Reply] {
            // One host may hold only so many full weight streams open, and these actors share one host.
            if delivery == Delivery::Stream && actors > MAX_FULL_STREAMS_PER_CLIENT {
                continue;
            }
            let row = measure(seconds, actors, delivery, &gradients).await;
            println!(
                "| {actors} | {} | {:.0} | {:.0} | {:.1}% | {:.1} | {:.2} | {:.2} |",
                format!("{delivery:?}").to_lowercase(),
                row.pushes_per_s,
                row.used_per_s,
                100.0 * row.used_share,
                row.per_update,
                row.messages_per_push,
                row.mb_per_push
            );
        }
    }
}

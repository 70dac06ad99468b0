//! Learner capacity: gradient pushes per second that one `learner serve` process absorbs from many concurrent
//! actors, and what it sends per applied push, with the actors in this separate process so that their decoding
//! does not count against the learner (both processes still share the machine's cores).
//!
//! Each simulated actor does what a real one does between rollouts: it pushes a precomputed 0.7 MB f32 gradient
//! computed from the newest weights it has and takes the learner's new weights from the push reply (`reply`,
//! holding a presence-only stream as a real actor does); `stream` rows instead hold a full weight stream per
//! actor and push without asking for weights (what actors did before weights came with push replies), for
//! comparison. Learner-side figures come from the learner's own Prometheus counters, read before and after each
//! window: applied pushes, weight messages and weight bytes sent.
//!
//! `cargo build --release && cargo run --release -p vsn-tests --example push_capacity -- [SECONDS] [ACTORS,…]`

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush, SubscribeRequest};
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
    applied: f64,
    messages: f64,
    bytes: f64,
}

fn read_counters(learner: &LearnerProcess) -> LearnerCounters {
    let text = learner.scrape();
    let read = |series: &str| metric(&text, series).unwrap_or(0.0);
    LearnerCounters {
        applied: read("vsn_learner_updates_applied_total"),
        messages: read("vsn_learner_weight_messages_sent_total"),
        bytes: read("vsn_learner_weight_bytes_sent_total"),
    }
}

/// One row: applied pushes per second, weight messages and weight MB the learner sent per applied push.
struct Row {
    pushes_per_s: f64,
    messages_per_push: f64,
    mb_per_push: f64,
}

async fn measure(seconds: f64, actors: usize, delivery: Delivery) -> Row {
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
            "--max-staleness",
            "1000000000",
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
    let gradient: bytes::Bytes = codec::encode(&vec![1e-6; PARAMETER_COUNT], Codec::F32Le).into();
    let start_gate = Arc::new(tokio::sync::Barrier::new(actors + 1));
    for index in 0..actors {
        let mut pusher = client(&uri).await;
        let (stop, gradient, gate) = (stop.clone(), gradient.clone(), start_gate.clone());
        tasks.push(tokio::spawn(async move {
            gate.wait().await;
            let mut version = 0;
            while !stop.load(Ordering::Relaxed) {
                let push = GradientPush {
                    actor_id: format!("bench-{index}"),
                    fingerprint: Some(fingerprint(Codec::F32Le)),
                    base_version: version,
                    gradient: gradient.clone(),
                    stats: None,
                    reply_with_weights: delivery == Delivery::Reply,
                    id: None,
                    lineage: Default::default(),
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
    let applied = (after.applied - before.applied).max(1.0);
    Row {
        pushes_per_s: applied / elapsed,
        messages_per_push: (after.messages - before.messages) / applied,
        mb_per_push: (after.bytes - before.bytes) / applied / 1e6,
    }
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let mut args = std::env::args().skip(1);
    let seconds: f64 = args.next().map_or(5.0, |s| s.parse().expect("SECONDS is a number"));
    let counts: Vec<usize> = args.next().map_or_else(
        || vec![1, 16, 64, 256],
        |list| list.split(',').map(|n| n.parse().expect("ACTORS is a comma-separated list of counts")).collect(),
    );
    println!("| actors | delivery | pushes/s | weight messages sent per push | weight MB sent per push |");
    println!("| --- | --- | --- | --- | --- |");
    for &actors in &counts {
        for delivery in [Delivery::Stream, Delivery::Reply] {
            if delivery == Delivery::Stream && actors > 64 {
                continue;
            }
            let row = measure(seconds, actors, delivery).await;
            println!(
                "| {actors} | {} | {:.0} | {:.2} | {:.2} |",
                format!("{delivery:?}").to_lowercase(),
                row.pushes_per_s,
                row.messages_per_push,
                row.mb_per_push
            );
        }
    }
}

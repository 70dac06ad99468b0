//! Learner capacity: gradient pushes per second that one learner absorbs from many concurrent loopback actors
//! sending a precomputed gradient, and how many weight messages it sends per push, with each way of delivering
//! weights: every version streamed to every actor (`stream`, what actors did before weights came with push
//! replies), or the newest weights in the reply to each actor's own push, with a presence-only stream (`reply`).
//!
//! `cargo run --release -p vsn-learner --example push_capacity -- [SECONDS]`

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use vsn_common::config::RunConfig;
use vsn_common::model::PARAMETER_COUNT;
use vsn_learner::server::{self, PushLimits, ServeOptions};
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush, SubscribeRequest};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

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

/// Pushes per second and weight messages received per push, with `actors` actors taking weights by `delivery`.
async fn measure(seconds: f64, actors: usize, delivery: Delivery) -> (f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let options = ServeOptions {
        run_dir: dir.path().to_owned(),
        config: RunConfig::default(),
        max_staleness: u64::MAX,
        checkpoint_every: 0,
        keep_checkpoints: 1,
        codec: Codec::F32Le,
        fresh: true,
        seed: 0,
        limits: PushLimits { max_push_rate: 0.0, max_gradient_norm: 0.0 },
        token: None,
        tls: None,
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let uri = format!("http://{}", listener.local_addr().unwrap());
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server::run(listener, options, async move {
        let _ = stop_rx.await;
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let received = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for _ in 0..actors {
        let mut subscriber = client(&uri).await;
        let (stop, received) = (stop.clone(), received.clone());
        tasks.push(tokio::spawn(async move {
            let presence_only = delivery == Delivery::Reply;
            let request = SubscribeRequest { actor_id: "sub".into(), codec: Codec::F32Le as i32, presence_only };
            let mut stream = subscriber.subscribe_weights(request).await.unwrap().into_inner();
            while !stop.load(Ordering::Relaxed) {
                match stream.message().await {
                    Ok(Some(_)) => received.fetch_add(1, Ordering::Relaxed),
                    _ => break,
                };
            }
        }));
    }
    let gradient: bytes::Bytes = codec::encode(&vec![1e-6; PARAMETER_COUNT], Codec::F32Le).into();
    let pushed = Arc::new(AtomicU64::new(0));
    let start = Instant::now();
    for index in 0..actors {
        let mut pusher = client(&uri).await;
        let (stop, pushed, received, gradient) = (stop.clone(), pushed.clone(), received.clone(), gradient.clone());
        tasks.push(tokio::spawn(async move {
            let mut version = 0;
            while !stop.load(Ordering::Relaxed) {
                let push = GradientPush {
                    actor_id: format!("bench-{index}"),
                    fingerprint: Some(fingerprint(Codec::F32Le)),
                    base_version: version,
                    gradient: gradient.clone(),
                    stats: None,
                    reply_with_weights: delivery == Delivery::Reply,
                };
                let reply = pusher.push_gradients(push).await.unwrap().into_inner();
                version = reply.version;
                pushed.fetch_add(1, Ordering::Relaxed);
                if reply.weights.is_some() {
                    received.fetch_add(1, Ordering::Relaxed);
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    stop.store(true, Ordering::Relaxed);
    let elapsed = start.elapsed().as_secs_f64();
    let pushes = pushed.load(Ordering::Relaxed) as f64;
    let per_push = received.load(Ordering::Relaxed) as f64 / pushes.max(1.0);
    let _ = stop_tx.send(());
    for task in tasks {
        task.abort();
    }
    let _ = server.await;
    (pushes / elapsed, per_push)
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let seconds: f64 = std::env::args().nth(1).map_or(5.0, |s| s.parse().expect("SECONDS is a number"));
    println!("| actors | delivery | pushes/s | weight messages per push |");
    println!("| --- | --- | --- | --- |");
    for actors in [1, 16, 64] {
        for delivery in [Delivery::Stream, Delivery::Reply] {
            let (pushes, per_push) = measure(seconds, actors, delivery).await;
            println!("| {actors} | {delivery:?} | {pushes:.0} | {per_push:.2} |");
        }
    }
}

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
//! With relays (`RELAYS,…`, each count a row of its own; 0 for none), the simulated actors push through that many
//! `learner relay` processes, round robin, and the rows add what reaches the learner itself: its pushes a second
//! (one a relay's sum) and the megabytes in and out per gradient at its card.
//!
//! `cargo build --release && cargo run --release -p vsn-tests --example push_capacity -- [SECONDS] [ACTORS,…]
//! [real|constant] [RELAYS,…]`: `constant` pushes a constant 1e-6 gradient without statistics instead, as the
//! benchmark did before real gradients, for comparison on one machine.
//!
//! `push_capacity echo [SECONDS] [ROUNDS]`: where one push's round trip goes. One client pushes back to back,
//! alternately to `learner serve` (a real gradient, the weights in the reply) and to an echo server in a process
//! of its own (this example run as `push_capacity echo-server`) that answers every push with 0.7 MB of weights
//! and does nothing else; the difference is the learner's, the echo's round trip the machine's and tonic's.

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
use vsn_proto::v1::{Codec, GradientPush, PushId, RegisterRequest, RolloutStats, SubscribeRequest};
use vsn_tests::{LearnerProcess, RelayProcess, metric};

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
    /// Gradient bytes the learner took in (a relay's sum once).
    gradient_bytes: f64,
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
        gradient_bytes: read("vsn_learner_gradient_bytes_received_total"),
    }
}

/// One row: gradients received and used per second, their share, gradients an update, weight messages and
/// weight MB the learner sent per gradient, the pushes the learner itself took a second (a relay's sum is one),
/// gradient MB it took in per gradient, and the actors' mean round trip.
struct Row {
    pushes_per_s: f64,
    used_per_s: f64,
    used_share: f64,
    per_update: f64,
    messages_per_push: f64,
    mb_per_push: f64,
    learner_pushes_per_s: f64,
    mb_in_per_gradient: f64,
    round_trip_ms: f64,
    /// CPU time of the learner process (user and system) per gradient used.
    learner_cpu_ms_per_gradient: f64,
    /// CPU time of the relay processes together per gradient received (0 without relays): what `learner emulate
    /// --relay-push-ms` is calibrated from.
    relay_cpu_ms_per_gradient: f64,
}

/// CPU seconds (user and system) process `pid` has used.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // After the command's parenthesised name: field 14 and 15 of the whole line are utime and stime.
    let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / 100.0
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
    relays: usize,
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
    let relay_dir = tempfile::tempdir().unwrap();
    // VSN_RELAY_ARGS: more options for every relay, e.g. "--target-staleness 1".
    let extra = std::env::var("VSN_RELAY_ARGS").unwrap_or_default();
    let mut relay_args = vec!["--max-push-rate", "0", "--max-host-push-rate", "0", "--max-host-weights-rate", "0"];
    relay_args.extend(extra.split_whitespace());
    // Each relay connects to the learner from an address of its own, as relays on their own hosts do: the
    // learner bounds what a relay may speak for by that identity (the actors registered through it).
    let relays: Vec<RelayProcess> = (0..relays)
        .map(|r| {
            let address = format!("127.0.0.{}", r + 2);
            let mut args = relay_args.clone();
            args.extend(["--upstream-address", &address]);
            RelayProcess::start(&relay_dir.path().join(r.to_string()), &learner.uri(), &args)
        })
        .collect();
    let target = |index: usize| match relays.len() {
        0 => learner.uri(),
        n => relays[index % n].uri(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let round_trips = Arc::new(std::sync::Mutex::new((0u64, 0.0f64)));
    let mut tasks = Vec::new();
    for index in 0..actors {
        let mut subscriber = client(&target(index)).await;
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
    let measuring = Arc::new(AtomicBool::new(false));
    for index in 0..actors {
        let mut pusher = client(&target(index)).await;
        let (stop, gradients, gate) = (stop.clone(), gradients.to_vec(), start_gate.clone());
        let (measuring, round_trips) = (measuring.clone(), round_trips.clone());
        // Registered as a real actor is, with a push session of its own (a relay takes only the gradients of
        // actors registered through it), and each push carries its identity.
        let session = bytes::Bytes::from(vsn_common::unique_bytes());
        let request = RegisterRequest {
            actor_id: format!("bench-{index}"),
            fingerprint: Some(fingerprint(Codec::F32Le)),
            session: session.clone(),
        };
        let lineage = pusher.register(request).await.expect("registration").into_inner().lineage;
        tasks.push(tokio::spawn(async move {
            gate.wait().await;
            let mut version = 0;
            let mut next = index;
            let mut sequence = 0;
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
                    id: Some(PushId { session: session.clone(), sequence }),
                    lineage: lineage.clone(),
                    relayed: None,
                };
                sequence += 1;
                let sent = Instant::now();
                let reply = match pusher.push_gradients(push).await {
                    Ok(reply) => reply,
                    Err(status) => {
                        if !stop.load(Ordering::Relaxed) {
                            eprintln!("bench-{index}: push refused, this actor stops: {status}");
                        }
                        break;
                    }
                };
                if measuring.load(Ordering::Relaxed) {
                    let mut sum = round_trips.lock().unwrap();
                    *sum = (sum.0 + 1, sum.1 + sent.elapsed().as_secs_f64());
                }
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
    let cpu_before = cpu_seconds(learner.child.id());
    let relays_cpu = || relays.iter().map(|relay| cpu_seconds(relay.child.id())).sum::<f64>();
    let relay_cpu_before = relays_cpu();
    measuring.store(true, Ordering::Relaxed);
    let start = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let after = read_counters(&learner);
    let cpu = cpu_seconds(learner.child.id()) - cpu_before;
    let relay_cpu = relays_cpu() - relay_cpu_before;
    measuring.store(false, Ordering::Relaxed);
    let elapsed = start.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for task in tasks {
        task.abort();
    }
    drop(relays);
    drop(learner);
    let received = (after.received - before.received).max(1.0);
    let used = after.used - before.used;
    let gradient_bytes = after.gradient_bytes - before.gradient_bytes;
    let (trips, trip_s) = *round_trips.lock().unwrap();
    Row {
        pushes_per_s: received / elapsed,
        used_per_s: used / elapsed,
        used_share: used / received,
        per_update: used / (after.updates - before.updates).max(1.0),
        messages_per_push: (after.messages - before.messages) / received,
        mb_per_push: (after.bytes - before.bytes) / received / 1e6,
        learner_pushes_per_s: gradient_bytes / (4 * PARAMETER_COUNT) as f64 / elapsed,
        mb_in_per_gradient: gradient_bytes / received / 1e6,
        round_trip_ms: 1e3 * trip_s / trips.max(1) as f64,
        learner_cpu_ms_per_gradient: 1e3 * cpu / used.max(1.0),
        relay_cpu_ms_per_gradient: 1e3 * relay_cpu / received,
    }
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let first = std::env::args().nth(1);
    match first.as_deref() {
        Some("echo-server") => return echo::serve().await,
        Some("echo") => {
            let mut args = std::env::args().skip(2);
            let seconds: f64 = args.next().map_or(3.0, |s| s.parse().expect("SECONDS is a number"));
            let rounds: usize = args.next().map_or(3, |s| s.parse().expect("ROUNDS is a number"));
            return echo::compare(seconds, rounds, &real_gradients()).await;
        }
        _ => {}
    }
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
    let relay_counts: Vec<usize> = args.next().map_or_else(
        || vec![0],
        |list| list.split(',').map(|n| n.parse().expect("RELAYS is a comma-separated list of counts")).collect(),
    );
    println!(
        "| actors | relays | delivery | gradients/s | gradients used/s | used | gradients an update | weight messages sent per gradient | weight MB sent per gradient | learner pushes/s | gradient MB in per gradient | round trip ms | learner CPU ms per gradient | relay CPU ms per gradient |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for &actors in &counts {
        for &relays in &relay_counts {
            for delivery in [Delivery::Stream, Delivery::Reply] {
                // One host may hold only so many full weight streams open, and these actors share one host;
                // relays forward streams, but their actors take weights from the replies.
                if delivery == Delivery::Stream && (actors > MAX_FULL_STREAMS_PER_CLIENT || relays > 0) {
                    continue;
                }
                let row = measure(seconds, actors, relays, delivery, &gradients).await;
                println!(
                    "| {actors} | {relays} | {} | {:.0} | {:.0} | {:.1}% | {:.1} | {:.2} | {:.2} | {:.0} | {:.2} | {:.1} | {:.3} | {:.3} |",
                    format!("{delivery:?}").to_lowercase(),
                    row.pushes_per_s,
                    row.used_per_s,
                    100.0 * row.used_share,
                    row.per_update,
                    row.messages_per_push,
                    row.mb_per_push,
                    row.learner_pushes_per_s,
                    row.mb_in_per_gradient,
                    row.round_trip_ms,
                    row.learner_cpu_ms_per_gradient,
                    row.relay_cpu_ms_per_gradient
                );
            }
        }
    }
}

/// The echo server and the comparison of round trips (`push_capacity echo`).
mod echo {
    use std::process::{Command, Stdio};

    use tokio_stream::wrappers::ReceiverStream;
    use tonic::{Request, Response, Status};
    use vsn_proto::v1::learner_server::{Learner, LearnerServer};
    use vsn_proto::v1::{
        GetWeightsReply, GetWeightsRequest, PushReply, RegisterReply, RegisterRequest, StatusReply, StatusRequest,
        Weights,
    };

    use super::*;

    /// Answers every push with the same 0.7 MB of weights, and nothing else.
    struct Echo {
        weights: Weights,
    }

    #[tonic::async_trait]
    impl Learner for Echo {
        async fn register(&self, _: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
            Err(Status::unimplemented("echo"))
        }

        async fn push_gradients(&self, request: Request<GradientPush>) -> Result<Response<PushReply>, Status> {
            // Decoded as a learner would have to, so that the echo pays for the message it takes.
            std::hint::black_box(request.into_inner().gradient.len());
            let reply =
                PushReply { applied: true, version: 1, weights: Some(self.weights.clone()), ..Default::default() };
            Ok(Response::new(reply))
        }

        async fn get_weights(&self, _: Request<GetWeightsRequest>) -> Result<Response<GetWeightsReply>, Status> {
            Err(Status::unimplemented("echo"))
        }

        type SubscribeWeightsStream = ReceiverStream<Result<Weights, Status>>;

        async fn subscribe_weights(
            &self,
            _: Request<SubscribeRequest>,
        ) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
            Err(Status::unimplemented("echo"))
        }

        async fn status(&self, _: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
            Err(Status::unimplemented("echo"))
        }
    }

    /// `push_capacity echo-server`: serves on a loopback port 0 (printed) until killed, with the project's
    /// transport settings.
    pub(super) async fn serve() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        println!("listening on {}", listener.local_addr().unwrap());
        let parameters = codec::encode(&vec![0.25; PARAMETER_COUNT], Codec::F32Le).into();
        let weights = Weights { version: 1, codec: Codec::F32Le as i32, parameters, ..Default::default() };
        let server = LearnerServer::new(Echo { weights })
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        vsn_proto::transport::server()
            .add_service(server)
            .serve_with_incoming(vsn_proto::transport::incoming(listener))
            .await
            .unwrap();
    }

    /// Round trips a second and their mean of one client pushing back to back to `uri` for `seconds`.
    async fn round_trips(uri: &str, seconds: f64, gradient: &(bytes::Bytes, Option<RolloutStats>)) -> (f64, f64) {
        let mut pusher = client(uri).await;
        let mut version = 0;
        let (mut trips, start) = (0u64, Instant::now());
        while start.elapsed().as_secs_f64() < seconds {
            let push = GradientPush {
                actor_id: "echo".into(),
                fingerprint: Some(fingerprint(Codec::F32Le)),
                base_version: version,
                gradient: gradient.0.clone(),
                stats: gradient.1,
                reply_with_weights: true,
                ..Default::default()
            };
            let reply = pusher.push_gradients(push).await.unwrap().into_inner();
            let weights = reply.weights.expect("weights in the reply");
            version = weights.version;
            std::hint::black_box(codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT).ok());
            trips += 1;
        }
        let elapsed = start.elapsed().as_secs_f64();
        (trips as f64 / elapsed, 1e3 * elapsed / trips.max(1) as f64)
    }

    /// `push_capacity echo`: the learner's round trip against the echo's, interleaved, `rounds` times.
    pub(super) async fn compare(seconds: f64, rounds: usize, gradients: &[(bytes::Bytes, Option<RolloutStats>)]) {
        let mut echo = Command::new(std::env::current_exe().unwrap())
            .arg("echo-server")
            .stdout(Stdio::piped())
            .spawn()
            .expect("the echo server starts");
        let mut lines = std::io::BufRead::lines(std::io::BufReader::new(echo.stdout.take().unwrap()));
        let address = loop {
            let line = lines.next().expect("the echo server says where it listens").unwrap();
            if let Some(address) = line.strip_prefix("listening on ") {
                break address.to_owned();
            }
        };
        let dir = tempfile::tempdir().unwrap();
        let learner = LearnerProcess::start(
            dir.path(),
            &[
                "--metrics",
                "127.0.0.1:0",
                "--max-push-rate",
                "0",
                "--checkpoint-every",
                "0",
                "--fresh",
                "--no-tensorboard",
            ],
        );
        println!("| round | server | round trips/s | ms a round trip |");
        println!("| --- | --- | --- | --- |");
        for round in 1..=rounds {
            for (name, uri) in [("echo", format!("http://{address}")), ("learner", learner.uri())] {
                let (rate, ms) = round_trips(&uri, seconds, &gradients[0]).await;
                println!("| {round} | {name} | {rate:.0} | {ms:.2} |");
            }
        }
        let _ = echo.kill();
        let _ = echo.wait();
    }
}

//! Clients that sit beside real actors and cost the learner something they should not: idle presence streams,
//! observers' full weight streams, and a paced flood of zero gradients from a new actor id each push. Each runs
//! on a thread of its own with its own runtime, from a source address of its own (another loopback address, so
//! that the learner sees another client), until it is stopped.

use std::net::IpAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, SubscribeRequest};

use crate::gradient_push;

/// What a [`Hostile`] client does.
#[derive(Debug, Clone, Copy)]
pub enum Behaviour {
    /// Opens this many presence streams, as that many actors registering would, and pushes nothing.
    IdlePresence(usize),
    /// Opens this many full weight streams and reads every version, as an observer following training would.
    Observers(usize),
    /// Pushes zero gradients computed from the newest version it heard of, a new actor id every push, this many
    /// a second, and holds no stream.
    ZeroFlood(f64),
}

/// A running hostile client.
pub struct Hostile {
    stop: Arc<AtomicBool>,
    /// Streams open now (opened and not yet ended).
    open: Arc<AtomicU64>,
    /// Flood pushes the learner answered "applied".
    used: Arc<AtomicU64>,
    thread: std::thread::JoinHandle<()>,
}

impl Hostile {
    /// Starts `behaviour` against the learner at `uri`, connecting from `from`.
    pub fn start(uri: &str, from: IpAddr, behaviour: Behaviour) -> Self {
        let (stop, open, used) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)), Arc::default());
        let thread = {
            let (uri, stop, open, used) = (uri.to_owned(), stop.clone(), open.clone(), Arc::clone(&used));
            std::thread::spawn(move || {
                let runtime = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(1)
                    .enable_all()
                    .build()
                    .expect("runtime");
                runtime.block_on(run(uri, from, behaviour, stop, open, used));
            })
        };
        Self { stop, open, used, thread }
    }

    /// Streams open now.
    pub fn streams_open(&self) -> u64 {
        self.open.load(Ordering::Relaxed)
    }

    /// Stops the client and waits for it; the flood's pushes answered "applied".
    pub fn stop(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().expect("the hostile client's thread");
        self.used.load(Ordering::Relaxed)
    }

    /// The flood's pushes answered "applied" so far.
    pub fn used(&self) -> u64 {
        self.used.load(Ordering::Relaxed)
    }
}

async fn run(
    uri: String,
    from: IpAddr,
    behaviour: Behaviour,
    stop: Arc<AtomicBool>,
    open: Arc<AtomicU64>,
    used: Arc<AtomicU64>,
) {
    let channel = tonic::transport::Endpoint::from_shared(uri)
        .expect("uri")
        .local_address(Some(from))
        .connect()
        .await
        .expect("the hostile client connects");
    let client = LearnerClient::new(channel)
        .max_encoding_message_size(usize::MAX)
        .max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES);
    let stopped = || stop.load(Ordering::Relaxed);
    match behaviour {
        Behaviour::IdlePresence(streams) | Behaviour::Observers(streams) => {
            let presence_only = matches!(behaviour, Behaviour::IdlePresence(_));
            let mut readers = Vec::new();
            for n in 0..streams {
                let request =
                    SubscribeRequest { actor_id: format!("idle-{n}"), codec: Codec::F32Le as i32, presence_only };
                let mut stream =
                    client.clone().subscribe_weights(request).await.expect("the stream opens").into_inner();
                open.fetch_add(1, Ordering::Relaxed);
                let (stop, open) = (stop.clone(), open.clone());
                readers.push(tokio::spawn(async move {
                    // An observer reads every version; a presence stream sends nothing until it ends.
                    while !stop.load(Ordering::Relaxed) {
                        match tokio::time::timeout(Duration::from_millis(100), stream.message()).await {
                            Ok(Ok(Some(_))) | Err(_) => {}
                            Ok(_) => break,
                        }
                    }
                    open.fetch_sub(1, Ordering::Relaxed);
                }));
            }
            for reader in readers {
                reader.await.expect("a reader");
            }
        }
        Behaviour::ZeroFlood(rate) => {
            let gradient = vsn_proto::codec::encode(&vec![0.0; vsn_common::model::PARAMETER_COUNT], Codec::F32Le);
            let mut ticks = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
            ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let version = Arc::new(AtomicU64::new(0));
            let mut next = 0u64;
            let mut in_flight = tokio::task::JoinSet::new();
            while !stopped() {
                ticks.tick().await;
                next += 1;
                let push = gradient_push(&format!("flood-{next}"), version.load(Ordering::Relaxed), gradient.clone());
                let (mut client, version, used) = (client.clone(), version.clone(), used.clone());
                in_flight.spawn(async move {
                    if let Ok(reply) = client.push_gradients(push).await {
                        let reply = reply.into_inner();
                        version.fetch_max(reply.version, Ordering::Relaxed);
                        used.fetch_add(u64::from(reply.applied), Ordering::Relaxed);
                    }
                });
                while in_flight.try_join_next().is_some() {}
            }
            while in_flight.join_next().await.is_some() {}
        }
    }
}

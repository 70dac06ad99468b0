//! Proxies between actors and a learner: one that cuts a connection after some bytes, one that delays every
//! byte (latency without `netem`).

use std::time::Duration;

use crate::*;

/// A TCP proxy on loopback between an actor and a learner whose link a test can cut: [`CutProxy::cut`] drops
/// every open connection and refuses new ones until [`CutProxy::restore`].
pub struct CutProxy {
    /// `127.0.0.1:PORT` to connect to instead of the target.
    pub address: String,
    open: std::sync::Arc<tokio::sync::watch::Sender<bool>>,
    accepted: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Client-to-server bytes forwarded so far, over all connections.
    forwarded: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// The value of `forwarded` at which the link is cut by itself ([`CutProxy::cut_mid_message`]); `u64::MAX`
    /// when not armed.
    cut_at: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Whether the next response the server starts (an HTTP/2 HEADERS frame) is not forwarded but cuts the
    /// link ([`CutProxy::cut_before_reply`]).
    reply_armed: std::sync::Arc<std::sync::atomic::AtomicBool>,
    _runtime: tokio::runtime::Runtime,
}

impl CutProxy {
    /// Starts forwarding to `target` (`HOST:PORT`).
    pub fn start(target: &str) -> Self {
        Self::start_limited(target, None)
    }

    /// Starts forwarding to `target`, cutting each connection once `limit` bytes went from client to server.
    pub fn start_limited(target: &str, limit: Option<u64>) -> Self {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicU64, Ordering};
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("rt");
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("proxy binds");
        let address = listener.local_addr().expect("address").to_string();
        let open = Arc::new(tokio::sync::watch::channel(true).0);
        let accepted = Arc::new(AtomicU64::new(0));
        let forwarded = Arc::new(AtomicU64::new(0));
        let cut_at = Arc::new(AtomicU64::new(u64::MAX));
        let reply_armed = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (target, state, count) = (target.to_owned(), open.clone(), accepted.clone());
        let (total, threshold, armed) = (forwarded.clone(), cut_at.clone(), reply_armed.clone());
        runtime.spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                if !*state.borrow() {
                    continue; // dropped: the connection is refused while cut
                }
                count.fetch_add(1, Ordering::Relaxed);
                let mut cut = state.subscribe();
                let target = target.clone();
                let (total, threshold, state) = (total.clone(), threshold.clone(), state.clone());
                let reply_armed = armed.clone();
                tokio::spawn(async move {
                    use tokio::io::{AsyncReadExt, AsyncWriteExt};
                    let Ok(mut outbound) = tokio::net::TcpStream::connect(&target).await else { return };
                    let (mut from_client, mut to_client) = inbound.split();
                    let (mut from_server, mut to_server) = outbound.split();
                    let upstream = async {
                        let (mut sent, mut buffer) = (0u64, vec![0u8; 64 * 1024]);
                        loop {
                            let n = from_client.read(&mut buffer).await?;
                            let n = limit.map_or(n, |limit| n.min((limit - sent) as usize));
                            if n == 0 {
                                return Ok::<_, std::io::Error>(());
                            }
                            // Armed: forward up to the threshold, then cut every connection, this one mid-message.
                            let before = total.fetch_add(n as u64, Ordering::SeqCst);
                            let at = threshold.load(Ordering::SeqCst);
                            if before + n as u64 >= at {
                                let head = at.saturating_sub(before) as usize;
                                to_server.write_all(&buffer[..head]).await?;
                                threshold.store(u64::MAX, Ordering::SeqCst);
                                state.send_replace(false);
                                return Ok(());
                            }
                            to_server.write_all(&buffer[..n]).await?;
                            sent += n as u64;
                        }
                    };
                    // Server-to-client bytes go through whole HTTP/2 frames (the server's side of a plaintext
                    // connection is frames from its first byte), so an armed reply cut can tell a response's
                    // HEADERS (sent once the handler has answered) from flow control and settings.
                    let downstream = async {
                        let (mut frames, mut buffer) = (Vec::<u8>::new(), vec![0u8; 64 * 1024]);
                        loop {
                            let n = from_server.read(&mut buffer).await?;
                            if n == 0 {
                                return Ok::<_, std::io::Error>(());
                            }
                            frames.extend_from_slice(&buffer[..n]);
                            let mut whole = 0;
                            while frames.len() - whole >= 9 {
                                let header = &frames[whole..whole + 9];
                                let length = u32::from_be_bytes([0, header[0], header[1], header[2]]) as usize;
                                const HEADERS: u8 = 0x1;
                                if header[3] == HEADERS && reply_armed.swap(false, Ordering::SeqCst) {
                                    // The server has the whole request and has answered it: the answer is lost.
                                    to_client.write_all(&frames[..whole]).await?;
                                    state.send_replace(false);
                                    return Ok(());
                                }
                                if frames.len() - whole < 9 + length {
                                    break;
                                }
                                whole += 9 + length;
                            }
                            to_client.write_all(&frames[..whole]).await?;
                            frames.drain(..whole);
                        }
                    };
                    // Whichever ends first (a close, the byte limit, a cut) drops both connections.
                    tokio::select! {
                        _ = upstream => {}
                        _ = downstream => {}
                        _ = cut.wait_for(|open| !open) => {}
                    }
                });
            }
        });
        Self { address, open, accepted, forwarded, cut_at, reply_armed, _runtime: runtime }
    }

    /// `http://` and the proxy's address.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }

    /// Drops every open connection and refuses new ones.
    pub fn cut(&self) {
        self.open.send_replace(false);
    }

    /// Arms a cut in the middle of the next large client message: once `bytes` more bytes went from clients to
    /// the server, the proxy forwards no more and cuts every connection, as [`CutProxy::cut`] does. With `bytes`
    /// above every small message (a registration, a subscription) and below a gradient push, the cut lands while
    /// a push is on the wire, so the actor has a push to send again. [`CutProxy::is_cut`] tells when it happened.
    pub fn cut_mid_message(&self, bytes: u64) {
        let now = self.forwarded.load(std::sync::atomic::Ordering::SeqCst);
        self.cut_at.store(now + bytes, std::sync::atomic::Ordering::SeqCst);
    }

    /// Arms a cut between a request and its reply: the next response the server starts (its HEADERS frame,
    /// which a gRPC server sends only once the handler has answered, so after it had the whole request) is not
    /// forwarded, and every connection is cut, as [`CutProxy::cut`] does. The client never sees the answer.
    /// Settings, pings and window updates still go through, so a large request is not held up.
    pub fn cut_before_reply(&self) {
        self.reply_armed.store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// Whether the link is cut now.
    pub fn is_cut(&self) -> bool {
        !*self.open.borrow()
    }

    /// Accepts connections again.
    pub fn restore(&self) {
        self.open.send_replace(true);
    }

    /// Connections accepted and forwarded so far.
    pub fn connections(&self) -> u64 {
        self.accepted.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// A TCP proxy on loopback that delays every byte by a fixed time in each direction, as a link between hosts
/// far apart would: latency without a bandwidth limit (data keeps flowing while earlier data waits). This kernel
/// has no `netem`; this stands in for it.
pub struct DelayProxy {
    /// `127.0.0.1:PORT` to connect to instead of the target.
    pub address: String,
    _runtime: tokio::runtime::Runtime,
}

impl DelayProxy {
    /// Starts forwarding to `target` (`HOST:PORT`) with `delay` added one way, so a round trip takes `2 × delay`
    /// more.
    pub fn start(target: &str, delay: Duration) -> Self {
        Self::start_on("127.0.0.1:0", target, delay)
    }

    /// The same inside namespace `netns`, listening there on `127.0.0.1`: a process of that host connects to
    /// the proxy, and the proxy to `target` across the host's link.
    pub fn start_in(netns: &str, target: &str, delay: Duration) -> Self {
        let target = target.to_owned();
        netns::in_netns(netns, move || Self::start_on("127.0.0.1:0", &target, delay))
    }

    fn start_on(listen: &str, target: &str, delay: Duration) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("rt");
        let listener = runtime.block_on(tokio::net::TcpListener::bind(listen)).expect("proxy binds");
        let address = listener.local_addr().expect("address").to_string();
        let target = target.to_owned();
        runtime.spawn(async move {
            while let Ok((inbound, _)) = listener.accept().await {
                let target = target.clone();
                tokio::spawn(async move {
                    let Ok(outbound) = tokio::net::TcpStream::connect(&target).await else { return };
                    let _ = inbound.set_nodelay(true);
                    let _ = outbound.set_nodelay(true);
                    let (from_client, to_client) = inbound.into_split();
                    let (from_server, to_server) = outbound.into_split();
                    // Whichever direction ends first drops both connections.
                    tokio::select! {
                        _ = delayed_copy(from_client, to_server, delay) => {}
                        _ = delayed_copy(from_server, to_client, delay) => {}
                    }
                });
            }
        });
        Self { address, _runtime: runtime }
    }

    /// `http://` and the proxy's address.
    pub fn uri(&self) -> String {
        format!("http://{}", self.address)
    }
}

/// Copies `from` to `to`, each chunk written `delay` after it was read, in order.
async fn delayed_copy(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    delay: Duration,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (chunks, mut due) = tokio::sync::mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
    let writer = async move {
        while let Some((at, chunk)) = due.recv().await {
            tokio::time::sleep_until(at).await;
            if to.write_all(&chunk).await.is_err() {
                break;
            }
        }
    };
    let reader = async move {
        let mut buffer = vec![0u8; 64 * 1024];
        loop {
            match from.read(&mut buffer).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if chunks.send((tokio::time::Instant::now() + delay, buffer[..n].to_vec())).is_err() {
                        break;
                    }
                }
            }
        }
    };
    // The reader ending (a close) still lets what it read arrive: the writer drains the queue, then ends.
    tokio::join!(reader, writer);
}

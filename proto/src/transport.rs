//! HTTP/2 settings both ends use, so that a 0.7 MB gradient or weight message moves in few frames.
//!
//! h2's defaults (16 KiB frames, 64 KiB–1 MiB windows) split one message into about 44 frames and make the
//! sender wait for window updates mid-message; on loopback the per-frame and per-syscall cost dominated a push.

use std::time::Duration;

use tonic::transport::{Endpoint, Server};

/// Flow-control window of one stream: several whole messages.
pub const STREAM_WINDOW_BYTES: u32 = 8 * 1024 * 1024;
/// Flow-control window of one connection, shared by its streams (a push and the weight stream).
pub const CONNECTION_WINDOW_BYTES: u32 = 32 * 1024 * 1024;
/// Largest HTTP/2 frame either side accepts.
pub const MAX_FRAME_BYTES: u32 = 1024 * 1024;
/// Keep-alive pings, so that a peer that vanished without closing (a cut network) is noticed.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// How long a keep-alive ping may go unanswered before the connection is dropped.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);

/// A server builder with the project's HTTP/2 settings.
pub fn server() -> Server {
    Server::builder()
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES)
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .tcp_nodelay(true)
}

/// The project's HTTP/2 settings on a client endpoint.
pub fn tune(endpoint: Endpoint) -> Endpoint {
    endpoint
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .tcp_nodelay(true)
}

//! The shared-secret token check and the layer that counts refusals tonic makes before any handler runs.

use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

use super::counters::Counters;
use super::validate::Reason;

/// Requires `authorization: Bearer TOKEN` on every Learner RPC when a token is set; the health service stays open
/// for probes.
#[derive(Clone)]
pub(crate) struct TokenCheck {
    /// `Bearer TOKEN`, the whole expected header value.
    expected: Option<Arc<[u8]>>,
    counters: Arc<Counters>,
}

impl TokenCheck {
    /// The check for `token` (none: every request passes), counting refusals in `counters`.
    pub(crate) fn new(token: Option<&str>, counters: Arc<Counters>) -> Self {
        Self { expected: token.map(|t| Arc::from(format!("Bearer {t}").into_bytes())), counters }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        let given = request.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        // Constant time, so that the time of a refusal tells nothing of how much of the token was right.
        if bool::from(given.ct_eq(expected)) {
            Ok(request)
        } else {
            self.counters.reject(Reason::Token);
            Err(Status::unauthenticated(if given.is_empty() {
                "missing authorization token (the learner runs with --token-file)"
            } else {
                "wrong authorization token"
            }))
        }
    }
}

/// The refusal reason of a response tonic made before any handler saw the message: one above the decode limit
/// (`oversized`) or bytes that are no protobuf message (`malformed`).
pub(crate) fn codec_refusal<B>(response: &http::Response<B>) -> Option<Reason> {
    let headers = response.headers();
    let code = headers.get("grpc-status")?.as_bytes();
    // grpc-message is percent-encoded; spaces are all these messages need decoded.
    let message = String::from_utf8_lossy(headers.get("grpc-message")?.as_bytes()).replace("%20", " ");
    match code {
        b"11" if message.contains("decoded message length too large") => Some(Reason::Oversized),
        b"13" if message.contains("failed to decode Protobuf message") => Some(Reason::Malformed),
        _ => None,
    }
}

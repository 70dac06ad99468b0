//! The shared-secret token check and the layer that counts refusals tonic makes before any handler runs.

use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

use super::counters::Counters;
use super::validate::Reason;

/// What a client's credential lets it say: the role is in the credential it holds, never in what it sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The actors' token (or none where the learner sets none): its own pushes, registrations, weights.
    Actor,
    /// The relay token (`--relay-token-file`): also sums of the gradients of actors registered through it.
    Relay,
}

impl Role {
    /// The role the token check put on `request`; `Actor` where no check ran.
    pub fn of<T>(request: &Request<T>) -> Self {
        request.extensions().get::<Role>().copied().unwrap_or(Role::Actor)
    }
}

/// Requires `authorization: Bearer TOKEN` on every Learner RPC when a token is set, and marks each request with
/// its [`Role`]: a relay's when it carries the relay token, an actor's otherwise. The health service stays open
/// for probes.
#[derive(Clone)]
pub(crate) struct TokenCheck {
    /// `Bearer TOKEN`, the whole expected header value.
    expected: Option<Arc<[u8]>>,
    /// `Bearer RELAY_TOKEN`: the relays' credential, apart from the actors'.
    relay: Option<Arc<[u8]>>,
    counters: Arc<Counters>,
}

impl TokenCheck {
    /// The check for `token` (none: every request passes as an actor's) and the relays' `relay_token` (none: no
    /// request is a relay's), counting refusals in `counters`.
    pub(crate) fn new(token: Option<&str>, relay_token: Option<&str>, counters: Arc<Counters>) -> Self {
        let header = |t: &str| Arc::from(format!("Bearer {t}").into_bytes());
        Self { expected: token.map(header), relay: relay_token.map(header), counters }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        let given = request.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        // Constant time, so that the time of a refusal tells nothing of how much of a token was right.
        let role = if self.relay.as_ref().is_some_and(|relay| bool::from(given.ct_eq(relay))) {
            Role::Relay
        } else if self.expected.as_ref().is_none_or(|expected| bool::from(given.ct_eq(expected))) {
            Role::Actor
        } else {
            self.counters.reject(Reason::Token);
            return Err(Status::unauthenticated(if given.is_empty() {
                "missing authorization token (the learner runs with --token-file)"
            } else {
                "wrong authorization token"
            }));
        };
        request.extensions_mut().insert(role);
        Ok(request)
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

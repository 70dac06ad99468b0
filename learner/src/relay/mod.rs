//! `learner relay`: one per host, between the host's actors and the learner. The actors push to it as they would
//! to the learner (the same `vsn.v1.Learner` service, token, TLS, message limits, rate limits and validation);
//! it sums the gradients that arrive for one learner batch (each clipped to the run's `max_grad_norm`, as the
//! learner clips them) and sends the learner one push that names every gradient it holds with its statistics,
//! base version and identity, so the learner counts it as that many gradients. The reply's weights (one copy
//! for the host) answer each member's push.
//!
//! - `upstream`: the connection to the learner: the relay's registration (the run's settings and lineage), the
//!   newest version and weights it has seen.
//! - `sum`: the task that gathers validated gradients into sums, sends one sum at a time and answers its
//!   members from the learner's reply, sending members again when the learner says it saw them before.
//! - `service`: the RPC handlers the actors call.
//!
//! At most once, end to end: a sum carries an identity of the relay's own, so a sum sent again after a lost
//! reply gets its first outcome; each member carries its actor's push identity, which the learner records when
//! the sum is settled, so a push an actor sends again (through this relay, a new one, or straight to the
//! learner) is never applied twice: a sum that holds a gradient the learner has seen is refused whole, with
//! what the learner knows of each such member, and the relay sends the others again.
//!
//! The relay keeps no state worth saving: a relay that dies costs its in-flight sum only, whose actors send their
//! pushes again when they reconnect (to a new relay, or to the learner when `actor --learner` names it after the
//! relay).

mod service;
mod sum;
mod upstream;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::transport::ClientTlsFiles;
use vsn_proto::v1::Codec;
use vsn_proto::v1::learner_server::LearnerServer;

use crate::server::auth::{TokenCheck, codec_refusal};
use crate::server::{Counters, LEARNER_SERVICE, PushLimits};

pub use sum::SumRule;

/// Gradients that may wait for the sum task; a full queue holds the handlers back.
const SUM_QUEUE: usize = 256;

/// How long connections may stay open after a shutdown before they are cut.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(3);

/// How a relay runs.
#[derive(Debug, Clone)]
pub struct RelayOptions {
    /// The learner's URI, e.g. `http://learner:50051`.
    pub learner: String,
    /// The relay's own actor id at the learner (its sums are pushes of this id).
    pub relay_id: String,
    /// The codec of gradients and weights; the learner's and the actors' must be the same.
    pub codec: Codec,
    /// The actors' shared secret, required of the actors that connect.
    pub token: Option<String>,
    /// The relay's own credential at the learner (its `--relay-token-file`): what lets the relay send sums.
    pub relay_token: String,
    /// The local address of the relay's connection to the learner, on a host of several; the system's choice when
    /// `None`. The learner tells relays apart by this address (or a client certificate).
    pub upstream_address: Option<std::net::IpAddr>,
    /// TLS towards the actors (and, with a client CA, mutual TLS); plain HTTP/2 when `None`.
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// TLS towards the learner.
    pub learner_tls: ClientTlsFiles,
    /// Limits on what one actor may push, as the learner's (`learner serve`'s options of the same names).
    pub limits: PushLimits,
    /// When a sum goes to the learner.
    pub sum: SumRule,
}

/// Runs a relay on `listener` until `shutdown`: registers with the learner (waiting for it), then serves the
/// host's actors. The entry point of `learner relay` and of tests. At a shutdown the gradients not yet in a sum
/// are answered UNAVAILABLE (their actors send them again to wherever they reconnect) and the sum in flight is
/// waited for.
pub async fn run(
    listener: TcpListener,
    options: RelayOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<()> {
    let (stop_tx, stop) = watch::channel(false);
    let counters = Arc::new(Counters::default());
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_service_status(LEARNER_SERVICE, ServingStatus::NotServing).await;
    let mut shutdown = std::pin::pin!(shutdown);
    let upstream = tokio::select! {
        upstream = upstream::Upstream::connect(&options) => upstream?,
        () = &mut shutdown => return Ok(()),
    };
    let (sums, gradients) = mpsc::channel(SUM_QUEUE);
    let summer = tokio::spawn(sum::run(upstream.clone(), gradients, options.sum, stop.clone()));
    let service = service::RelayService::new(upstream, &options, counters.clone(), sums, stop.clone());
    let server = LearnerServer::new(service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let server = InterceptedService::new(server, TokenCheck::new(options.token.as_deref(), None, counters.clone()));
    health.set_service_status(LEARNER_SERVICE, ServingStatus::Serving).await;
    let mut builder = vsn_proto::transport::server();
    if let Some(tls) = options.tls.clone() {
        builder = builder.tls_config(tls).context("invalid TLS certificate or key")?;
    }
    let mut fired = stop.clone();
    let signal = async move {
        shutdown.await;
        health.set_service_status(LEARNER_SERVICE, ServingStatus::NotServing).await;
        // Weight streams would keep the server from returning: they end on this.
        let _ = stop_tx.send(true);
    };
    let serving = builder
        .layer(tower::util::MapResponseLayer::new(move |response: http::Response<tonic::body::Body>| {
            if let Some(reason) = codec_refusal(&response) {
                counters.reject(reason);
            }
            response
        }))
        .add_service(health_service)
        .add_service(server)
        .serve_with_incoming_shutdown(vsn_proto::transport::incoming(listener), signal);
    tokio::select! {
        served = serving => served.context("the relay's gRPC server failed")?,
        _ = async { let _ = fired.wait_for(|stopped| *stopped).await; tokio::time::sleep(SHUTDOWN_GRACE).await } => {
            tracing::warn!("actors still connected {} s after shutdown; closing them", SHUTDOWN_GRACE.as_secs());
        }
    }
    summer.await.context("the relay's sum task panicked")?;
    Ok(())
}

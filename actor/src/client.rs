//! The connection to the learner: the token interceptor and client type, connecting with backoff, the presence
//! stream, fetching and decoding weights, and which statuses mean the learner is away rather than refusing.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::codec;
use vsn_proto::transport::AuthToken;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GetWeightsRequest, SubscribeRequest, Weights};

/// The learner client with the token interceptor.
pub type Client = LearnerClient<InterceptedService<Channel, AuthToken>>;

/// Statuses that mean "the learner is not there right now", as opposed to "the learner refused this".
pub(crate) fn is_transient(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded | Code::Aborted
    )
}

/// Weights received from the learner, decoded.
pub(crate) struct VersionedWeights {
    /// The learner's version of them: the base version of the gradient computed from them.
    pub(crate) version: u64,
    /// The learner's schedule position when it made them (the experience it had used, in pushes of its run
    /// config's size): what the imitation, Kickstarting and entropy schedules follow. A learner of an earlier
    /// build does not say it: then its gradients used, and before those were sent, the version.
    pub(crate) schedule: f64,
    /// Flat, in the model's parameter order.
    pub(crate) params: Vec<f32>,
    /// The learner start that made them: a gradient computed from them names it.
    pub(crate) lineage: bytes::Bytes,
}

/// Decodes a weights message; a message that does not decode is the learner's fault, not the actor's.
pub(crate) fn decode_weights(weights: &Weights) -> Result<Arc<VersionedWeights>> {
    let params = codec::decode(&weights.parameters, weights.codec, PARAMETER_COUNT)
        .with_context(|| format!("the learner sent weights of version {} that do not decode", weights.version))?;
    Ok(Arc::new(VersionedWeights {
        version: weights.version,
        schedule: weights.schedule.unwrap_or(weights.gradients_used.unwrap_or(weights.version) as f64),
        params,
        lineage: weights.lineage.clone(),
    }))
}

/// Connects to the first of `endpoints` that answers (a relay, then what to use while it is away), trying them
/// all again with a growing pause while none does; `None` once `stop` is set.
pub(crate) async fn connect(endpoints: &[Endpoint], auth: &AuthToken, stop: &AtomicBool) -> Option<Client> {
    let mut delay = Duration::from_millis(100);
    loop {
        for (index, endpoint) in endpoints.iter().enumerate() {
            if stop.load(Ordering::Relaxed) {
                return None;
            }
            match endpoint.connect().await {
                Ok(channel) => {
                    if index > 0 {
                        tracing::info!(address = %endpoint.uri(), "connected to a fallback: the addresses before it are unreachable");
                    }
                    return Some(
                        LearnerClient::with_interceptor(channel, auth.clone())
                            .max_decoding_message_size(MAX_MESSAGE_BYTES)
                            .max_encoding_message_size(MAX_MESSAGE_BYTES),
                    );
                }
                Err(error) => tracing::info!(address = %endpoint.uri(), %error, "learner unreachable"),
            }
        }
        tracing::info!(retry_in_ms = delay.as_millis() as u64, "no learner address answered");
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(5));
    }
}

/// Holds a presence-only weight stream open until it ends: the learner counts this actor as connected while it
/// is open and sends nothing on it. Its end (a learner restart, a cut link) tells the actor to register again.
pub(crate) async fn hold_presence(mut client: Client, actor_id: String, codec: Codec) {
    let request = SubscribeRequest { actor_id, codec: codec as i32, presence_only: true };
    let mut stream = match client.subscribe_weights(request).await {
        Ok(response) => response.into_inner(),
        Err(status) => {
            tracing::warn!(%status, "presence stream refused");
            return;
        }
    };
    loop {
        match stream.message().await {
            // A learner that does not know `presence_only` streams weights; they are not needed here.
            Ok(Some(_)) => {}
            Ok(None) => break,
            Err(status) => {
                tracing::info!(%status, "presence stream broke");
                break;
            }
        }
    }
}

/// The learner's newest weights; `held` when they are still the newest (the learner then sends no parameters).
pub(crate) async fn fetch_weights(
    client: &mut Client,
    actor_id: &str,
    codec: Codec,
    held: Option<&Arc<VersionedWeights>>,
) -> Result<Result<Arc<VersionedWeights>, tonic::Status>> {
    let request = GetWeightsRequest {
        actor_id: actor_id.to_owned(),
        codec: codec as i32,
        known_version: held.map(|weights| weights.version),
    };
    let mut delay = Duration::from_millis(100);
    let reply = loop {
        match client.get_weights(request.clone()).await {
            Ok(reply) => break reply.into_inner(),
            Err(status) if status.code() == Code::Unimplemented => {
                bail!("the learner is older than this actor: it has no GetWeights ({})", status.message())
            }
            // Over the learner's weights rate for this host (many actors starting at once): wait and ask again.
            Err(status) if status.code() == Code::ResourceExhausted => {
                tracing::info!(status = %status.message(), retry_in_ms = delay.as_millis() as u64, "weights request refused for rate");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => return Ok(Err(status)),
        }
    };
    match (reply.weights, held) {
        (Some(weights), _) => Ok(Ok(decode_weights(&weights)?)),
        (None, Some(held)) if held.version == reply.version => Ok(Ok(held.clone())),
        (None, _) => bail!("the learner sent no weights for version {}", reply.version),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedules_follow_the_learners_position_then_its_gradients_then_its_version() {
        let message = |gradients_used, schedule| Weights {
            version: 9,
            codec: Codec::F32Le as i32,
            parameters: codec::encode(&vec![0.5; PARAMETER_COUNT], Codec::F32Le).into(),
            lineage: Default::default(),
            gradients_used,
            schedule,
        };
        // A learner of this build says where its schedules are (pushes of a quarter the size: 4 gradients, 1).
        assert_eq!(decode_weights(&message(Some(4), Some(1.0))).unwrap().schedule, 1.0);
        // Earlier builds: the schedules counted gradients, and before that versions.
        assert_eq!(decode_weights(&message(Some(4), None)).unwrap().schedule, 4.0);
        assert_eq!(decode_weights(&message(None, None)).unwrap().schedule, 9.0);
    }
}

//! Validation of a gradient push: everything about one message that can be checked before it reaches the apply
//! thread. A refused push never touches the parameters.

use tonic::Status;
use vsn_common::a3c::RolloutStats;
use vsn_common::model::PARAMETER_COUNT;
use vsn_common::optim::global_norm;
use vsn_proto::codec::{self, DecodeError};
use vsn_proto::convert::FingerprintMismatch;
use vsn_proto::v1::{GradientPush, ModelFingerprint};

use super::PushLimits;

/// Why a message was refused, as the `reason` label of `vsn_learner_rejected_total` and the refusal counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Reason {
    /// Over the actor's push rate.
    Rate,
    /// Another model or codec.
    Fingerprint,
    /// A gradient of the wrong length.
    Length,
    /// A NaN or infinite value.
    NotFinite,
    /// A codec this build does not know.
    Codec,
    /// A global norm above the limit.
    Norm,
    /// Computed from a version the learner does not have yet.
    FutureVersion,
    /// Rollout statistics that cannot be true.
    Stats,
    /// A missing or wrong token.
    Token,
    /// Above the message size limit (refused by tonic before any handler).
    Oversized,
    /// Bytes that are no protobuf message (refused by tonic before any handler).
    Malformed,
}

impl Reason {
    /// The label, e.g. `not_finite`.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Rate => "rate",
            Reason::Fingerprint => "fingerprint",
            Reason::Length => "length",
            Reason::NotFinite => "not_finite",
            Reason::Codec => "codec",
            Reason::Norm => "norm",
            Reason::FutureVersion => "future_version",
            Reason::Stats => "stats",
            Reason::Token => "token",
            Reason::Oversized => "oversized",
            Reason::Malformed => "malformed",
        }
    }
}

/// A push refused, with what the actor is told.
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// The model fingerprint differs.
    #[error("{0}")]
    Fingerprint(#[from] FingerprintMismatch),
    /// The gradient bytes do not decode to this model's parameters.
    #[error("gradient refused: {0}")]
    Gradient(#[from] DecodeError),
    /// The global norm is above the limit.
    #[error("gradient refused: global norm {norm:.4e} above the limit {limit:.4e}")]
    Norm {
        /// The gradient's global L2 norm, before any clip.
        norm: f64,
        /// `--max-gradient-norm`.
        limit: f64,
    },
    /// The base version is newer than the learner's.
    #[error("gradient refused: base version {base} is newer than the learner's {current}")]
    FutureVersion {
        /// The version the gradient claims to come from.
        base: u64,
        /// The learner's version.
        current: u64,
    },
    /// More captures than appearances.
    #[error("rollout stats refused: more captures than appearances")]
    Stats,
}

impl Refusal {
    /// The refusal's reason label.
    pub fn reason(&self) -> Reason {
        match self {
            Refusal::Fingerprint(_) => Reason::Fingerprint,
            Refusal::Gradient(DecodeError::WrongLength { .. }) => Reason::Length,
            Refusal::Gradient(DecodeError::NotFinite { .. }) => Reason::NotFinite,
            Refusal::Gradient(DecodeError::UnsupportedCodec(_)) => Reason::Codec,
            Refusal::Norm { .. } => Reason::Norm,
            Refusal::FutureVersion { .. } => Reason::FutureVersion,
            Refusal::Stats => Reason::Stats,
        }
    }

    /// The gRPC status the actor gets: INVALID_ARGUMENT for a malformed push, OUT_OF_RANGE for the norm, and
    /// FAILED_PRECONDITION for a future version (the gradient may be fine, but the learner restarted from an
    /// older checkpoint than the weights it came from; the actor drops it and resubscribes).
    pub fn status(&self) -> Status {
        let message = self.to_string();
        match self {
            Refusal::Norm { .. } => Status::out_of_range(message),
            Refusal::FutureVersion { .. } => Status::failed_precondition(message),
            _ => Status::invalid_argument(message),
        }
    }
}

/// A push that passed every check, ready for the apply thread.
#[derive(Debug, Clone, PartialEq)]
pub struct Accepted {
    /// Who sent it.
    pub actor_id: String,
    /// The decoded gradient, in parameter order.
    pub gradient: Vec<f32>,
    /// Its global norm, taken once here for the limit and reused for the clip.
    pub norm: f64,
    /// The weight version it was computed from.
    pub base_version: u64,
    /// What the rollout saw.
    pub stats: RolloutStats,
}

/// Checks a push against the learner's fingerprint, the limits and the learner's `current` version: the
/// fingerprint, the gradient's length and finite values, its norm, its base version and its statistics, in
/// that order.
pub fn validate(
    push: GradientPush,
    fingerprint: &ModelFingerprint,
    limits: &PushLimits,
    current: u64,
) -> Result<Accepted, Refusal> {
    fingerprint.check(push.fingerprint.as_ref())?;
    let gradient = codec::decode(&push.gradient, fingerprint.codec, PARAMETER_COUNT)?;
    let norm = global_norm(&gradient);
    if limits.max_gradient_norm > 0.0 && norm > limits.max_gradient_norm {
        return Err(Refusal::Norm { norm, limit: limits.max_gradient_norm });
    }
    if push.base_version > current {
        return Err(Refusal::FutureVersion { base: push.base_version, current });
    }
    let stats = RolloutStats::from(push.stats.unwrap_or_default());
    if stats.captured > stats.appeared {
        return Err(Refusal::Stats);
    }
    Ok(Accepted { actor_id: push.actor_id, gradient, norm, base_version: push.base_version, stats })
}

#[cfg(test)]
mod tests {
    use vsn_proto::convert::fingerprint;
    use vsn_proto::v1::{Codec, RolloutStats as WireStats};

    use super::*;

    const LIMITS: PushLimits = PushLimits { max_push_rate: 0.0, max_gradient_norm: 1000.0 };

    fn push(values: &[f32], base_version: u64) -> GradientPush {
        GradientPush {
            actor_id: "a".into(),
            fingerprint: Some(fingerprint(Codec::F32Le)),
            base_version,
            gradient: codec::encode(values, Codec::F32Le).into(),
            stats: Some(WireStats { captured: 1, appeared: 2, ..WireStats::default() }),
            reply_with_weights: false,
        }
    }

    fn reason(push: GradientPush) -> Reason {
        validate(push, &fingerprint(Codec::F32Le), &LIMITS, 5).unwrap_err().reason()
    }

    #[test]
    fn a_good_push_is_accepted_with_its_norm() {
        let accepted = validate(push(&vec![0.0; PARAMETER_COUNT], 5), &fingerprint(Codec::F32Le), &LIMITS, 5);
        let accepted = accepted.unwrap();
        assert_eq!((accepted.norm, accepted.base_version, accepted.stats.captured), (0.0, 5, 1));
        let mut values = vec![0.0; PARAMETER_COUNT];
        values[3] = 3.0;
        values[9] = 4.0;
        assert_eq!(validate(push(&values, 0), &fingerprint(Codec::F32Le), &LIMITS, 5).unwrap().norm, 5.0);
    }

    #[test]
    fn each_defect_is_refused_with_its_reason_and_status() {
        let good = vec![0.01f32; PARAMETER_COUNT];
        let wrong_model = GradientPush { fingerprint: Some(fingerprint(Codec::Bf16Le)), ..push(&good, 0) };
        assert_eq!(reason(wrong_model), Reason::Fingerprint);
        assert_eq!(reason(GradientPush { fingerprint: None, ..push(&good, 0) }), Reason::Fingerprint);
        assert_eq!(reason(push(&good[1..], 0)), Reason::Length);
        let mut nan = good.clone();
        nan[7] = f32::NAN;
        assert_eq!(reason(push(&nan, 0)), Reason::NotFinite);
        let huge = vec![10.0f32; PARAMETER_COUNT];
        let refusal = validate(push(&huge, 0), &fingerprint(Codec::F32Le), &LIMITS, 5).unwrap_err();
        assert_eq!((refusal.reason(), refusal.status().code()), (Reason::Norm, tonic::Code::OutOfRange));
        let refusal = validate(push(&good, 6), &fingerprint(Codec::F32Le), &LIMITS, 5).unwrap_err();
        assert_eq!(
            (refusal.reason(), refusal.status().code()),
            (Reason::FutureVersion, tonic::Code::FailedPrecondition)
        );
        let lying = GradientPush {
            stats: Some(WireStats { captured: 3, appeared: 2, ..WireStats::default() }),
            ..push(&good, 0)
        };
        let refusal = validate(lying, &fingerprint(Codec::F32Le), &LIMITS, 5).unwrap_err();
        assert_eq!((refusal.reason(), refusal.status().code()), (Reason::Stats, tonic::Code::InvalidArgument));
    }

    #[test]
    fn no_norm_limit_when_zero() {
        let limits = PushLimits { max_gradient_norm: 0.0, ..LIMITS };
        let huge = vec![1e6f32; PARAMETER_COUNT];
        assert!(validate(push(&huge, 0), &fingerprint(Codec::F32Le), &limits, 5).is_ok());
    }
}

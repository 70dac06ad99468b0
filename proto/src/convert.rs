//! The one place where `common`'s types meet the wire: the model fingerprint of this build, its comparison with
//! a peer's, and rollout statistics both ways.
//!
//! Architecture invariant: conversions live here, in `proto`, which depends on `common`; `common` never sees a
//! wire type.

use vsn_common::a3c::RolloutStats;
use vsn_common::model::{ARCHITECTURE, PARAMETER_COUNT};

use crate::v1::{self, Codec, ModelFingerprint};

/// The fingerprint of the model this build holds, with gradients and weights in `codec`.
pub fn fingerprint(codec: Codec) -> ModelFingerprint {
    ModelFingerprint {
        architecture: ARCHITECTURE.to_owned(),
        parameter_count: PARAMETER_COUNT as u64,
        codec: codec as i32,
    }
}

/// A peer's fingerprint that is missing or differs from ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FingerprintMismatch {
    /// The message carried no fingerprint.
    #[error("no model fingerprint given")]
    Missing,
    /// Every field that differs, with the peer's value and ours.
    #[error("model fingerprint mismatch: {}", differences.join("; "))]
    Differs {
        /// One line a field, e.g. `parameter count 99 (learner: 173958)`.
        differences: Vec<String>,
    },
}

/// The codec's wire name, or `unknown (N)` for a number this build does not know.
fn codec_name(codec: i32) -> String {
    Codec::try_from(codec).map_or_else(|_| format!("unknown ({codec})"), |c| c.as_str_name().to_owned())
}

impl ModelFingerprint {
    /// Checks a peer's fingerprint (`None` when the message carried none) against this one, ours.
    pub fn check(&self, theirs: Option<&ModelFingerprint>) -> Result<(), FingerprintMismatch> {
        let Some(theirs) = theirs else { return Err(FingerprintMismatch::Missing) };
        let mut differences = Vec::new();
        if theirs.architecture != self.architecture {
            differences.push(format!("architecture {:?} (learner: {:?})", theirs.architecture, self.architecture));
        }
        if theirs.parameter_count != self.parameter_count {
            differences.push(format!("parameter count {} (learner: {})", theirs.parameter_count, self.parameter_count));
        }
        if theirs.codec != self.codec {
            differences.push(format!("codec {} (learner: {})", codec_name(theirs.codec), codec_name(self.codec)));
        }
        if differences.is_empty() { Ok(()) } else { Err(FingerprintMismatch::Differs { differences }) }
    }
}

/// The rollout statistics' fields, listed once: the wire message and `common`'s type hold the same ones, and a
/// field added to one but not the other fails to compile here.
macro_rules! rollout_stats {
    ($from:expr => $to:ident) => {
        $to {
            agent_steps: $from.agent_steps,
            episodes: $from.episodes,
            captured: $from.captured,
            appeared: $from.appeared,
            entropy: $from.entropy,
            live_g_fraction: $from.live_g_fraction,
            summed_feature_norm: $from.summed_feature_norm,
            value_loss: $from.value_loss,
            explained_variance: $from.explained_variance,
        }
    };
}

impl From<&RolloutStats> for v1::RolloutStats {
    fn from(stats: &RolloutStats) -> Self {
        rollout_stats!(stats => Self)
    }
}

impl From<v1::RolloutStats> for RolloutStats {
    fn from(stats: v1::RolloutStats) -> Self {
        rollout_stats!(stats => Self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_fingerprint_passes_and_every_difference_is_named() {
        let ours = fingerprint(Codec::F32Le);
        assert_eq!(ours.check(Some(&fingerprint(Codec::F32Le))), Ok(()));
        let theirs = ModelFingerprint { architecture: "rn-v0".into(), parameter_count: 99, codec: 7 };
        let message = ours.check(Some(&theirs)).unwrap_err().to_string();
        for part in ["architecture \"rn-v0\"", "parameter count 99", "codec unknown (7) (learner: CODEC_F32_LE)"] {
            assert!(message.contains(part), "{message}");
        }
        assert_eq!(ours.check(None).unwrap_err().to_string(), "no model fingerprint given");
    }

    #[test]
    fn rollout_stats_survive_the_round_trip() {
        let stats = RolloutStats {
            agent_steps: 1,
            episodes: 2,
            captured: 3,
            appeared: 4,
            entropy: 0.5,
            live_g_fraction: 0.25,
            summed_feature_norm: 7.0,
            value_loss: 0.125,
            explained_variance: -0.5,
        };
        assert_eq!(RolloutStats::from(v1::RolloutStats::from(&stats)), stats);
    }
}

//! Validation of a gradient push: everything about one message that can be checked before it reaches the apply
//! thread. A refused push never touches the parameters.

use tonic::Status;
use vsn_common::a3c::RolloutStats;
use vsn_common::model::PARAMETER_COUNT;
use vsn_common::optim::global_norm;
use vsn_proto::codec::{self, DecodeError};
use vsn_proto::convert::FingerprintMismatch;
use vsn_proto::v1::{GradientPush, ModelFingerprint};

use super::options::PushLimits;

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
    /// An actor id longer than [`MAX_ACTOR_ID_BYTES`].
    ActorId,
    /// A new actor id while the rate limiter's table is full of active ones.
    TooManyActors,
    /// A push id whose session is too long.
    PushId,
    /// Computed from weights of another learner start.
    Lineage,
    /// Over one peer address's push rate.
    HostRate,
    /// Over one client's rate of weight messages (`GetWeights` that sends parameters).
    WeightsRate,
    /// A weight stream beyond those one client may hold open.
    Streams,
    /// A relay's sum that cannot be what its members add up to, or that this learner does not take.
    Relayed,
    /// A relayed sum from a client without the relay credential.
    RelayRole,
    /// A relay's member whose actor (or session) did not register through that relay.
    NotRegistered,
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
            Reason::ActorId => "actor_id",
            Reason::TooManyActors => "too_many_actors",
            Reason::PushId => "push_id",
            Reason::Lineage => "lineage",
            Reason::HostRate => "host_rate",
            Reason::WeightsRate => "weights_rate",
            Reason::Streams => "streams",
            Reason::Relayed => "relayed",
            Reason::RelayRole => "relay_role",
            Reason::NotRegistered => "not_registered",
        }
    }
}

/// The longest actor id the learner takes, in bytes; checked before anything is stored or logged under it.
pub const MAX_ACTOR_ID_BYTES: usize = 128;

/// Refuses an actor id longer than [`MAX_ACTOR_ID_BYTES`].
pub fn check_actor_id(id: &str) -> Result<(), Status> {
    if id.len() > MAX_ACTOR_ID_BYTES {
        return Err(Status::invalid_argument(format!(
            "actor id of {} bytes refused: at most {MAX_ACTOR_ID_BYTES}",
            id.len()
        )));
    }
    Ok(())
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
        /// `--refuse-norm-above`.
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
    /// Rollout statistics no rollout of these settings can produce.
    #[error("rollout stats refused: {0}")]
    Stats(String),
    /// A push id whose session is too long.
    #[error("push id refused: a session of {0} bytes, at most 64")]
    PushId(usize),
    /// Computed from weights of another learner start.
    #[error(
        "gradient refused: computed from weights of another learner start (it restarted, or this is another run); \
         register again"
    )]
    Lineage,
    /// A relay's sum that its members cannot add up to, or one this learner does not take.
    #[error("relayed sum refused: {0}")]
    Relayed(String),
    /// Members of a relay's sum refused on their own (by index), each with its own refusal: the sum is not
    /// applied, and the relay answers those members and sends the others again.
    #[error("relayed sum refused: {} of its members refused", .0.len())]
    Members(Vec<(u32, Refusal)>),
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
            Refusal::Stats(_) => Reason::Stats,
            Refusal::PushId(_) => Reason::PushId,
            Refusal::Lineage => Reason::Lineage,
            Refusal::Relayed(_) | Refusal::Members(_) => Reason::Relayed,
        }
    }

    /// The gRPC status the actor gets: INVALID_ARGUMENT for a malformed push, OUT_OF_RANGE for the norm, and
    /// FAILED_PRECONDITION for a future version (the gradient may be fine, but the learner restarted from an
    /// older checkpoint than the weights it came from; the actor drops it and resubscribes).
    pub fn status(&self) -> Status {
        let message = self.to_string();
        match self {
            Refusal::Norm { .. } => Status::out_of_range(message),
            Refusal::FutureVersion { .. } | Refusal::Lineage => Status::failed_precondition(message),
            _ => Status::invalid_argument(message),
        }
    }
}

/// A push that passed every check, ready for the apply thread.
#[derive(Debug, Clone, PartialEq)]
pub struct Accepted {
    /// Who sent it.
    pub actor_id: String,
    /// The client it came from (`service::client_identity`), set by the service; empty when unknown.
    pub client: String,
    /// The decoded gradient, in parameter order.
    pub gradient: Vec<f32>,
    /// Its global norm, taken once here for the limit and reused for the clip.
    pub norm: f64,
    /// The weight version it was computed from.
    pub base_version: u64,
    /// What the rollout saw.
    pub stats: RolloutStats,
    /// Its identity, when the actor sent one: what makes applying it at most once possible.
    pub id: Option<super::dedup::PushId>,
    /// The other clients its session registered through (`registrations`), where a copy sent over another path
    /// is looked for; set by the service.
    pub paths: Vec<String>,
    /// The sender's slot in a reproducible run (set by the service from its registration).
    pub slot: Option<u32>,
    /// The gradients a relay summed into `gradient` (each clipped to `max_grad_norm` before it was added); empty
    /// for an actor's own push. The push's `stats` are then the members' totals and `norm` that of the sum.
    pub relayed: Vec<RelayedMember>,
}

/// What a relay's sum saw: its members' agent steps, episodes, captures and appearances added up (the
/// statistics of a rollout that are counts; the others are each member's own).
pub fn member_totals(members: &[RelayedMember]) -> RolloutStats {
    let mut stats = RolloutStats::default();
    for member in members {
        stats.agent_steps += member.stats.agent_steps;
        stats.episodes += member.stats.episodes;
        stats.captured += member.stats.captured;
        stats.appeared += member.stats.appeared;
    }
    stats
}

/// One actor's gradient in a relay's sum, as validated: what the apply thread would have known of its push.
#[derive(Debug, Clone, PartialEq)]
pub struct RelayedMember {
    /// The actor it came from.
    pub actor_id: String,
    /// The weight version it was computed from.
    pub base_version: u64,
    /// What its rollout saw.
    pub stats: RolloutStats,
    /// Its global norm before the relay clipped it.
    pub norm: f64,
    /// Its push identity, keyed by the relay that sent it (set by the service).
    pub id: Option<super::dedup::PushId>,
    /// The other clients its session registered through, as [`Accepted::paths`].
    pub paths: Vec<String>,
}

impl Accepted {
    /// Gradients the push holds: 1, or a relay's members.
    pub fn gradients(&self) -> usize {
        self.relayed.len().max(1)
    }
}

/// Gradients one relayed sum may hold.
pub const MAX_RELAYED_GRADIENTS: usize = 1024;

/// Environments one push may report at most: the bound of `envs_per_actor` and of an actor's `--envs`.
pub const MAX_ENVS_PER_PUSH: u64 = vsn_common::config::MAX_ENVS_PER_ACTOR as u64;

/// What one rollout of the run's settings can report, from its scenario and `t_max`: `t_max` steps of at most
/// [`MAX_ENVS_PER_PUSH`] environments; episodes no shorter than the scenario's shortest (plus one each environment
/// had under way); in each, no more objects than the scenario's most. The counters and metrics add what pushes
/// claim, so a claim beyond this is refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatsBounds {
    /// Agent steps one push may report: `t_max × MAX_ENVS_PER_PUSH`.
    pub max_agent_steps: u64,
    /// The rollout length.
    pub t_max: u64,
    /// The shortest episode, in agent steps.
    pub min_episode_steps: u64,
    /// The most objects an episode holds.
    pub max_objects: u64,
    /// The run's clip (`max_grad_norm`, 0 for none): a relay's sum is no longer than its members' clipped norms.
    pub max_grad_norm: f64,
    /// Whether relayed sums are taken: not when the batch rule needs every gradient's own squares (`sum`,
    /// `adascale`), which a sum does not carry.
    pub relayed_sums: bool,
}

impl StatsBounds {
    /// The bounds for rollouts of `config`.
    pub fn for_run(config: &vsn_common::config::RunConfig) -> Self {
        let t_max = u64::from(config.training.t_max).max(1);
        Self {
            max_agent_steps: t_max * MAX_ENVS_PER_PUSH,
            t_max,
            min_episode_steps: u64::from(config.scenario.episode.agent_steps.min).max(1),
            max_objects: u64::from(config.scenario.objects.count.max),
            max_grad_norm: config.training.max_grad_norm,
            relayed_sums: !config.training.batch_lr_scaling.single_gradient_statistics(),
        }
    }

    /// Checks one push's statistics; the refusal says which claim is impossible.
    pub fn check(&self, stats: &RolloutStats) -> Result<(), Refusal> {
        let refuse = |what: String| Err(Refusal::Stats(what));
        if stats.agent_steps > self.max_agent_steps {
            return refuse(format!(
                "{} agent steps, above the {} a rollout can take",
                stats.agent_steps, self.max_agent_steps
            ));
        }
        // Each environment (agent_steps / t_max of them) may finish one episode it had under way, then one per
        // shortest episode.
        let max_episodes = stats.agent_steps / self.min_episode_steps + stats.agent_steps.div_ceil(self.t_max);
        if stats.episodes > max_episodes.min(stats.agent_steps) {
            return refuse(format!(
                "{} episodes finished in {} agent steps, where episodes take at least {} steps",
                stats.episodes, stats.agent_steps, self.min_episode_steps
            ));
        }
        if stats.appeared > stats.episodes.saturating_mul(self.max_objects) {
            return refuse(format!(
                "{} appearances in {} episodes of at most {} objects",
                stats.appeared, stats.episodes, self.max_objects
            ));
        }
        if stats.captured > stats.appeared {
            return refuse(format!("{} captures of {} appearances", stats.captured, stats.appeared));
        }
        let max_entropy = (vsn_common::sim::Action::COUNT as f64).ln() + 1e-6;
        let floats = [
            ("entropy", stats.entropy, 0.0, max_entropy),
            ("live_g_fraction", stats.live_g_fraction, 0.0, 1.0),
            ("summed_feature_norm", stats.summed_feature_norm, 0.0, f64::MAX),
            ("value_loss", stats.value_loss, 0.0, f64::MAX),
            ("explained_variance", stats.explained_variance, f64::MIN, 1.0),
        ];
        for (name, value, low, high) in floats {
            if !(value.is_finite() && (low..=high).contains(&value)) {
                return refuse(format!("{name} {value} outside [{low}, {high}]"));
            }
        }
        Ok(())
    }
}

/// Checks a push against the learner's fingerprint, the limits and the learner's `current` version: the
/// fingerprint, the gradient's length and finite values, its norm, its base version and its statistics, in
/// that order.
pub fn validate(
    push: GradientPush,
    fingerprint: &ModelFingerprint,
    limits: &PushLimits,
    bounds: &StatsBounds,
    lineage: &[u8],
    current: u64,
) -> Result<Accepted, Refusal> {
    fingerprint.check(push.fingerprint.as_ref())?;
    // Unset from actors of earlier builds, which the version checks alone guard.
    if !push.lineage.is_empty() && push.lineage != lineage {
        return Err(Refusal::Lineage);
    }
    let gradient = codec::decode(&push.gradient, fingerprint.codec, PARAMETER_COUNT)?;
    let norm = global_norm(&gradient);
    let id = push_id(push.id)?;
    if let Some(sum) = push.relayed {
        let relayed = validate_members(sum, norm, fingerprint.codec, limits, bounds, current)?;
        let base_version = relayed.iter().map(|m| m.base_version).min().unwrap_or(0);
        let stats = member_totals(&relayed);
        let actor_id = push.actor_id;
        return Ok(Accepted {
            actor_id,
            client: String::new(),
            gradient,
            norm,
            base_version,
            stats,
            id,
            paths: Vec::new(),
            slot: None,
            relayed,
        });
    }
    if limits.refuse_norm_above > 0.0 && norm > limits.refuse_norm_above {
        return Err(Refusal::Norm { norm, limit: limits.refuse_norm_above });
    }
    if push.base_version > current {
        return Err(Refusal::FutureVersion { base: push.base_version, current });
    }
    let stats = RolloutStats::from(push.stats.unwrap_or_default());
    bounds.check(&stats)?;
    let actor_id = push.actor_id;
    Ok(Accepted {
        actor_id,
        client: String::new(),
        gradient,
        norm,
        base_version: push.base_version,
        stats,
        id,
        paths: Vec::new(),
        slot: None,
        relayed: Vec::new(),
    })
}

/// A push id as the apply thread keys it (the client is the service's to fill in); `None` for none or an empty
/// session.
fn push_id(id: Option<vsn_proto::v1::PushId>) -> Result<Option<super::dedup::PushId>, Refusal> {
    match id {
        Some(id) if id.session.len() > super::dedup::MAX_SESSION_BYTES => Err(Refusal::PushId(id.session.len())),
        Some(id) if !id.session.is_empty() => Ok(Some(super::dedup::PushId {
            client: String::new(),
            session: id.session.to_vec(),
            sequence: id.sequence,
        })),
        _ => Ok(None),
    }
}

/// The largest relative error the relay's arithmetic and its codec can add to a sum of `members` clipped
/// gradients: the clip's scaling and the f32 additions (a few units of f32's roundoff each), then the encoding's
/// rounding of every value (half a unit in the last place: 2⁻²⁴ for f32, 2⁻⁸ for bf16), which can lengthen the
/// whole vector by as much.
pub fn sum_slack(members: usize, codec: i32) -> f64 {
    let f32_unit = f64::from(f32::EPSILON) / 2.0;
    let rounding = match vsn_proto::v1::Codec::try_from(codec) {
        Ok(vsn_proto::v1::Codec::Bf16Le) => 2f64.powi(-8),
        _ => f32_unit,
    };
    let arithmetic = (members as f64 + 4.0) * f32_unit;
    (1.0 + arithmetic) * (1.0 + rounding) - 1.0
}

/// Checks a relay's members as their own pushes would be checked (actor id, norm limit, base version,
/// statistics, identity), each on its own: members refused are named with their refusals
/// ([`Refusal::Members`]), so that the others are not refused with them. Then, of the sum as a whole: that no
/// actor or identity is in it twice, and that the sum of norm `sum_norm` is no longer than the members' norms
/// clipped to the run's `max_grad_norm` add up to (the triangle inequality, with the slack of the relay's
/// arithmetic and of `codec`'s rounding, [`sum_slack`]): a relay cannot claim gradients it did not add.
fn validate_members(
    sum: vsn_proto::v1::RelayedSum,
    sum_norm: f64,
    codec: i32,
    limits: &PushLimits,
    bounds: &StatsBounds,
    current: u64,
) -> Result<Vec<RelayedMember>, Refusal> {
    let refuse = |what: String| Err(Refusal::Relayed(what));
    if !bounds.relayed_sums {
        return refuse(
            "this learner's batch_lr_scaling needs every gradient's own squares, which a relayed sum does not carry: \
             connect the actors straight to the learner"
                .into(),
        );
    }
    if sum.members.is_empty() || sum.members.len() > MAX_RELAYED_GRADIENTS {
        return refuse(format!("{} members, where a sum holds 1 to {MAX_RELAYED_GRADIENTS}", sum.members.len()));
    }
    let mut actors = std::collections::HashSet::new();
    let mut ids = std::collections::HashSet::new();
    let mut members = Vec::with_capacity(sum.members.len());
    let mut refused = Vec::new();
    let mut bound = 0.0;
    for (index, member) in sum.members.into_iter().enumerate() {
        if member.actor_id.len() > MAX_ACTOR_ID_BYTES {
            return refuse(format!(
                "a member's actor id of {} bytes, at most {MAX_ACTOR_ID_BYTES}",
                member.actor_id.len()
            ));
        }
        if !actors.insert(member.actor_id.clone()) {
            return refuse(format!("actor {:?} twice in one sum", member.actor_id));
        }
        let norm = member.norm;
        if !(norm.is_finite() && norm >= 0.0) {
            return refuse(format!("actor {:?}'s norm {norm}", member.actor_id));
        }
        let id = push_id(member.id)?;
        if let Some(id) = &id
            && !ids.insert((id.session.clone(), id.sequence))
        {
            return refuse(format!("push {} of one session twice in one sum", id.sequence));
        }
        bound += if bounds.max_grad_norm > 0.0 { norm.min(bounds.max_grad_norm) } else { norm };
        let stats = RolloutStats::from(member.stats.unwrap_or_default());
        let own = if limits.refuse_norm_above > 0.0 && norm > limits.refuse_norm_above {
            Err(Refusal::Norm { norm, limit: limits.refuse_norm_above })
        } else if member.base_version > current {
            Err(Refusal::FutureVersion { base: member.base_version, current })
        } else {
            bounds.check(&stats)
        };
        match own {
            Ok(()) => members.push(RelayedMember {
                actor_id: member.actor_id,
                base_version: member.base_version,
                stats,
                norm,
                id,
                paths: Vec::new(),
            }),
            Err(refusal) => refused.push((index as u32, refusal)),
        }
    }
    let count = members.len() + refused.len();
    if sum_norm > bound * (1.0 + sum_slack(count, codec)) + 1e-6 {
        return refuse(format!(
            "a sum of norm {sum_norm:.6e} from {count} gradients whose clipped norms add up to {bound:.6e}"
        ));
    }
    if !refused.is_empty() {
        return Err(Refusal::Members(refused));
    }
    Ok(members)
}

#[cfg(test)]
mod tests {
    use vsn_proto::convert::fingerprint;
    use vsn_proto::v1::{Codec, RolloutStats as WireStats};

    use super::*;

    const LIMITS: PushLimits = PushLimits {
        max_push_rate: 0.0,
        refuse_norm_above: 1000.0,
        max_host_push_rate: 0.0,
        max_host_weights_rate: 0.0,
    };
    const BOUNDS: StatsBounds = StatsBounds {
        max_agent_steps: 160,
        t_max: 20,
        min_episode_steps: 10,
        max_objects: 50,
        max_grad_norm: 40.0,
        relayed_sums: true,
    };

    fn push(values: &[f32], base_version: u64) -> GradientPush {
        GradientPush {
            actor_id: "a".into(),
            fingerprint: Some(fingerprint(Codec::F32Le)),
            base_version,
            gradient: codec::encode(values, Codec::F32Le).into(),
            stats: Some(WireStats { agent_steps: 160, episodes: 1, captured: 1, appeared: 2, ..WireStats::default() }),
            reply_with_weights: false,
            id: None,
            lineage: bytes::Bytes::new(),
            relayed: None,
        }
    }

    /// A relay's sum of `members` (actor id, base version, claimed norm) with every parameter `value`.
    fn sum(value: f32, members: &[(&str, u64, f64)]) -> GradientPush {
        let members = members
            .iter()
            .enumerate()
            .map(|(index, &(actor, base_version, norm))| vsn_proto::v1::RelayedGradient {
                actor_id: actor.into(),
                base_version,
                stats: push(&[], 0).stats,
                norm,
                id: Some(vsn_proto::v1::PushId { session: b"s".to_vec().into(), sequence: index as u64 }),
            })
            .collect();
        GradientPush {
            relayed: Some(vsn_proto::v1::RelayedSum { members }),
            stats: None,
            ..push(&vec![value; PARAMETER_COUNT], 0)
        }
    }

    fn reason(push: GradientPush) -> Reason {
        validate(push, &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap_err().reason()
    }

    #[test]
    fn a_relayed_sum_is_accepted_as_its_members_and_refused_when_they_cannot_add_up_to_it() {
        // Every parameter 1e-3: the sum's norm is √P·1e-3.
        let norm = (PARAMETER_COUNT as f64).sqrt() * 1e-3;
        let good = sum(1e-3, &[("a", 3, norm), ("b", 5, 2.0 * norm)]);
        let accepted = validate(good, &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap();
        assert_eq!(accepted.gradients(), 2);
        assert_eq!(accepted.base_version, 3, "the oldest member's");
        assert_eq!(accepted.stats.agent_steps, 320, "the members' totals");
        let ids: Vec<_> = accepted.relayed.iter().map(|m| m.id.clone().unwrap().client).collect();
        assert_eq!(ids, ["", ""], "members are keyed by the client that sent them, which the service knows");
        // Longer than the members' norms clipped (40 each) add up to: gradients the relay did not add.
        let long = sum(1.0, &[("a", 3, 50.0), ("b", 3, 50.0)]);
        assert_eq!(reason(long), Reason::Relayed);
        assert_eq!(reason(sum(1e-3, &[("a", 3, norm), ("a", 4, norm)])), Reason::Relayed, "one actor twice");
        assert_eq!(reason(sum(1e-3, &[("a", 3, f64::NAN)])), Reason::Relayed);
        assert_eq!(reason(sum(1e-3, &[])), Reason::Relayed, "an empty sum");
        let squares = StatsBounds { relayed_sums: false, ..BOUNDS };
        let refusal = validate(sum(1e-3, &[("a", 3, norm)]), &fingerprint(Codec::F32Le), &LIMITS, &squares, b"", 5);
        assert_eq!(refusal.unwrap_err().reason(), Reason::Relayed, "a rule that needs each gradient's squares");
    }

    #[test]
    fn members_are_refused_one_by_one_and_their_neighbours_are_not() {
        let norm = (PARAMETER_COUNT as f64).sqrt() * 1e-3;
        let members = [("a", 3, norm), ("future", 6, norm), ("b", 5, norm), ("huge", 3, 2000.0)];
        let refusal = validate(sum(1e-3, &members), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5);
        let Err(Refusal::Members(refused)) = refusal else { panic!("{refusal:?}") };
        let reasons: Vec<(u32, Reason)> = refused.iter().map(|(index, r)| (*index, r.reason())).collect();
        assert_eq!(reasons, [(1, Reason::FutureVersion), (3, Reason::Norm)], "a and b are not refused");
        let codes: Vec<tonic::Code> = refused.iter().map(|(_, r)| r.status().code()).collect();
        assert_eq!(codes, [tonic::Code::FailedPrecondition, tonic::Code::OutOfRange]);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(16))]
        /// A bf16 relay's honest sums pass the triangle check: heavy-tailed gradients, many at the clip, clipped
        /// and summed in f32 as the relay does, then rounded to bf16 as it sends them.
        #[test]
        fn honest_bf16_sums_of_clipped_gradients_are_never_refused(
            seed in 0u64..u64::MAX,
            members in 1usize..24,
            scale in 0.5f64..200.0,
        ) {
            use rand::{RngExt, SeedableRng};
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
            let clip = BOUNDS.max_grad_norm;
            let mut total = vec![0f32; PARAMETER_COUNT];
            let mut claims = Vec::new();
            for m in 0..members {
                // Cauchy-like tails: a few coordinates carry most of the norm.
                let mut g: Vec<f32> = (0..PARAMETER_COUNT)
                    .map(|_| {
                        let u: f64 = rng.random_range(1e-6..1.0);
                        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                        (sign * scale * 1e-3 / u) as f32
                    })
                    .collect();
                let norm = global_norm(&g);
                vsn_common::optim::clip_to_norm(&mut g, norm, clip);
                total.iter_mut().zip(&g).for_each(|(t, v)| *t += v);
                claims.push((format!("actor-{m}"), norm));
            }
            let relayed = claims
                .iter()
                .enumerate()
                .map(|(index, (actor, norm))| vsn_proto::v1::RelayedGradient {
                    actor_id: actor.clone(),
                    base_version: 0,
                    stats: push(&[], 0).stats,
                    norm: *norm,
                    id: Some(vsn_proto::v1::PushId { session: b"s".to_vec().into(), sequence: index as u64 }),
                })
                .collect();
            let push = GradientPush {
                fingerprint: Some(fingerprint(Codec::Bf16Le)),
                gradient: codec::encode(&total, Codec::Bf16Le).into(),
                relayed: Some(vsn_proto::v1::RelayedSum { members: relayed }),
                stats: None,
                ..push(&[], 0)
            };
            let limits = PushLimits { refuse_norm_above: 0.0, ..LIMITS };
            let checked = validate(push, &fingerprint(Codec::Bf16Le), &limits, &BOUNDS, b"", 5);
            proptest::prop_assert!(checked.is_ok(), "{:?}", checked.err());
        }
    }

    #[test]
    fn the_slack_is_bf16s_rounding_for_bf16_sums_and_f32s_for_f32_sums() {
        // A clipped gradient of norm 40 comes out of a bf16 relay at up to 40 · (1 + 2⁻⁸) ≈ 40.16.
        assert!(sum_slack(1, Codec::Bf16Le as i32) > 40.05 / 40.0 - 1.0);
        assert!(sum_slack(1, Codec::Bf16Le as i32) < 4e-3);
        assert!(sum_slack(256, Codec::F32Le as i32) < 1e-4, "f32 sums keep a tight bound");
    }

    #[test]
    fn a_good_push_is_accepted_with_its_norm() {
        let accepted =
            validate(push(&vec![0.0; PARAMETER_COUNT], 5), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5);
        let accepted = accepted.unwrap();
        assert_eq!((accepted.norm, accepted.base_version, accepted.stats.captured), (0.0, 5, 1));
        let mut values = vec![0.0; PARAMETER_COUNT];
        values[3] = 3.0;
        values[9] = 4.0;
        assert_eq!(validate(push(&values, 0), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap().norm, 5.0);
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
        let refusal = validate(push(&huge, 0), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap_err();
        assert_eq!((refusal.reason(), refusal.status().code()), (Reason::Norm, tonic::Code::OutOfRange));
        let refusal = validate(push(&good, 6), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap_err();
        assert_eq!(
            (refusal.reason(), refusal.status().code()),
            (Reason::FutureVersion, tonic::Code::FailedPrecondition)
        );
        let lying = GradientPush {
            stats: Some(WireStats { captured: 3, appeared: 2, ..WireStats::default() }),
            ..push(&good, 0)
        };
        let refusal = validate(lying, &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap_err();
        assert_eq!((refusal.reason(), refusal.status().code()), (Reason::Stats, tonic::Code::InvalidArgument));
    }

    #[test]
    fn impossible_rollout_stats_are_refused_and_say_which() {
        let good = vec![0.01f32; PARAMETER_COUNT];
        let base = WireStats {
            agent_steps: 160,
            episodes: 2,
            captured: 3,
            appeared: 9,
            entropy: 1.2,
            live_g_fraction: 0.5,
            summed_feature_norm: 4.0,
            value_loss: 0.1,
            explained_variance: 0.25,
        };
        let with = |stats: WireStats| GradientPush { stats: Some(stats), ..push(&good, 0) };
        assert!(validate(with(base), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).is_ok());
        let most = WireStats { episodes: 24, appeared: 24 * 50, captured: 0, ..base };
        assert!(validate(with(most), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).is_ok(), "the bounds");
        let lies = [
            (WireStats { agent_steps: 1_000_000_000_000_000, ..base }, "agent steps"),
            // 8 environments of 20 steps each finish at most 160 / 10 + 8 episodes of 10 steps or more.
            (WireStats { episodes: 25, ..base }, "episodes finished"),
            // 2 episodes of at most 50 objects.
            (WireStats { appeared: 101, captured: 0, ..base }, "appearances in"),
            (WireStats { captured: 10, ..base }, "captures of"),
            (WireStats { entropy: f64::NAN, ..base }, "entropy"),
            (WireStats { entropy: 2.0, ..base }, "entropy"),
            (WireStats { live_g_fraction: 1.5, ..base }, "live_g_fraction"),
            (WireStats { value_loss: f64::INFINITY, ..base }, "value_loss"),
            (WireStats { summed_feature_norm: -1.0, ..base }, "summed_feature_norm"),
            (WireStats { explained_variance: 1.5, ..base }, "explained_variance"),
            (WireStats { explained_variance: f64::NEG_INFINITY, ..base }, "explained_variance"),
        ];
        for (stats, what) in lies {
            let refusal = validate(with(stats), &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"", 5).unwrap_err();
            assert_eq!(refusal.reason(), Reason::Stats, "{stats:?}");
            assert!(refusal.to_string().contains(what), "{refusal} for {stats:?}");
        }
    }

    #[test]
    fn a_gradient_of_another_lineage_is_refused_and_one_without_a_lineage_is_not() {
        let good = vec![0.01f32; PARAMETER_COUNT];
        let ours = GradientPush { lineage: b"ours".to_vec().into(), ..push(&good, 0) };
        let theirs = GradientPush { lineage: b"theirs".to_vec().into(), ..push(&good, 0) };
        let check = |push| validate(push, &fingerprint(Codec::F32Le), &LIMITS, &BOUNDS, b"ours", 5);
        assert!(check(ours).is_ok());
        assert!(check(push(&good, 0)).is_ok(), "earlier actors send none");
        let refused = check(theirs).unwrap_err();
        assert_eq!((refused.reason(), refused.status().code()), (Reason::Lineage, tonic::Code::FailedPrecondition));
        assert!(refused.to_string().contains("another learner start"), "{refused}");
    }

    #[test]
    fn actor_ids_have_a_maximum_length() {
        assert!(check_actor_id(&"a".repeat(MAX_ACTOR_ID_BYTES)).is_ok());
        let refused = check_actor_id(&"a".repeat(MAX_ACTOR_ID_BYTES + 1)).unwrap_err();
        assert_eq!(refused.code(), tonic::Code::InvalidArgument);
        assert!(refused.message().contains("at most 128"), "{refused:?}");
    }

    #[test]
    fn no_norm_limit_when_zero() {
        let limits = PushLimits { refuse_norm_above: 0.0, ..LIMITS };
        let huge = vec![1e6f32; PARAMETER_COUNT];
        assert!(validate(push(&huge, 0), &fingerprint(Codec::F32Le), &limits, &BOUNDS, b"", 5).is_ok());
    }
}

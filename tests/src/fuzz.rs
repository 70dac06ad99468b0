//! The bodies of the fuzz targets: what every untrusted input of the system goes through, with the invariants
//! that must hold whatever the bytes. `fuzz/` (cargo fuzz, libFuzzer) drives them with generated inputs; the
//! integration test `fuzz_corpus` runs every committed input of `fuzz/corpus/` through them, so that an input
//! that once crashed stays a test.
//!
//! Each target takes raw bytes and panics only when an invariant breaks (a refusal is a fine outcome); it returns
//! whether the input got through every check to the invariants (true) or was refused on the way (false).

use std::path::Path;

use prost::Message;
use vsn_artifacts::checkpoint;
use vsn_common::config::{RunConfig, TrainingConfig};
use vsn_common::model::PARAMETER_COUNT;
use vsn_common::{ScenarioConfig, replay};
use vsn_learner::server::PushLimits;
use vsn_learner::server::validate::{StatsBounds, validate};
use vsn_proto::codec;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::{Codec, GradientPush};

/// A fuzz target: true when the input got through every check to the invariants.
pub type Target = fn(&[u8]) -> bool;

/// The fuzz targets by name: the names of `fuzz/fuzz_targets/*.rs` and of the folders of `fuzz/corpus/`.
pub const TARGETS: [(&str, Target); 5] =
    [("codecs", codecs), ("push", push), ("config", config), ("mot", mot), ("checkpoint", checkpoint_bytes)];

/// The gradient and weight codecs: the first byte picks the codec (any `i32`, known or not), the next two the
/// number of values; a payload that decodes holds exactly that many finite values, and encoding them again gives
/// bytes that decode to the same values (bit for bit in f32; bfloat16 values are bfloat16 already).
pub fn codecs(data: &[u8]) -> bool {
    let [selector, a, b, payload @ ..] = data else { return false };
    let codec = i32::from(*selector) - 1; // -1, 0 (unset), 1, 2, 3, … 254
    let expected = usize::from(u16::from_le_bytes([*a, *b]) % 1024);
    let Ok(values) = codec::decode(payload, codec, expected) else { return false };
    assert_eq!(values.len(), expected);
    assert!(values.iter().all(|v| v.is_finite()));
    let codec = Codec::try_from(codec).expect("a codec that decoded is known");
    let again = codec::decode(&codec::encode(&values, codec), codec as i32, expected).expect("encoded values decode");
    assert_eq!(
        again.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        values.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    true
}

/// A `GradientPush` off the wire through the learner's validation (fingerprint, lineage, codec, length, finite
/// values, norm limit, version, statistics, push identity). A short gradient is tiled to the model's length, so
/// that the fuzzer's bytes reach the value checks. An accepted push holds exactly the model's number of finite
/// values, a finite norm within the limit, a version the learner has, and statistics within the bounds.
pub fn push(data: &[u8]) -> bool {
    let Ok(mut push) = GradientPush::decode(data) else { return false };
    let codec = push.fingerprint.as_ref().map_or(0, |f| f.codec);
    let width = Codec::try_from(codec).ok().and_then(codec::width);
    if let Some(width) = width
        && !push.gradient.is_empty()
        && push.gradient.len() < PARAMETER_COUNT * width
    {
        push.gradient = push.gradient.iter().copied().cycle().take(PARAMETER_COUNT * width).collect::<Vec<u8>>().into();
    }
    let expected = Codec::try_from(codec).ok().filter(|c| *c != Codec::Unspecified).unwrap_or(Codec::Bf16Le);
    let limits = PushLimits::default();
    let bounds = StatsBounds::for_run(&RunConfig::default());
    let current = 5;
    let Ok(accepted) = validate(push, &fingerprint(expected), &limits, &bounds, b"lineage", current) else {
        return false;
    };
    assert_eq!(accepted.gradient.len(), PARAMETER_COUNT);
    assert!(accepted.gradient.iter().all(|v| v.is_finite()));
    assert!(accepted.norm.is_finite() && accepted.norm <= limits.refuse_norm_above, "norm {}", accepted.norm);
    assert!(accepted.base_version <= current);
    if accepted.relayed.is_empty() {
        assert!(bounds.check(&accepted.stats).is_ok());
    }
    // A relay's sum: every member as an actor's own push would be, and no longer than their clipped norms (with the
    // slack of the relay's arithmetic and its codec's rounding).
    assert!(accepted.relayed.len() <= vsn_learner::server::validate::MAX_RELAYED_GRADIENTS);
    let mut clipped = 0.0;
    for member in &accepted.relayed {
        assert!(bounds.check(&member.stats).is_ok());
        assert!(member.base_version <= current && member.norm <= limits.refuse_norm_above);
        clipped += member.norm.min(bounds.max_grad_norm);
    }
    let slack = vsn_learner::server::validate::sum_slack(accepted.relayed.len(), codec);
    assert!(accepted.relayed.is_empty() || accepted.norm <= clipped * (1.0 + slack) + 1e-6);
    true
}

/// The run config, the scenario and the training settings as TOML, as `--config`, `--scenario` and the actor's
/// registration read them: what parses is valid, and written out and read again it is the same config.
pub fn config(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    let mut parsed = false;
    if let Ok(run) = RunConfig::from_toml_str(text) {
        run.validate().expect("a parsed run config is valid");
        assert_eq!(RunConfig::from_toml_str(&run.to_toml_string()).expect("written config parses"), run);
        parsed = true;
    }
    if let Ok(scenario) = ScenarioConfig::from_toml_str(text) {
        assert_eq!(
            ScenarioConfig::from_toml_str(&scenario.to_toml_string()).expect("written scenario parses"),
            scenario
        );
        parsed = true;
    }
    if let Ok(training) = TrainingConfig::from_toml_str(text) {
        let written = toml::to_string(&training).expect("training settings serialise");
        assert_eq!(TrainingConfig::from_toml_str(&written).expect("written settings parse"), training);
        parsed = true;
    }
    parsed
}

/// MOTChallenge tracker output as `learner replay` reads it: the first two bytes are the frame's width and height
/// in tens of pixels and the third the largest gap, the rest the text. Parsed detections have positive boxes and
/// frames from 1; tracks start with a box, and their entry ticks fall within the replay.
pub fn mot(data: &[u8]) -> bool {
    let [w, h, gap, text @ ..] = data else { return false };
    let Ok(text) = std::str::from_utf8(text) else { return false };
    let Ok(detections) = replay::parse_mot(text) else { return false };
    assert!(detections.iter().all(|d| d.frame >= 1 && d.width > 0.0 && d.height > 0.0));
    let (width, height) = (f64::from(*w) * 10.0, f64::from(*h) * 10.0);
    let Ok(tracks) = replay::build_tracks(&detections, width, height, u32::from(*gap)) else { return false };
    assert_eq!(tracks.entry_ticks.len(), tracks.tracks.len());
    for (entry, track) in tracks.entry_ticks.iter().zip(&tracks.tracks) {
        assert!(track.boxes.first().is_some_and(Option::is_some), "a track starts with a box");
        assert!(*entry < tracks.ticks, "entry tick {entry} beyond the replay's {} ticks", tracks.ticks);
    }
    assert!(tracks.median_side.is_finite() && tracks.median_side > 0.0);
    true
}

/// The checkpoint layout the fuzz target reads: the model's tensor names with every dimension at most 2, so a
/// whole valid file is a few kilobytes (the model's is 1.4 MB, beyond what a fuzzer mutates) and the same
/// decoder ([`checkpoint::decode_with`]) is driven past every check.
pub fn small_layout() -> checkpoint::Layout {
    let model = checkpoint::Layout::model();
    let tensors = model.tensors.into_iter().map(|(name, shape)| (name, shape.iter().map(|d| *d.min(&2)).collect()));
    checkpoint::Layout {
        architecture: "fuzz: the model's tensors, each dimension at most 2".into(),
        tensors: tensors.collect(),
    }
}

/// A checkpoint file from arbitrary bytes (safetensors header, metadata, CRC, shapes, values) of the
/// [`small_layout`]: what loads has the layout's size and finite parameters, and written again it loads to the
/// same checkpoint. The model's layout refuses it (another architecture).
pub fn checkpoint_bytes(data: &[u8]) -> bool {
    let layout = small_layout();
    let Ok(loaded) = checkpoint::decode_with(data, Path::new("fuzz-input"), &layout) else { return false };
    assert_eq!(loaded.params.len(), layout.count());
    assert!(loaded.params.iter().all(|v| v.is_finite()));
    let written = checkpoint::encode_with(&loaded, &layout);
    let again = checkpoint::decode_with(&written, Path::new("re-encoded"), &layout).expect("re-encoded loads");
    assert_eq!(again, loaded);
    assert!(checkpoint::decode(data, Path::new("fuzz-input")).is_err(), "the model's layout refuses another's");
    true
}

/// Small valid or nearly valid inputs for each target, to start a corpus from: real configs, a real tracker
/// excerpt, a push of each codec, and safetensors files with the checkpoint's metadata but tiny tensors (a full
/// checkpoint is megabytes).
pub fn seeds() -> Vec<(&'static str, Vec<u8>)> {
    let mut seeds = Vec::new();
    for codec in [Codec::F32Le, Codec::Bf16Le] {
        let values = [0.5f32, -1.25, 3.0e-3];
        let mut bytes = vec![codec as u8 + 1, 3, 0];
        bytes.extend(codec::encode(&values, codec));
        seeds.push(("codecs", bytes));
        let push = GradientPush {
            actor_id: "actor-0".into(),
            fingerprint: Some(fingerprint(codec)),
            base_version: 3,
            gradient: codec::encode(&values, codec).into(),
            stats: Some(vsn_proto::v1::RolloutStats {
                agent_steps: 20,
                episodes: 1,
                captured: 2,
                appeared: 4,
                entropy: 1.2,
                ..Default::default()
            }),
            reply_with_weights: true,
            id: Some(vsn_proto::v1::PushId { session: b"session".to_vec().into(), sequence: 9 }),
            lineage: b"lineage".to_vec().into(),
            relayed: None,
        };
        seeds.push(("push", push.encode_to_vec()));
        // A relay's sum of two gradients, each of the norm it claims.
        let member = |actor: &str, sequence| vsn_proto::v1::RelayedGradient {
            actor_id: actor.into(),
            base_version: 2,
            stats: push.stats,
            norm: 3.0,
            id: Some(vsn_proto::v1::PushId { session: b"actor".to_vec().into(), sequence }),
        };
        // Values small enough that the whole vector the target makes of them is shorter than the members' norms.
        let small = [1.0e-3f32, -1.0e-3, 2.0e-3];
        let sum = GradientPush {
            relayed: Some(vsn_proto::v1::RelayedSum { members: vec![member("actor-0", 1), member("actor-1", 2)] }),
            stats: None,
            gradient: codec::encode(&small, codec).into(),
            ..push.clone()
        };
        seeds.push(("push", sum.encode_to_vec()));
    }
    seeds.push(("config", RunConfig::default().to_toml_string().into_bytes()));
    seeds.push(("config", b"[scenario.sensors]\ncount = [1, 2]\n[training]\nt_max = 5\n".to_vec()));
    let mut mot = vec![64, 48, 5];
    mot.extend_from_slice(
        b"1,1,100,50,40,120,1,-1,-1,-1\n2,1,104,51,40,120,1,-1,-1,-1\n2,2,300,90,35,100,0.9,-1,-1,-1\n",
    );
    seeds.push(("mot", mot));
    let mut mot = vec![48, 64, 0];
    mot.extend_from_slice(b"# frame,id,x,y,w,h\n3,7,-20,10,50,90\n\n1,7,0,12,50,90,0.8\n9,7,600,5,30,80\n");
    seeds.push(("mot", mot));
    // Whole checkpoints of the small layout, one of each optimizer.
    let layout = small_layout();
    let params: Vec<f32> = (0..layout.count()).map(|i| (i as f32 * 0.37).sin()).collect();
    for kind in [vsn_common::config::OptimizerKind::Rmsprop, vsn_common::config::OptimizerKind::Adam] {
        let optimizer = vsn_common::optim::OptimizerState::new(kind, layout.count());
        let state =
            checkpoint::Checkpoint { version: 12, updates: 40, schedule: 40.0, params: params.clone(), optimizer };
        seeds.push(("checkpoint", checkpoint::encode_with(&state, &layout)));
    }
    seeds
}

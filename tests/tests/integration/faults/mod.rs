//! Training that survives faults, with real processes: `processes` (a killed actor or learner, a cut or slow
//! link, a reply lost), `disk` (bad checkpoints, a used run dir, a full or hung disk), `hostile` (malformed,
//! huge, foreign and flooding messages). This module holds what they share.

use std::time::Duration;

use nix::sys::signal::Signal;
use tonic::Code;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GradientPush};
use vsn_tests::{
    CurrentWeights, CutProxy, DelayProxy, LearnerProcess, current_weights, gradient_push, hash, metric, runtime,
    signal, small_run_config, start_actor, wait_until, wait_with_timeout,
};

mod disk;
mod hostile;
mod processes;

pub(super) const MINUTE: Duration = Duration::from_secs(60);

/// The number after `key` in a log line, e.g. `applied=` in `actor stopped applied=3 dropped=1`.
pub(super) fn field(text: &str, key: &str) -> u64 {
    let value = text.rsplit(key).next().and_then(|v| v.split_whitespace().next());
    value.and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("no {key} number in {text}"))
}

pub(super) fn still_running(child: &mut std::process::Child) -> bool {
    child.try_wait().unwrap().is_none()
}

pub(super) fn actor_log(child: &mut std::process::Child) -> String {
    let mut text = String::new();
    if let Some(stderr) = child.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(stderr, &mut text);
    }
    text
}

/// Pushes `count` small gradients, each from the version the last reply gave; returns the final version.
pub(super) fn push_updates(learner: &LearnerProcess, count: usize) -> u64 {
    let mut version = learner.status().version;
    runtime().block_on(async {
        let mut client = learner.client().await;
        let gradient = codec::encode(&vec![1e-4; PARAMETER_COUNT], Codec::F32Le);
        for _ in 0..count {
            let reply = client.push_gradients(gradient_push("test", version, gradient.clone())).await.unwrap();
            version = reply.into_inner().version;
        }
        version
    })
}

//! Who may say what, against real processes: the forged relayed sum of issue 47 (one push, 1,024 made-up
//! members) changes nothing on a learner as shipped, with or without a token, and from a relay credential it is
//! refused member by member, since none of them registered through it.

use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use vsn_common::model::PARAMETER_COUNT;
use vsn_proto::codec;
use vsn_proto::transport::AuthToken;
use vsn_proto::v1::learner_client::LearnerClient;
use vsn_proto::v1::{Codec, GetWeightsRequest, GradientPush, PushId, RelayedGradient, RelayedSum, RolloutStats};
use vsn_tests::{LearnerProcess, RELAY_TOKEN, gradient_push, metric, runtime};

/// A client of `uri` carrying `token`.
async fn client(uri: &str, token: Option<&str>) -> LearnerClient<InterceptedService<Channel, AuthToken>> {
    let channel = tonic::transport::Endpoint::from_shared(uri.to_owned()).unwrap().connect().await.unwrap();
    LearnerClient::with_interceptor(channel, AuthToken::new(token).unwrap())
        .max_decoding_message_size(vsn_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(vsn_proto::MAX_MESSAGE_BYTES)
}

/// One push: a zero gradient and `members` actors that do not exist, each claiming 20,480 agent steps and
/// norm 1.0.
fn forged_sum(members: usize) -> GradientPush {
    let members = (0..members)
        .map(|n| RelayedGradient {
            actor_id: format!("ghost-{n}"),
            base_version: 0,
            stats: Some(RolloutStats { agent_steps: 20_480, ..Default::default() }),
            norm: 1.0,
            id: Some(PushId { session: format!("ghost-{n}").into_bytes().into(), sequence: 1 }),
        })
        .collect();
    GradientPush {
        relayed: Some(RelayedSum { members }),
        stats: None,
        ..gradient_push("forger", 0, codec::encode(&vec![0.0; PARAMETER_COUNT], Codec::F32Le))
    }
}

/// Gradients received, agent steps, version and the schedule's position, as the learner tells any client.
async fn counts(client: &mut LearnerClient<InterceptedService<Channel, AuthToken>>) -> (u64, u64, u64, Option<f64>) {
    let status = client.status(vsn_proto::v1::StatusRequest {}).await.unwrap().into_inner();
    let weights = client.get_weights(GetWeightsRequest::default()).await.unwrap().into_inner().weights.unwrap();
    (status.pushes_received, status.agent_steps, status.version, weights.schedule)
}

#[test]
fn a_forged_sum_of_a_thousand_members_changes_nothing_on_a_learner_as_shipped_with_or_without_a_token() {
    for token in [None, Some("the-actors-token")] {
        let dir = tempfile::tempdir().unwrap();
        let token_file = dir.path().join("token");
        std::fs::write(&token_file, token.unwrap_or_default()).unwrap();
        let mut args = vec!["--metrics", "127.0.0.1:0"];
        if token.is_some() {
            args.extend(["--token-file", token_file.to_str().unwrap()]);
        }
        let learner = LearnerProcess::start_shipped(&dir.path().join("run"), &args);
        runtime().block_on(async {
            let mut forger = client(&learner.uri(), token).await;
            assert_eq!(counts(&mut forger).await, (0, 0, 0, Some(0.0)));
            for members in [1024, 4] {
                let refused = forger.push_gradients(forged_sum(members)).await.unwrap_err();
                assert_eq!(refused.code(), Code::PermissionDenied, "{refused:?}");
                assert!(refused.message().contains("relay credential"), "{refused:?}");
            }
            assert_eq!(counts(&mut forger).await, (0, 0, 0, Some(0.0)), "{}", learner.log_text());
        });
        let refusals = metric(&learner.scrape(), "vsn_learner_rejected_total{reason=\"relay_role\"}");
        assert_eq!(refusals, Some(2.0), "token {token:?}");
        let log = learner.log_text();
        let said = log.matches("relayed sum refused: the client holds no relay credential").count();
        assert_eq!(said, 1, "logged once for the client:\n{log}");
    }
}

#[test]
fn a_forged_sum_from_a_relay_credential_is_refused_for_members_never_registered_through_it() {
    let dir = tempfile::tempdir().unwrap();
    let learner = LearnerProcess::start(&dir.path().join("run"), &["--metrics", "127.0.0.1:0"]);
    runtime().block_on(async {
        let mut relay = client(&learner.uri(), Some(RELAY_TOKEN)).await;
        let reply = relay.push_gradients(forged_sum(1024)).await.unwrap().into_inner();
        assert!(!reply.applied);
        assert_eq!(reply.conflicts.len(), 1024);
        assert!(
            reply.conflicts.iter().all(|c| c.refused.as_ref().is_some_and(|r| r.code == Code::PermissionDenied as i32)),
            "{:?}",
            reply.conflicts.first()
        );
        assert_eq!(counts(&mut relay).await, (0, 0, 0, Some(0.0)), "{}", learner.log_text());
    });
    let refusals = metric(&learner.scrape(), "vsn_learner_rejected_total{reason=\"not_registered\"}");
    assert_eq!(refusals, Some(1024.0));
}

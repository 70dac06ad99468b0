//! The worker's tests: rollouts, updates against autodiff, weights in and out.

use super::*;
use crate::observe::EntityVector;

/// 3 environments, 6 steps, and a loss of the policy terms alone: no entropy or value term, no dropout, so the
/// policy that acted is the one differentiated.
fn policy_terms_alone() -> TrainingConfig {
    TrainingConfig {
        envs_per_actor: 3,
        t_max: 6,
        entropy_beta: 0.0,
        value_coef: 0.0,
        loss_dropout: 0.0,
        ..TrainingConfig::default()
    }
}

/// What a fresh policy from `make` does for every sensor of each environment in the state before the worker's
/// next rollout, by environment.
fn first_step_actions(worker: &A3cWorker, make: impl Fn() -> Box<dyn Policy>) -> Vec<Vec<i32>> {
    worker
        .envs
        .iter()
        .map(|env| {
            let mut policy = make();
            policy.begin_episode(&env.episode, 0);
            let mut actions = vec![Action::Stay; env.episode.sensors().len()];
            policy.act(&env.episode, &mut actions);
            actions.into_iter().map(|a| a.index() as i32).collect()
        })
        .collect()
}

/// What a fresh teacher from `make` does for each environment's main sensor in the state before the worker's next
/// rollout: that rollout's first-step labels when `make` gives the worker's teacher.
fn first_step_labels(worker: &A3cWorker, make: impl Fn() -> Box<dyn Policy>) -> Vec<i32> {
    let actions = first_step_actions(worker, make);
    worker.envs.iter().zip(actions).map(|(env, actions)| actions[env.main]).collect()
}

/// The loss of `worker`'s stored rollout on logits and values of the test's own: the logits, a leaf of the loss,
/// varied so that the probabilities differ from one transition to the next; the values constants (tests that use
/// it give the value term no weight). Gives the logits, the values, the loss and its gradient by the logits.
fn loss_on_test_logits(worker: &A3cWorker, returns: &[f32]) -> (Vec<f32>, Vec<f32>, f64, Vec<f32>) {
    let n = worker.rollout.len();
    let raw: Vec<f32> = (0..n * 5).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.3).collect();
    let logits = Tensor::<2>::from_data(TensorData::new(raw.clone(), [n, 5]), &worker.device).require_grad();
    let estimates: Vec<f32> = (0..n).map(|i| 0.05 * i as f32).collect();
    let values = Tensor::<1>::from_data(TensorData::new(estimates.clone(), [n]), &worker.device);
    let (loss, _, _) = worker.loss(logits.clone(), values, &estimates, returns);
    let value = f64::from(loss.clone().into_scalar::<f32>());
    let gradients = loss.backward();
    let got = logits.grad(&gradients).unwrap().try_into_vec_as::<f32>().unwrap();
    (raw, estimates, value, got)
}

mod rollouts {
    use super::*;
    use crate::config::Span;

    fn small_scenario() -> ScenarioConfig {
        let mut scenario = ScenarioConfig::default();
        scenario.sensors.count = Span::new(1, 3);
        scenario.objects.count = Span::new(1, 8);
        scenario.episode.agent_steps = Span::new(5, 12);
        scenario
    }

    #[test]
    fn rollout_gives_a_finite_gradient_of_the_model_size() {
        let training = TrainingConfig { envs_per_actor: 3, t_max: 6, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(small_scenario(), training, 5);
        let result = worker.rollout();
        assert_eq!(result.gradient.len(), crate::model::PARAMETER_COUNT);
        assert!(result.gradient.iter().all(|g| g.is_finite()));
        assert!(result.gradient.iter().any(|&g| g != 0.0));
        assert_eq!(result.stats.agent_steps, 18);
        assert!(result.stats.entropy > 1.0 && result.stats.entropy <= (5f64).ln() + 1e-6, "{:?}", result.stats);
        assert!(result.stats.live_g_fraction > 0.0);
        let explained = result.stats.explained_variance;
        assert!(explained.is_finite() && explained <= 1.0, "{:?}", result.stats);
    }

    #[test]
    fn advantages_standardise_and_explained_variance_scores_the_values() {
        let returns = [1.0f32, 2.0, 3.0, 6.0];
        let standardised = standardised_advantages(&returns, &[0.5; 4]);
        let (mean, variance) = mean_and_variance(standardised.iter().map(|&a| f64::from(a)));
        assert!(mean.abs() < 1e-6 && (variance - 1.0).abs() < 1e-5, "{standardised:?}");
        assert!(standardised.windows(2).all(|w| w[0] < w[1]), "the order is kept: {standardised:?}");
        assert_eq!(standardised_advantages(&[2.0; 3], &[1.0; 3]), [0.0; 3], "equal advantages: all 0");
        assert_eq!(explained_variance(&returns, &returns), 1.0);
        assert_eq!(explained_variance(&returns, &[3.0; 4]), 0.0, "the returns' mean explains nothing");
        assert!(explained_variance(&returns, &[6.0, 3.0, 2.0, 1.0]) < 0.0, "worse than the mean");
        assert_eq!(explained_variance(&[1.0; 4], &[0.0; 4]), 0.0, "returns that do not vary");
    }

    #[test]
    fn normalising_the_advantages_changes_the_gradient_of_the_same_rollout() {
        // The policy term alone, so the two gradients differ only by the advantages they weight.
        let mut worker = A3cWorker::new(small_scenario(), policy_terms_alone(), 31);
        worker.act(&mut RolloutStats::default(), crate::config::LossPhase::Reinforcement);
        let returns = worker.returns();
        let plain = worker.gradient(&returns, &mut RolloutStats::default());
        worker.training.normalise_advantages = true;
        let normalised = worker.gradient(&returns, &mut RolloutStats::default());
        assert!(normalised.iter().all(|g| g.is_finite()));
        assert!(normalised.iter().any(|&g| g != 0.0));
        assert_ne!(plain, normalised);
    }

    #[test]
    fn the_counterfactual_baseline_is_the_policys_mean_over_the_sensors_actions_of_reward_and_next_value() {
        use crate::config::{Baseline, Credit, LossPhase};
        for credit in [Credit::Sensor, Credit::Team, Credit::Difference] {
            // Every sensor trained and one step a rollout: the rollout holds the step's joint action.
            let training = TrainingConfig {
                envs_per_actor: 3,
                t_max: 1,
                train_all_sensors: true,
                credit,
                baseline: Baseline::Counterfactual,
                gamma: 0.9,
                ..TrainingConfig::default()
            };
            let mut worker = A3cWorker::new(small_scenario(), training, 7);
            let mut scratch = Default::default();
            let (mut checked, mut ended, mut differing) = (0, 0, 0);
            for _ in 0..80 {
                let before: Vec<(Episode, ObservationHistory)> =
                    worker.envs.iter().map(|env| (env.episode.clone(), env.history.clone())).collect();
                worker.act(&mut RolloutStats::default(), LossPhase::Reinforcement);
                assert_eq!(worker.rollout.baselines.len(), worker.rollout.len());
                let mut t = 0;
                for (episode, history) in &before {
                    let sensors = episode.sensors().len();
                    let taken = &worker.rollout.actions[t..t + sensors];
                    let joint: Vec<Action> = taken.iter().map(|&a| Action::from_index(a as usize).unwrap()).collect();
                    let mut batch = RelationBatch::new();
                    batch.push_environment(episode, history, 0..sensors);
                    let device = &worker.inference_device;
                    let (policy, _) =
                        action_probabilities(&worker.inference, &worker.weights, &batch, &mut scratch, device);
                    for s in 0..sensors {
                        let mut next = RelationBatch::new();
                        let mut outcomes = Vec::new();
                        for action in Action::ALL {
                            let mut episode = episode.clone();
                            let mut actions = joint.clone();
                            actions[s] = action;
                            let team = episode.step(&actions);
                            let reward = match credit {
                                Credit::Team => team,
                                Credit::Sensor => episode.sensor_rewards()[s],
                                Credit::Difference => episode.difference_rewards()[s],
                            } as f32;
                            let mut history = history.clone();
                            history.record(&episode);
                            next.push_environment(&episode, &history, [s]);
                            outcomes.push((reward, episode.is_done()));
                        }
                        let (_, values) =
                            action_probabilities(&worker.inference, &worker.weights, &next, &mut scratch, device);
                        let mut expected = 0.0;
                        for (a, &(reward, done)) in outcomes.iter().enumerate() {
                            let value = if done { 0.0 } else { values[a] };
                            expected += policy[s * Action::COUNT + a] * (reward + 0.9 * value);
                        }
                        let got = worker.rollout.baselines[t + s];
                        assert!(
                            (got - expected).abs() <= 1e-5 * (1.0 + expected.abs()),
                            "sensor {s}: {got} against {expected}"
                        );
                        // The taken action's re-run is the step that happened.
                        let (reward, done) = outcomes[joint[s].index()];
                        assert_eq!((reward, done), (worker.rollout.rewards[t + s], worker.rollout.dones[t + s]));
                        checked += 1;
                        ended += usize::from(done);
                        differing += usize::from(outcomes.iter().any(|o| o.0 != outcomes[0].0));
                    }
                    t += sensors;
                }
                assert_eq!(t, worker.rollout.len());
            }
            // Not vacuous: episodes ended under the re-runs and actions changed rewards.
            assert!(checked > 300 && ended > 30 && differing > 15, "{credit:?}: {checked} {ended} {differing}");
        }
    }

    #[test]
    fn the_counterfactual_baseline_is_what_the_policy_gradient_subtracts() {
        use crate::config::{Baseline, LossPhase};
        let training = TrainingConfig { baseline: Baseline::Counterfactual, ..policy_terms_alone() };
        let mut worker = A3cWorker::new(small_scenario(), training, 31);
        worker.act(&mut RolloutStats::default(), LossPhase::Reinforcement);
        let returns = worker.returns();
        let counterfactual = worker.gradient(&returns, &mut RolloutStats::default());
        assert!(counterfactual.iter().all(|g| g.is_finite()) && counterfactual.iter().any(|&g| g != 0.0));
        // The returns themselves as baselines: no advantage, no policy gradient (the loss has nothing else).
        worker.rollout.baselines = returns.clone();
        assert!(worker.gradient(&returns, &mut RolloutStats::default()).iter().all(|&g| g == 0.0));
        worker.rollout.counterfactual = false;
        let value = worker.gradient(&returns, &mut RolloutStats::default());
        assert_ne!(counterfactual, value);
        // Pure imitation has no baseline to compute.
        worker.act(&mut RolloutStats::default(), LossPhase::Imitation);
        assert!(!worker.rollout.counterfactual && worker.rollout.baselines.is_empty());
    }

    #[test]
    fn acting_on_an_observations_entities_is_acting_on_the_episode() {
        let weights = crate::model::RelationalNet::new(&Device::flex()).to_flat();
        let mut on_episode = NetworkPolicy::new(&weights, true).unwrap();
        let mut on_entities = NetworkPolicy::new(&weights, true).unwrap();
        let mut episode = Episode::new(&small_scenario(), 4);
        let mut history = ObservationHistory::new(&episode);
        on_episode.begin_episode(&episode, 0);
        let mut actions = vec![Action::Stay; episode.sensors().len()];
        for _ in 0..4 {
            on_episode.act(&episode, &mut actions);
            let sensors = episode.sensors().len();
            let entities: Vec<EntityVector> = (0..sensors)
                .map(|i| *history.sensor(i))
                .chain(episode.visible_objects().map(|o| *history.object(o.id)))
                .collect();
            for (s, action) in actions.iter().enumerate() {
                assert_eq!(on_entities.act_on_entities(&entities, sensors, s).0, *action, "sensor {s}");
            }
            episode.step(&actions);
            history.record(&episode);
        }
    }

    #[test]
    fn returns_discount_within_episodes_only() {
        let training = TrainingConfig { envs_per_actor: 1, t_max: 3, gamma: 0.5, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(small_scenario(), training, 1);
        worker.rollout.clear();
        // One trajectory: rewards 1, 2 (episode ends), then 4 in the next episode of the same slot.
        for (reward, done) in [(1.0, false), (2.0, true), (4.0, false)] {
            worker.rollout.rewards.push(reward);
            worker.rollout.dones.push(done);
            worker.rollout.keys.push(0);
            worker.rollout.actions.push(0);
        }
        let returns = worker.returns();
        // The last transition bootstraps from V of the current state; the first two do not see it.
        assert_eq!(returns[1], 2.0);
        assert_eq!(returns[0], 1.0 + 0.5 * 2.0);
        let bootstrap = worker.bootstrap_values()[0];
        assert!((returns[2] - (4.0 + 0.5 * bootstrap)).abs() < 1e-6, "{returns:?} with V = {bootstrap}");
    }
}

mod update_tests {
    use super::*;
    use crate::config::{KickstartWeighting, LossPhase, Span};
    use crate::model::RelationInput;

    impl A3cWorker {
        /// g run again on the stored rows under autodiff: the segment sums of every stored transition.
        fn rerun_sums(&self) -> Tensor<2> {
            let sums = self
                .rollout
                .steps
                .iter()
                .map(|step| {
                    let input = RelationInput::new(&step.features, &step.row_segments, step.segments, &self.device);
                    self.model.relation_sums(&input, None).1
                })
                .collect();
            Tensor::cat(sums, 0)
        }

        /// The update as it was before activations were kept: g run again on the stored rows under autodiff.
        fn gradient_by_rerun(&mut self, returns: &[f32]) -> Vec<f32> {
            let mask = self.dropout_mask(self.rollout.len());
            let (logits, values) = self.model.heads_masked(self.rerun_sums(), mask);
            let estimates = values.clone().inner().try_into_vec_as::<f32>().unwrap();
            let (loss, _, _) = self.loss(logits, values, &estimates, returns);
            self.model.flat_gradients(&loss.backward())
        }

        /// The mean negative log-likelihood of the greedy rule's actions under the current weights, on the stored
        /// rows.
        fn imitation_nll(&self) -> f32 {
            let (logits, _) = self.model.heads(self.rerun_sums());
            let n = self.rollout.len();
            let labels = Tensor::<1, Int>::from_data(TensorData::new(self.rollout.labels.clone(), [n]), &self.device);
            let chosen = log_softmax(logits, 1).gather(1, labels.unsqueeze_dim::<2>(1));
            chosen.mean().neg().into_scalar::<f32>()
        }
    }

    #[test]
    fn the_update_from_kept_activations_equals_a_rerun_under_autodiff() {
        let mut scenario = ScenarioConfig::default();
        scenario.sensors.count = Span::new(1, 4);
        scenario.objects.count = Span::new(0, 10);
        scenario.episode.agent_steps = Span::new(4, 9);
        let phases = [
            (false, LossPhase::Reinforcement, false),
            (true, LossPhase::Reinforcement, false),
            (false, LossPhase::Reinforcement, true),
            (false, LossPhase::Imitation, false),
            (false, LossPhase::Kickstart(0.5), false),
            (true, LossPhase::Kickstart(0.5), true),
        ];
        for (train_all_sensors, phase, normalise_advantages) in phases {
            // The second kickstarting case weights by agreement.
            let kickstart_weighting =
                if train_all_sensors { KickstartWeighting::Agreement } else { KickstartWeighting::Uniform };
            let training = TrainingConfig {
                envs_per_actor: 4,
                t_max: 6,
                train_all_sensors,
                kickstart_weighting,
                normalise_advantages,
                ..TrainingConfig::default()
            };
            let mut worker = A3cWorker::new(scenario.clone(), training, 17);
            let mut stats = RolloutStats::default();
            worker.act(&mut stats, phase);
            // The entropy weight `rollout_for` gives a run without an entropy schedule.
            worker.rollout.entropy_beta = worker.training.entropy_beta;
            let returns = worker.returns();
            // The same dropout mask in both: the worker's generator drawn from the same state again.
            let drawn = worker.dropout.1.clone();
            let got = worker.gradient(&returns, &mut stats);
            worker.dropout.1 = drawn;
            let expected = worker.gradient_by_rerun(&returns);
            let scale = expected.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            assert!(scale > 0.0);
            let worst = expected.iter().zip(&got).map(|(e, g)| (e - g).abs()).fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-5 * scale,
                "train_all_sensors {train_all_sensors}, {phase:?}: largest difference {worst} against \
                 largest gradient {scale}"
            );
        }
    }

    #[test]
    fn imitation_trains_towards_the_greedy_rule_until_its_last_update() {
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        // The policy term alone, so that a small step along the gradient must make the labels likelier.
        let training = TrainingConfig {
            envs_per_actor: 4,
            t_max: 8,
            imitation_updates: 10,
            kickstart_weight: 0.0,
            entropy_beta: 0.0,
            value_coef: 0.0,
            loss_dropout: 0.0,
            ..TrainingConfig::default()
        };
        let mut worker = A3cWorker::new(scenario, training, 23);
        let gradient = worker.rollout_for(9.0).gradient;
        assert_eq!(worker.rollout.phase, LossPhase::Imitation);
        assert_eq!(worker.rollout.labels.len(), worker.rollout.len());
        assert!(worker.rollout.labels.iter().all(|l| (0..Action::COUNT as i32).contains(l)));
        // The policy acts, so its sampled actions are not the labels.
        assert!(worker.rollout.labels.iter().zip(&worker.rollout.actions).any(|(l, a)| l != a));
        let before = worker.imitation_nll();
        let norm = gradient.iter().map(|g| g * g).sum::<f32>().sqrt();
        assert!(norm > 0.0);
        let stepped: Vec<f32> = worker.weights().iter().zip(&gradient).map(|(w, g)| w - 0.01 * g / norm).collect();
        let model = std::mem::replace(&mut worker.model, RelationalNet::new(&worker.device));
        worker.model = model.with_flat(&stepped).unwrap();
        let after = worker.imitation_nll();
        assert!(after < before, "the greedy rule's actions got no likelier: {before} → {after}");

        worker.rollout_for(10.0);
        assert_eq!(worker.rollout.phase, LossPhase::Reinforcement, "version 10 is past the 10 imitation updates");
        assert!(worker.rollout.labels.is_empty());
    }

    #[test]
    fn the_oracle_teacher_labels_a_step_with_what_the_oracle_does_in_that_state() {
        use crate::oracle::Oracle;
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        let training = TrainingConfig {
            envs_per_actor: 2,
            imitation_updates: 10,
            imitation_teacher: crate::config::Teacher::Oracle,
            ..TrainingConfig::default()
        };
        let mut worker = A3cWorker::new(scenario.clone(), training, 11);
        // What an oracle of its own does in each environment's state before the rollout: the first step's labels.
        let expected = first_step_labels(&worker, || Box::new(Oracle::default()));
        let mut stats = RolloutStats::default();
        worker.act(&mut stats, LossPhase::Imitation);
        assert_eq!(worker.rollout.labels.len(), worker.rollout.len());
        // Transitions are stored step by step, environment by environment, one main sensor each.
        assert_eq!(&worker.rollout.labels[..expected.len()], &expected[..]);
        assert!(worker.envs.iter().all(|env| env.teacher.is_some()), "each episode read its future once");
        // The oracle is not the greedy rule: over a rollout their labels differ somewhere.
        let oracle_labels = worker.rollout.labels.clone();
        let mut greedy =
            A3cWorker::new(scenario, TrainingConfig { envs_per_actor: 2, ..TrainingConfig::default() }, 11);
        greedy.act(&mut RolloutStats::default(), LossPhase::Imitation);
        assert_ne!(oracle_labels, greedy.rollout.labels, "the same seed, another teacher");
    }

    #[test]
    fn each_teachers_labels_are_its_own_where_the_teachers_disagree() {
        use crate::config::Teacher;
        use crate::oracle::{MixedTeacher, Oracle};
        use crate::planner::Planner;
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        // The first step's labels of each worker seed under each teacher, beside what the three teachers do in
        // those states: the worker's labels must be its teacher's wherever the teachers disagree, and the seeds
        // must hold states where they do (else the test could not tell them apart).
        let (mut mixed_not_oracle, mut mixed_not_planner, mut planner_not_oracle) = (0, 0, 0);
        for seed in 1..=16 {
            let mut labels = Vec::new();
            let mut truth = Vec::new();
            for teacher in [Teacher::Oracle, Teacher::Planner, Teacher::Mixed] {
                let training = TrainingConfig {
                    envs_per_actor: 3,
                    imitation_updates: 10,
                    imitation_teacher: teacher,
                    ..TrainingConfig::default()
                };
                let mut worker = A3cWorker::new(scenario.clone(), training, seed);
                if truth.is_empty() {
                    truth = vec![
                        first_step_labels(&worker, || Box::new(Oracle::default())),
                        first_step_labels(&worker, || Box::new(Planner::default())),
                        first_step_labels(&worker, || Box::new(MixedTeacher::default())),
                    ];
                }
                worker.act(&mut RolloutStats::default(), LossPhase::Imitation);
                labels.push(worker.rollout.labels[..truth[0].len()].to_vec());
            }
            let [oracle, planner, mixed] = [&truth[0], &truth[1], &truth[2]];
            assert_eq!((&labels[0], &labels[1], &labels[2]), (oracle, planner, mixed), "seed {seed}");
            for e in 0..oracle.len() {
                mixed_not_oracle += usize::from(mixed[e] != oracle[e]);
                mixed_not_planner += usize::from(mixed[e] != planner[e]);
                planner_not_oracle += usize::from(planner[e] != oracle[e]);
            }
        }
        assert!(mixed_not_oracle > 0, "no state where the mixed teacher and the oracle differ");
        assert!(mixed_not_planner > 0, "no state where the mixed teacher and the planner differ");
        assert!(planner_not_oracle > 0, "no state where the planner and the oracle differ");
    }

    #[test]
    fn the_planner_and_mixed_teachers_label_a_step_with_what_they_do_in_that_state() {
        use crate::config::Teacher;
        use crate::oracle::MixedTeacher;
        use crate::planner::Planner;
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        type Make = fn() -> Box<dyn Policy>;
        let teachers: [(Teacher, Make); 2] = [
            (Teacher::Planner, || Box::new(Planner::default())),
            (Teacher::Mixed, || Box::new(MixedTeacher::default())),
        ];
        for (imitation_teacher, make) in teachers {
            let training = TrainingConfig {
                envs_per_actor: 3,
                imitation_updates: 10,
                imitation_teacher,
                ..TrainingConfig::default()
            };
            let mut worker = A3cWorker::new(scenario.clone(), training, 13);
            let expected = first_step_labels(&worker, make);
            worker.act(&mut RolloutStats::default(), LossPhase::Imitation);
            assert_eq!(&worker.rollout.labels[..expected.len()], &expected[..], "{imitation_teacher:?}");
        }
    }

    #[test]
    fn agreement_weights_the_policy_gradient_by_one_minus_p_and_the_imitation_by_p_with_p_held_constant() {
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        let training = TrainingConfig { kickstart_weighting: KickstartWeighting::Agreement, ..policy_terms_alone() };
        let mut worker = A3cWorker::new(scenario, training, 31);
        worker.act(&mut RolloutStats::default(), LossPhase::Kickstart(0.4));
        worker.rollout.entropy_beta = 0.0;
        let returns = worker.returns();
        let n = worker.rollout.len();
        assert!(n > 4);
        let (raw, estimates, value, got) = loss_on_test_logits(&worker, &returns);
        // By hand, per transition with softmax σ, action a, teacher's action l, p = σ_l and advantage A:
        // loss (1 − p)·(−ln σ_a)·A + w·p·(−ln σ_l), and with p held, d/dz_k = (1 − p)·A·(σ_k − [k = a]) +
        // w·p·(σ_k − [k = l]); all over n.
        let w = 0.4;
        let (mut expected_value, mut expected) = (0.0f64, vec![0.0f64; n * 5]);
        for i in 0..n {
            let row: Vec<f64> = raw[i * 5..(i + 1) * 5].iter().map(|&z| f64::from(z)).collect();
            let top = row.iter().copied().fold(f64::MIN, f64::max);
            let total: f64 = row.iter().map(|z| (z - top).exp()).sum();
            let sigma: Vec<f64> = row.iter().map(|z| (z - top).exp() / total).collect();
            let (a, l) = (worker.rollout.actions[i] as usize, worker.rollout.labels[i] as usize);
            let advantage = f64::from(returns[i] - estimates[i]);
            let p = sigma[l];
            expected_value += ((1.0 - p) * -sigma[a].ln() * advantage + w * p * -sigma[l].ln()) / n as f64;
            for k in 0..5 {
                let reinforce = (1.0 - p) * advantage * (sigma[k] - f64::from(u8::from(k == a)));
                let imitate = w * p * (sigma[k] - f64::from(u8::from(k == l)));
                expected[i * 5 + k] = (reinforce + imitate) / n as f64;
            }
        }
        assert!((value - expected_value).abs() <= 1e-5 * expected_value.abs().max(1e-3), "{value} vs {expected_value}");
        let scale = expected.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let worst = expected.iter().zip(&got).map(|(e, &g)| (e - f64::from(g)).abs()).fold(0.0f64, f64::max);
        assert!(scale > 0.0 && worst <= 1e-4 * scale, "largest difference {worst} against largest entry {scale}");
    }

    #[test]
    fn the_kickstarting_gradient_is_the_policy_gradient_plus_the_weighted_imitation_gradient() {
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        // The policy terms alone, and the policy that acted is the one differentiated.
        let mut worker = A3cWorker::new(scenario, policy_terms_alone(), 29);
        worker.act(&mut RolloutStats::default(), LossPhase::Kickstart(0.3));
        let returns = worker.returns();
        let mut gradient_in = |phase| {
            worker.rollout.phase = phase;
            worker.gradient(&returns, &mut RolloutStats::default())
        };
        let kickstart = gradient_in(LossPhase::Kickstart(0.3));
        let reinforce = gradient_in(LossPhase::Reinforcement);
        let imitate = gradient_in(LossPhase::Imitation);
        let scale = kickstart.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0);
        let worst_with = |weight: f32| {
            kickstart
                .iter()
                .zip(reinforce.iter().zip(&imitate))
                .map(|(k, (r, i))| (k - (r + weight * i)).abs())
                .fold(0.0f32, f32::max)
        };
        // Three backward passes, each summing g's gradient over every row in f32, agree to rounding (about 1e-4 of
        // the largest entry); a weight off by 0.01 is off by far more, so the bound tells the two apart.
        let tolerance = 1e-3 * scale;
        let worst = worst_with(0.3);
        assert!(worst <= tolerance, "largest difference {worst} against largest gradient {scale}");
        assert!(worst_with(0.31) > tolerance, "the check cannot tell 0.3 from 0.31");
    }

    #[test]
    fn kickstarting_labels_the_transitions_and_anneals_to_the_policy_gradient() {
        let training = TrainingConfig {
            envs_per_actor: 2,
            t_max: 4,
            imitation_updates: 10,
            kickstart_weight: 0.4,
            kickstart_updates: 20,
            ..TrainingConfig::default()
        };
        assert_eq!(training.loss_phase(9.0), LossPhase::Imitation);
        assert_eq!(training.loss_phase(10.0), LossPhase::Kickstart(0.4));
        assert_eq!(training.loss_phase(20.0), LossPhase::Kickstart(0.2));
        assert_eq!(training.loss_phase(30.0), LossPhase::Reinforcement);
        let mut worker = A3cWorker::new(ScenarioConfig::default(), training, 5);
        worker.rollout_for(15.0);
        assert_eq!(worker.rollout.phase, LossPhase::Kickstart(0.4 * 0.75));
        assert_eq!(worker.rollout.entropy_beta, 0.01, "no entropy schedule by default");
        assert_eq!(worker.rollout.labels.len(), worker.rollout.len(), "kickstarting needs the teacher's labels");
    }
}

#[test]
fn a_rollout_takes_the_entropy_weight_of_its_gradient_count() {
    let training = TrainingConfig {
        envs_per_actor: 1,
        t_max: 2,
        imitation_updates: 10,
        entropy_beta: 0.02,
        entropy_beta_final: Some(0.0),
        entropy_anneal_updates: 100,
        ..TrainingConfig::default()
    };
    let mut worker = A3cWorker::new(ScenarioConfig::default(), training, 7);
    for (gradients, beta) in [(5, 0.02), (60, 0.01), (500, 0.0)] {
        worker.rollout_for(gradients as f64);
        assert!(
            (worker.rollout.entropy_beta - beta).abs() < 1e-12,
            "after {gradients}: {}",
            worker.rollout.entropy_beta
        );
    }
}

mod weight_tests {
    use super::*;

    #[test]
    fn gradients_flow_to_every_layer_after_weights_are_loaded() {
        let training = TrainingConfig { envs_per_actor: 4, t_max: 10, ..TrainingConfig::default() };
        let mut worker = A3cWorker::new(ScenarioConfig::default(), training, 3);
        let weights = worker.weights();
        worker.set_weights(&weights).unwrap();
        let gradient = worker.rollout().gradient;
        let mut offset = 0;
        for (name, shape) in crate::model::parameter_layout() {
            let n: usize = shape.iter().product();
            let nonzero = gradient[offset..offset + n].iter().filter(|g| **g != 0.0).count();
            assert!(nonzero > 0, "{name} got no gradient after set_weights");
            offset += n;
        }
    }
}

#[test]
fn a_workers_gradient_depends_on_its_own_seed_alone_whatever_computes_beside_it() {
    // Dropout on (the default): workers of one seed computing side by side on threads of their own give the
    // gradient one of them gives alone, and a worker of another seed gives another.
    let training = TrainingConfig { envs_per_actor: 2, t_max: 5, ..TrainingConfig::default() };
    let weights = A3cWorker::new(ScenarioConfig::default(), training.clone(), 0).weights();
    let gradient = |seed: u64| {
        let mut worker = A3cWorker::new(ScenarioConfig::default(), training.clone(), seed);
        worker.set_weights(&weights).unwrap();
        worker.rollout_for(f64::MAX).gradient
    };
    let alone = gradient(3);
    let side_by_side: Vec<Vec<f32>> = std::thread::scope(|scope| {
        let running: Vec<_> = [3, 3, 3, 4].into_iter().map(|seed| scope.spawn(move || gradient(seed))).collect();
        running.into_iter().map(|thread| thread.join().unwrap()).collect()
    });
    for (n, beside) in side_by_side[..3].iter().enumerate() {
        assert!(beside == &alone, "thread {n}: another gradient for the same seed");
    }
    assert!(side_by_side[3] != alone, "seed 4 gives seed 3's gradient");
    let undropped = TrainingConfig { loss_dropout: 0.0, ..training.clone() };
    let mut worker = A3cWorker::new(ScenarioConfig::default(), undropped, 3);
    worker.set_weights(&weights).unwrap();
    assert!(worker.rollout_for(f64::MAX).gradient != alone, "the loss's dropout changes the gradient");
}

mod prior_tests {
    use super::*;
    use crate::config::{Prior, Span};
    use crate::planner::Planner;

    fn scenario() -> ScenarioConfig {
        let mut scenario = ScenarioConfig::default();
        scenario.episode.agent_steps = Span::new(10, 20);
        scenario
    }

    /// The policy gradient alone after a planner prior of `prior_weight`: no imitation, no Kickstarting.
    fn with_planner_prior(prior_weight: f64) -> TrainingConfig {
        TrainingConfig {
            prior: Prior::Planner,
            prior_weight,
            imitation_updates: 0,
            kickstart_weight: 0.0,
            ..policy_terms_alone()
        }
    }

    #[test]
    fn a_prior_tilts_every_sensors_draw_towards_the_rules_action_and_the_rollout_keeps_the_rules_actions() {
        let training = TrainingConfig { train_all_sensors: true, ..with_planner_prior(60.0) };
        let mut worker = A3cWorker::new(scenario(), training, 41);
        // The first step's prior actions are what a fresh planner does in each environment's first state.
        let expected: Vec<i32> = first_step_actions(&worker, || Box::new(Planner::default())).concat();
        worker.act(&mut RolloutStats::default(), LossPhase::Reinforcement);
        assert_eq!(&worker.rollout.priors[..expected.len()], &expected[..]);
        assert_eq!(worker.rollout.priors.len(), worker.rollout.len());
        // A tilt of 60 leaves the other actions e^-60 of the rule's: every sensor draws the rule's action.
        assert_eq!(worker.rollout.actions, worker.rollout.priors);

        // Without a tilt nothing is recorded and the draws are the network's own, which leave the rule somewhere.
        let training = TrainingConfig { train_all_sensors: true, ..with_planner_prior(0.0) };
        let mut untilted = A3cWorker::new(scenario(), training, 41);
        untilted.act(&mut RolloutStats::default(), LossPhase::Reinforcement);
        assert!(untilted.rollout.priors.is_empty());
        assert_ne!(&untilted.rollout.actions[..expected.len()], &expected[..]);
    }

    #[test]
    fn with_a_prior_the_policy_gradient_is_of_the_tilted_logits_and_the_entropy_of_the_networks_own() {
        let (w, beta) = (1.5, 0.05);
        let mut worker = A3cWorker::new(scenario(), with_planner_prior(w), 43);
        worker.act(&mut RolloutStats::default(), LossPhase::Reinforcement);
        worker.rollout.entropy_beta = beta;
        let returns = worker.returns();
        let n = worker.rollout.len();
        assert!(n > 4 && worker.rollout.priors.len() == n);
        let (raw, estimates, value, got) = loss_on_test_logits(&worker, &returns);
        // By hand, per transition with σ = softmax(z), τ = softmax(z + w·e_p) for the prior's action p, the action
        // a and the advantage A: loss −ln τ_a·A − β·H(σ), and d/dz_k = A·(τ_k − [k = a]) + β·σ_k·(ln σ_k + H(σ));
        // all over n.
        let by_hand = |tilt: f64| {
            let (mut value, mut gradient) = (0.0f64, vec![0.0f64; n * 5]);
            for i in 0..n {
                let softmax = |row: &[f64]| {
                    let top = row.iter().copied().fold(f64::MIN, f64::max);
                    let total: f64 = row.iter().map(|z| (z - top).exp()).sum();
                    row.iter().map(|z| (z - top).exp() / total).collect::<Vec<f64>>()
                };
                let row: Vec<f64> = raw[i * 5..(i + 1) * 5].iter().map(|&z| f64::from(z)).collect();
                let (a, p) = (worker.rollout.actions[i] as usize, worker.rollout.priors[i] as usize);
                let sigma = softmax(&row);
                let mut tilted = row.clone();
                tilted[p] += tilt;
                let tau = softmax(&tilted);
                let entropy: f64 = -sigma.iter().map(|s| s * s.ln()).sum::<f64>();
                let advantage = f64::from(returns[i] - estimates[i]);
                value += (-tau[a].ln() * advantage - beta * entropy) / n as f64;
                for k in 0..5 {
                    let reinforce = advantage * (tau[k] - f64::from(u8::from(k == a)));
                    gradient[i * 5 + k] = (reinforce + beta * sigma[k] * (sigma[k].ln() + entropy)) / n as f64;
                }
            }
            (value, gradient)
        };
        let (expected_value, expected) = by_hand(w);
        assert!((value - expected_value).abs() <= 1e-5 * expected_value.abs().max(1e-3), "{value} vs {expected_value}");
        let scale = expected.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let worst =
            |expected: &[f64]| expected.iter().zip(&got).map(|(e, &g)| (e - f64::from(g)).abs()).fold(0.0, f64::max);
        assert!(
            scale > 0.0 && worst(&expected) <= 1e-4 * scale,
            "largest difference {} against {scale}",
            worst(&expected)
        );
        // The check tells the tilted loss from the untilted one.
        assert!(worst(&by_hand(0.0).1) > 1e-2 * scale);
    }

    #[test]
    fn a_learned_policy_with_a_heavy_planner_prior_acts_as_the_planner_does_at_every_step() {
        let weights = crate::model::RelationalNet::new(&Device::flex()).to_flat();
        let prior = PolicyPrior { rule: Prior::Planner, weight: 60.0 };
        for (seed, deterministic) in [(3, true), (4, false)] {
            let mut learned = NetworkPolicy::new(&weights, deterministic).unwrap().with_prior(prior);
            let mut own = NetworkPolicy::new(&weights, deterministic).unwrap();
            let mut planner = Planner::default();
            let mut episode = Episode::new(&scenario(), seed);
            learned.begin_episode(&episode, seed);
            own.begin_episode(&episode, seed);
            planner.begin_episode(&episode, seed);
            let count = episode.sensors().len();
            let (mut actions, mut planned, mut untilted) =
                (vec![Action::Stay; count], vec![Action::Stay; count], vec![Action::Stay; count]);
            let mut differ = 0;
            while !episode.is_done() {
                learned.act(&episode, &mut actions);
                planner.act(&episode, &mut planned);
                own.act(&episode, &mut untilted);
                assert_eq!(actions, planned, "seed {seed}, step {}", episode.agent_step());
                differ += usize::from(untilted != planned);
                episode.step(&actions);
            }
            // Without the prior the same weights play otherwise.
            assert!(differ > 0, "seed {seed}");
        }
    }
}

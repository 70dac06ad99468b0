"""The same numbers as the Rust side: baselines and a checkpoint played through the Python environment give
`learner eval`'s mean capture % to the last printed digit."""

import subprocess

import numpy as np
import pytest

import vsn_rl
from conftest import learner_eval

SEEDS = range(1, 101)


def mean_capture_pct(outcomes):
    ratios = [c / a for c, a in outcomes if a > 0]
    return 100.0 * sum(ratios) / len(ratios)


def play_on_observations(policy, env):
    """The episodes as a user plays them: each sensor's action from its own observation, step by step."""
    outcomes = []
    for seed in SEEDS:
        observations, infos = env.reset(seed=seed)
        while env.agents:
            actions = {agent: policy.act(observations[agent]) for agent in env.agents}
            observations, _, _, _, infos = env.step(actions)
        info = next(iter(infos.values()))
        outcomes.append((info["captured"], info["appeared"]))
    return mean_capture_pct(outcomes)


def play(policy, env):
    outcomes = []
    for seed in SEEDS:
        env.reset(seed=seed)
        infos = None
        while env.agents:
            _, _, _, _, infos = env.step(policy(env))
        info = next(iter(infos.values()))
        outcomes.append((info["captured"], info["appeared"]))
    return mean_capture_pct(outcomes)


@pytest.mark.parametrize("name", vsn_rl.BASELINES)
def test_a_baseline_through_the_env_gives_learner_evals_figure(learner_bin, name):
    expected = learner_eval(learner_bin, "--policy", name, "--episodes", "100", "--seed", "1")[0]
    played = play(vsn_rl.baseline(name), vsn_rl.parallel_env())
    assert f"{played:.2f}" == f"{expected['mean_capture_pct']:.2f}"
    summary = vsn_rl.evaluate(name, episodes=100, seed=1)
    assert summary == expected


def test_a_checkpoint_through_the_env_gives_learner_evals_figure(learner_bin, checkpoint_dir):
    expected = learner_eval(
        learner_bin, "--checkpoint", str(checkpoint_dir), "--policy", "rl-deterministic", "--episodes", "100"
    )[0]
    policy = vsn_rl.Policy.load(checkpoint_dir)
    played = play(policy, vsn_rl.parallel_env())
    assert f"{played:.2f}" == f"{expected['mean_capture_pct']:.2f}"
    # Through the observations the env hands out, not the scene behind them: what a user's loop sees.
    on_observations = play_on_observations(policy, vsn_rl.parallel_env())
    assert f"{on_observations:.2f}" == f"{expected['mean_capture_pct']:.2f}"
    assert vsn_rl.evaluate(policy, episodes=100) == expected


def test_a_run_trained_with_a_prior_acts_with_it_as_learner_eval_does(learner_bin, checkpoint_dir, tmp_path):
    run_dir = tmp_path / "prior-run"
    result = subprocess.run(
        [str(learner_bin), "train", "--run-dir", str(run_dir), "--updates", "6", "--actors", "1",
         "--eval-episodes", "1", "--max-push-rate", "0", "--prior", "planner"],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stderr
    expected = learner_eval(
        learner_bin, "--checkpoint", str(run_dir), "--policy", "rl-deterministic", "--episodes", "100"
    )[0]
    policy = vsn_rl.Policy.load(run_dir)
    assert policy.prior == "planner" and vsn_rl.Policy.load(checkpoint_dir).prior == "none"
    assert f"{play(policy, vsn_rl.parallel_env()):.2f}" == f"{expected['mean_capture_pct']:.2f}"
    assert vsn_rl.evaluate(policy, episodes=100) == expected


def test_a_policy_acting_on_observations_acts_as_on_the_state(checkpoint_dir):
    policy = vsn_rl.Policy.load(checkpoint_dir)
    env = vsn_rl.parallel_env()
    observations, _ = env.reset(seed=5)
    for _ in range(20):
        on_state = policy(env)
        on_observations = {agent: policy.act(observations[agent]) for agent in env.agents}
        assert on_state == on_observations
        p = policy.probabilities(observations["sensor_0"])
        assert p.shape == (5,) and abs(float(p.sum()) - 1.0) < 1e-5 and int(np.argmax(p)) == on_state["sensor_0"]
        observations, *_ = env.step(on_state)
        if not env.agents:
            break


def test_a_single_sensor_env_with_greedy_others_and_a_greedy_sensor_plays_greedy():
    # Sensor 0 following the greedy rule too: the episode is greedy's, whatever drives whom.
    env = vsn_rl.SensorEnv(others="greedy")
    greedy = vsn_rl.baseline("greedy")
    outcomes = []
    for seed in range(1, 21):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, done, _, info = env.step(greedy(env))
        outcomes.append((info["captured"], info["appeared"]))
    expected = vsn_rl.evaluate("greedy", episodes=20)
    assert f"{mean_capture_pct(outcomes):.2f}" == f"{expected['mean_capture_pct']:.2f}"

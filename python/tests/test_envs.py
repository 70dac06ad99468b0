"""The environments against PettingZoo's and Gymnasium's own checkers, seeding, rendering and the vector env."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import vsn_rl
from conftest import REPO

SMALL = """
[sensors]
count = [1, 3]
[objects]
count = [1, 8]
[episode]
agent_steps = [10, 30]
"""


def test_the_parallel_env_passes_pettingzoos_api_test():
    parallel_api_test(vsn_rl.parallel_env(), num_cycles=200)
    parallel_api_test(vsn_rl.parallel_env(SMALL, relations=True, credit="sensor"), num_cycles=100)


def test_the_parallel_env_passes_pettingzoos_seed_test():
    parallel_seed_test(lambda: vsn_rl.parallel_env(SMALL), num_cycles=100)


def test_the_single_sensor_env_passes_gymnasiums_checker():
    import gymnasium

    check_env(gymnasium.make(vsn_rl.SENSOR_ENV_ID, config=SMALL, render_mode="rgb_array").unwrapped)
    check_env(vsn_rl.SensorEnv(SMALL), skip_render_check=False)
    check_env(vsn_rl.SensorEnv(others="random", credit="sensor", relations=True), skip_render_check=True)


def test_agents_are_the_episodes_sensors_and_every_one_terminates_at_the_end():
    env = vsn_rl.parallel_env(SMALL)
    assert env.possible_agents == ["sensor_0", "sensor_1", "sensor_2"]
    counts = set()
    for seed in range(1, 30):
        observations, infos = env.reset(seed=seed)
        counts.add(len(env.agents))
        assert set(observations) == set(env.agents)
        steps = 0
        while env.agents:
            agents = list(env.agents)
            _, rewards, terminations, truncations, infos = env.step({a: 1 for a in agents})
            steps += 1
            assert set(rewards) == set(agents)
        assert all(terminations.values()) and not any(truncations.values())
        assert 10 <= steps <= 30
        info = infos["sensor_0"]
        assert 0 <= info["captured"] <= info["appeared"]
    assert counts == {1, 2, 3}, "episodes draw 1 to 3 sensors"


def test_the_three_credits_share_the_team_reward_as_the_simulator_does():
    envs = {credit: vsn_rl.parallel_env(credit=credit) for credit in vsn_rl.CREDITS}
    totals = dict.fromkeys(vsn_rl.CREDITS, 0.0)
    rng = np.random.default_rng(5)
    for seed in range(1, 6):
        for env in envs.values():
            env.reset(seed=seed)
        while envs["team"].agents:
            agents = list(envs["team"].agents)
            actions = {agent: int(rng.integers(5)) for agent in agents}
            steps = {credit: env.step(actions)[1] for credit, env in envs.items()}
            team = steps["team"]["sensor_0"]
            assert all(reward == team for reward in steps["team"].values())
            assert sum(steps["sensor"].values()) == team
            assert sum(steps["difference"].values()) <= team
            differences = envs["difference"].scene.difference_rewards
            assert steps["difference"] == {agent: float(r) for agent, r in zip(agents, differences)}
            for credit in vsn_rl.CREDITS:
                totals[credit] += sum(steps[credit].values())
    assert totals["difference"] > 0, "some captures are one view's alone"
    with pytest.raises(ValueError, match="'team', 'sensor' or 'difference'"):
        vsn_rl.parallel_env(credit="shared")


def test_the_same_seed_gives_the_same_episode_and_another_seed_another():
    env = vsn_rl.parallel_env()
    first, _ = env.reset(seed=7)
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    assert np.array_equal(first["sensor_0"]["entities"], again["sensor_0"]["entities"])
    assert not np.array_equal(first["sensor_0"]["entities"], other["sensor_0"]["entities"])
    # Unseeded resets after a seeded one follow from that seed.
    env.reset(seed=3)
    a = env.reset()[0]["sensor_0"]["entities"]
    env.reset(seed=3)
    b = env.reset()[0]["sensor_0"]["entities"]
    assert np.array_equal(a, b)


def test_observations_hold_the_entities_and_relations_the_network_sees():
    env = vsn_rl.parallel_env(relations=True)
    observations, _ = env.reset(seed=2)
    obs = observations["sensor_0"]
    sensors = len(env.agents)
    visible = int(obs["mask"].sum()) - sensors
    assert (obs["entities"][:sensors, -1] == 1.0).all(), "sensors first, newest frame of type +1"
    assert (obs["entities"][sensors : sensors + visible, -1] == -1.0).all(), "then the visible objects"
    assert not obs["entities"][sensors + visible :].any(), "padding is zero"
    n = sensors + visible
    assert int(obs["relation_mask"].sum()) == n * (n - 1) - visible * (visible - 1)
    rows = obs["relations"][obs["relation_mask"] == 1]
    assert (rows[:, 40:] == obs["entities"][0]).all(), "every row ends with the controlled sensor's vector"


def test_rgb_array_rendering_draws_the_scene():
    env = vsn_rl.parallel_env(render_mode="rgb_array", render_size=200)
    env.reset(seed=1)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[1] == 200
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 3, "background, views and objects"


def test_the_vector_env_steps_scenes_as_single_scenes_step():
    vector = vsn_rl.VectorEnv(4, SMALL, seed=11)
    rng = np.random.default_rng(0)
    single = vsn_rl.parallel_env(SMALL)
    single.reset(seed=12)  # scene 1 plays seed 12 first
    first = vector.reset()
    assert np.array_equal(first["entities"][1], single.state())
    finished = 0
    for _ in range(200):
        actions = vector.random_actions(rng)
        out = vector.step(actions)
        assert out["entities"].shape == (4, vector.max_entities, vsn_rl.ENTITY_DIM)
        assert out["rewards"].sum(axis=1).tolist() == out["team_rewards"].tolist()
        if single.agents:
            single.step({a: int(actions[1, i]) for i, a in enumerate(single.agents)})
            if single.agents:
                assert np.array_equal(out["entities"][1], single.state())
        finished += int(out["done"].sum())
        for captured, appeared in out["counts"][out["done"]]:
            assert 0 <= captured <= appeared
    assert finished > 4, "scenes reset to their next episodes"


def test_the_vector_envs_own_random_actions_are_uniform_and_seeded():
    vector = vsn_rl.VectorEnv(16, SMALL, seed=3)
    draws = np.stack([vector.sample_actions() for _ in range(500)])
    assert draws.shape == (500, 16, vector.max_sensors) and draws.dtype == np.int64
    counts = np.bincount(draws.ravel(), minlength=vsn_rl.ACTIONS)
    assert len(counts) == vsn_rl.ACTIONS, "only actions 0..4"
    # 500 × 16 × slots draws: each action within 5% of a fifth of them.
    assert np.all(np.abs(counts / draws.size - 1 / vsn_rl.ACTIONS) < 0.05 / vsn_rl.ACTIONS), counts
    again = vsn_rl.VectorEnv(16, SMALL, seed=3)
    assert np.array_equal(again.sample_actions(), draws[0]), "the same seed, the same draws"
    assert not np.array_equal(vsn_rl.VectorEnv(16, SMALL, seed=4).sample_actions(), draws[0])
    vector.step(vector.sample_actions())


def test_bad_input_is_refused_with_the_reason():
    env = vsn_rl.parallel_env()
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action 9 of sensor 0"):
        env.step({agent: 9 for agent in env.agents})
    with pytest.raises(ValueError, match="not in this episode"):
        env.step({"sensor_99": 0})
    with pytest.raises(ValueError, match="invalid scenario config"):
        vsn_rl.parallel_env("[sensors]\ncount = [0, 0]\n")
    with pytest.raises(ValueError, match="unknown baseline"):
        vsn_rl.baseline("wizard")
    with pytest.raises(ValueError, match="actions of shape"):
        vsn_rl.VectorEnv(2).step(np.zeros((3, 5), dtype=np.int64))
    assert vsn_rl.parallel_env(REPO / "configs" / "bench" / "3x25.toml").reset(seed=1)[0]["sensor_2"]["sensor"] == 2

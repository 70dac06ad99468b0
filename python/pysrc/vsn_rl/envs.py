"""The environments: PettingZoo (every sensor an agent), Gymnasium (one sensor) and a vectorised stepper."""

from __future__ import annotations

import functools
import os
from typing import Any, Optional

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from vsn_rl import _native

#: Actions in the paper's order.
ACTION_NAMES = ("stay", "up", "down", "left", "right")

# Entity frames hold centres (within the scene's half-side of 1, plus half a box for objects at the edge), sizes
# as fractions of the side and a type of +1 or -1: all within [-2, 2].
_BOUND = 2.0


def scenario_text(config: Any) -> Optional[str]:
    """A scenario as TOML text: ``None`` (the calibrated defaults), a path to a TOML file, or TOML text itself
    (a scenario's keys, or a run config with a ``[scenario]`` table)."""
    if config is None:
        return None
    if isinstance(config, os.PathLike) or (isinstance(config, str) and "\n" not in config and os.path.isfile(config)):
        with open(config, encoding="utf-8") as file:
            return file.read()
    if isinstance(config, str):
        return config
    raise TypeError(f"config must be None, a path or TOML text, not {type(config).__name__}")


def _observation_space(scene: "_native.Scene", relations: bool) -> spaces.Dict:
    parts = {
        "entities": spaces.Box(-_BOUND, _BOUND, shape=(scene.max_entities, _native.ENTITY_DIM), dtype=np.float32),
        "mask": spaces.Box(0, 1, shape=(scene.max_entities,), dtype=np.int8),
        "sensor": spaces.Discrete(scene.max_sensors),
    }
    if relations:
        parts["relations"] = spaces.Box(
            -_BOUND, _BOUND, shape=(scene.max_relations, _native.RELATION_DIM), dtype=np.float32
        )
        parts["relation_mask"] = spaces.Box(0, 1, shape=(scene.max_relations,), dtype=np.int8)
    return spaces.Dict(parts)


def _observe(scene: "_native.Scene", sensor: int, relations: bool, shared=None) -> dict:
    entities, mask = shared if shared is not None else scene.observation()
    observation = {"entities": entities, "mask": mask, "sensor": sensor}
    if relations:
        observation["relations"], observation["relation_mask"] = scene.relations(sensor)
    return observation


CREDITS = ("team", "sensor", "difference")
"""The reward credits an environment offers, as ``learner train --credit`` names them."""


def _credited(scene: "_native.Scene", credit: str, team: int, own: list) -> list:
    """Each sensor's reward for the step just taken under ``credit``."""
    if credit == "team":
        return [team] * len(own)
    if credit == "sensor":
        return own
    return scene.difference_rewards


def _first_seed(seed: Optional[int], rng: Optional[np.random.Generator]) -> tuple[int, np.random.Generator]:
    """The episode seed of a reset, and the generator later resets without a seed draw from. A given seed is the
    episode's seed itself, so that ``reset(seed=s)`` plays the episode ``learner eval --seed s`` plays."""
    if seed is not None:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, not {seed!r}")
        return int(seed), np.random.default_rng(int(seed))
    if rng is None:
        rng = np.random.default_rng()
    # Below 2^63: training episodes have the top bit set, evaluation seeds are small.
    return int(rng.integers(0, 2**63 - 1)), rng


class ParallelSensorEnv(ParallelEnv):
    """The scene as a PettingZoo ``ParallelEnv``.

    ``possible_agents`` are the sensor slots up to the scenario's most sensors (``sensor_0``, ...); ``agents``
    the sensors of the current episode. Actions are ``Discrete(5)`` in the paper's order (stay, up, down, left,
    right). Every agent observes the padded entity vectors of the last 4 steps (``entities``, sensors first, then
    visible objects, with ``mask``) and its own index (``sensor``: its own vector is ``entities[sensor]``);
    ``relations=True`` adds the relation rows exactly as the network takes them. Rewards are the team's first
    captures of the step for every agent (the paper's), with ``credit="sensor"`` each sensor's own, or with
    ``credit="difference"`` the captures the team would not have made without the sensor's view. An
    episode ends at a length hidden from the agents: every agent terminates then. ``infos`` hold the episode's
    ``captured`` and ``appeared`` counts.
    """

    metadata = {"render_modes": ["rgb_array"], "name": "vsn_rl_v0", "is_parallelizable": True}

    def __init__(self, config=None, render_mode=None, credit="team", relations=False, render_size=400):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is offered")
        if credit not in CREDITS:
            raise ValueError(f"credit {credit!r}: 'team', 'sensor' or 'difference'")
        self._scene = _native.Scene(scenario_text(config))
        self.render_mode = render_mode
        self._credit = credit
        self._relations = relations
        self._render_size = render_size
        self._rng = None
        self.possible_agents = [f"sensor_{i}" for i in range(self._scene.max_sensors)]
        self.agents = []

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return _observation_space(self._scene, self._relations)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return spaces.Discrete(_native.ACTIONS)

    @property
    def scene(self) -> "_native.Scene":
        """The Rust scene, for baselines and policies that act on the whole state."""
        return self._scene

    def _infos(self):
        info = {"captured": self._scene.captured, "appeared": self._scene.appeared}
        return {agent: dict(info) for agent in self.agents}

    def _observations(self):
        shared = self._scene.observation()
        return {agent: _observe(self._scene, i, self._relations, shared) for i, agent in enumerate(self.agents)}

    def reset(self, seed=None, options=None):
        episode_seed, self._rng = _first_seed(seed, self._rng)
        self._scene.reset(episode_seed)
        self.agents = self.possible_agents[: self._scene.sensors]
        return self._observations(), self._infos()

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("the episode is over: reset first")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for agents not in this episode: {sorted(unknown)}")
        # An agent without an action stays.
        team, own = self._scene.step([int(actions.get(agent, 0)) for agent in self.agents])
        shares = _credited(self._scene, self._credit, team, own)
        rewards = {agent: float(shares[i]) for i, agent in enumerate(self.agents)}
        done = self._scene.done
        observations = self._observations()
        terminations = {agent: done for agent in self.agents}
        truncations = {agent: False for agent in self.agents}
        infos = self._infos()
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='rgb_array'")
            return None
        return self._scene.render(self._render_size)

    def state(self):
        """The padded entity vectors of the whole scene (every agent's observation holds them)."""
        return self._scene.observation()[0]

    def close(self):
        pass


def parallel_env(config=None, render_mode=None, credit="team", relations=False, render_size=400):
    """The scene as a PettingZoo ``ParallelEnv`` (see :class:`ParallelSensorEnv`). ``config`` is ``None`` (the
    calibrated default scenario), a path to a TOML file or TOML text."""
    return ParallelSensorEnv(config, render_mode, credit, relations, render_size)


class SensorEnv(gymnasium.Env):
    """One sensor (sensor 0 of every episode) as a Gymnasium ``Env``; the other sensors are driven by ``others``:
    a baseline name (``"greedy"`` by default), a :class:`vsn_rl.Baseline` or a :class:`vsn_rl.Policy`.

    Observations and actions are one agent's of :class:`ParallelSensorEnv`; the reward is the team's first
    captures of the step, with ``credit="sensor"`` the sensor's own, or with ``credit="difference"`` the captures
    the team would not have made without it.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, config=None, others="greedy", credit="team", relations=False, render_mode=None, render_size=400):
        from vsn_rl.policies import as_controller

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is offered")
        if credit not in CREDITS:
            raise ValueError(f"credit {credit!r}: 'team', 'sensor' or 'difference'")
        self._scene = _native.Scene(scenario_text(config))
        self._others = as_controller(others)
        self._credit = credit
        self._relations = relations
        self._render_size = render_size
        self._rng = None
        self.render_mode = render_mode
        self.observation_space = _observation_space(self._scene, relations)
        self.action_space = spaces.Discrete(_native.ACTIONS)

    @property
    def scene(self) -> "_native.Scene":
        """The Rust scene."""
        return self._scene

    def _info(self):
        return {"captured": self._scene.captured, "appeared": self._scene.appeared, "sensors": self._scene.sensors}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        episode_seed, self._rng = _first_seed(seed, self._rng)
        self._scene.reset(episode_seed)
        return _observe(self._scene, 0, self._relations), self._info()

    def step(self, action):
        if self._scene.done:
            raise RuntimeError("the episode is over: reset first")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not one of 0..{_native.ACTIONS - 1}")
        actions = self._others.act(self._scene)
        actions[0] = int(action)
        team, own = self._scene.step(actions)
        reward = float(_credited(self._scene, self._credit, team, own)[0])
        return _observe(self._scene, 0, self._relations), reward, self._scene.done, False, self._info()

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='rgb_array'")
            return None
        return self._scene.render(self._render_size)


class VectorEnv:
    """``n`` scenes stepped together in Rust, on every core, without holding the GIL; a scene whose episode ends
    resets to its next one (scene ``i`` plays seeds ``seed + i``, ``seed + i + n``, ...).

    ``step(actions)`` takes ``[n, max_sensors]`` integer actions (slots beyond a scene's sensors are ignored) and
    returns a dict of numpy arrays: ``entities [n, max_entities, 20]``, ``mask [n, max_entities]``,
    ``sensor_mask [n, max_sensors]``, ``rewards [n, max_sensors]`` (each sensor's own captures),
    ``team_rewards [n]``, ``done [n]`` and ``counts [n, 2]`` (captured and appeared of an episode that ended).
    """

    def __init__(self, n, config=None, seed=1):
        self._scenes = _native.VectorScenes(n, scenario_text(config), seed)
        self.num_envs = n
        self.max_sensors, self.max_entities = self._scenes.shape

    _KEYS = ("entities", "mask", "sensor_mask", "rewards", "team_rewards", "done", "counts")

    def reset(self):
        """The observations now (the scenes start at their first episodes when made)."""
        return dict(zip(self._KEYS, self._scenes.observe()))

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.int64)
        return dict(zip(self._KEYS, self._scenes.step(actions)))

    def random_actions(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform random actions of the right shape, from ``rng``."""
        return rng.integers(0, _native.ACTIONS, size=(self.num_envs, self.max_sensors), dtype=np.int64)

    def sample_actions(self) -> np.ndarray:
        """Uniform random actions of the right shape, drawn in Rust from the env's own generator (seeded from the
        env's ``seed``): the same draw as ``random_actions`` without numpy's per-call cost."""
        return self._scenes.sample_actions()

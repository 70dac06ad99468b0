"""The hand-made baselines and trained checkpoints, as callables on an environment, and their evaluation."""

from __future__ import annotations

import json
from typing import Optional, Union

import numpy as np

from vsn_rl import _native

#: The baselines, in Table 1's order, as the Rust registry names them.
BASELINES = tuple(_native.BASELINES)


def _per_agent(env, actions: list):
    """Actions of every sensor as the env takes them: a dict by agent, or sensor 0's alone for a single-sensor env."""
    agents = getattr(env, "agents", None)
    if agents is None:
        return actions[0]
    return dict(zip(agents, actions))


def _scene_of(env) -> "_native.Scene":
    scene = getattr(env, "scene", None) or getattr(getattr(env, "unwrapped", None), "scene", None)
    if scene is None:
        raise TypeError(f"{type(env).__name__} is not a vsn_rl environment (it has no scene)")
    return scene


class Baseline:
    """A baseline acting on an environment's current state: ``baseline(env)`` gives one action per agent of a
    :class:`vsn_rl.ParallelSensorEnv` (a dict), or the action of sensor 0 of a :class:`vsn_rl.SensorEnv`. Its
    randomness is seeded from the episode's seed, as in ``learner eval``."""

    def __init__(self, name: str):
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
        self.name = name
        self._controller = _native.Controller(name)

    def act(self, scene: "_native.Scene") -> list:
        """One action per sensor of the scene."""
        return self._controller.act(scene)

    def __call__(self, env):
        return _per_agent(env, self.act(_scene_of(env)))

    def __repr__(self):
        return f"Baseline({self.name!r})"


def baseline(name: str) -> Baseline:
    """The baseline ``name``: one of :data:`BASELINES`."""
    return Baseline(name)


class Policy:
    """A trained policy: the relational network of a checkpoint.

    ``Policy.load(path)`` reads a checkpoint file, or the newest valid checkpoint of a run dir. ``policy(env)``
    acts on an environment's state like a :class:`Baseline`; ``policy.act(observation)`` gives the action for
    one agent's observation (the entity vectors, their mask and the sensor's index), deterministic (the most
    likely action) unless ``deterministic=False``. A policy whose run was trained with a prior rule
    (``training.prior``, read from the run dir's config.toml) acts tilted towards the rule in ``policy(env)``,
    where the scene is there for the rule to read; ``policy.act(observation)`` is the network's own distribution.
    """

    def __init__(self, weights: "_native.Weights", deterministic: bool = True, seed: int = 0):
        self._weights = weights
        self.deterministic = deterministic
        self._actor = _native.NetworkActor(weights, deterministic, seed)
        self._controller = _native.Controller("rl-deterministic" if deterministic else "rl-stochastic", weights)

    @classmethod
    def load(cls, path, deterministic: bool = True, seed: int = 0) -> "Policy":
        """The policy of the checkpoint at ``path`` (a file, or a run dir's newest valid one)."""
        return cls(_native.Weights.load(str(path)), deterministic, seed)

    @property
    def prior(self) -> str:
        """The prior rule ``policy(env)`` acts with: ``none``, ``greedy`` or ``planner``."""
        return self._weights.prior

    @property
    def name(self) -> str:
        """``rl-deterministic`` or ``rl-stochastic``, as ``learner eval`` names it."""
        return "rl-deterministic" if self.deterministic else "rl-stochastic"

    def _act(self, observation: dict):
        return self._actor.act(
            np.ascontiguousarray(observation["entities"], dtype=np.float32),
            np.ascontiguousarray(observation["mask"], dtype=np.int8),
            int(observation["sensor"]),
        )

    def act(self, observation: dict) -> int:
        """The action of the observing sensor."""
        return self._act(observation)[0]

    def probabilities(self, observation: dict) -> np.ndarray:
        """The five action probabilities of the observing sensor."""
        return np.asarray(self._act(observation)[1], dtype=np.float32)

    def __call__(self, env):
        return _per_agent(env, self._controller.act(_scene_of(env)))

    def __repr__(self):
        return f"Policy({self.name})"


def as_controller(others) -> Union[Baseline, "_ControllerOf"]:
    """What drives the other sensors of a :class:`vsn_rl.SensorEnv`: a baseline name, a Baseline or a Policy."""
    if isinstance(others, str):
        return Baseline(others)
    if isinstance(others, Baseline):
        return Baseline(others.name)
    if isinstance(others, Policy):
        return _ControllerOf(others._controller)
    raise TypeError(f"others must be a baseline name, a Baseline or a Policy, not {type(others).__name__}")


class _ControllerOf:
    def __init__(self, controller):
        self._controller = controller

    def act(self, scene):
        return self._controller.act(scene)


def evaluate(policy: Union[str, Baseline, Policy], episodes: int = 100, seed: int = 1, config=None) -> dict:
    """``learner eval --json``'s summary of one policy (a baseline name, a Baseline or a Policy) over the episodes
    of seeds ``seed`` .. ``seed + episodes - 1``: ``mean_capture_pct``, ``ci95_pct``, ``captured``, ``appeared``,
    ``pooled_capture_pct``, ``episodes`` and ``policy``."""
    from vsn_rl.envs import scenario_text

    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    weights: Optional[_native.Weights] = None
    if isinstance(policy, Policy):
        name, weights = policy.name, policy._weights
    elif isinstance(policy, Baseline):
        name = policy.name
    elif isinstance(policy, str):
        name = policy
    else:
        raise TypeError(f"policy must be a baseline name, a Baseline or a Policy, not {type(policy).__name__}")
    seeds = list(range(seed, seed + episodes))
    return json.loads(_native.evaluate([name], seeds, weights, scenario_text(config)))[0]

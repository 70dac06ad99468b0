"""vsn_rl: the visual sensor network scene of "Visual Sensor Network Reconfiguration with Deep Reinforcement
Learning" as PettingZoo and Gymnasium environments, with its baselines and trained relational-network policies.

The scene, the observation encoding, the baselines and the network run in Rust (the `vsn-common` crate of this
workspace); episodes, actions and numbers are those of `learner eval`.

- :func:`parallel_env` -- a PettingZoo ``ParallelEnv``: every sensor of an episode is an agent.
- :class:`SensorEnv` -- a Gymnasium ``Env`` for one sensor, the others driven by a baseline or a policy.
- :class:`VectorEnv` -- many scenes stepped in Rust at once, numpy arrays in and out.
- :func:`baseline`, :class:`Policy` -- the hand-made rules and trained checkpoints as callables on an env.
- :func:`evaluate` -- ``learner eval --json``'s summary of a policy on seeds.
"""

from vsn_rl._native import ACTIONS, ENTITY_DIM, RELATION_DIM
from vsn_rl.envs import CREDITS, ParallelSensorEnv, SensorEnv, VectorEnv, parallel_env
from vsn_rl.policies import BASELINES, Baseline, Policy, baseline, evaluate

import gymnasium as _gymnasium

#: ``gymnasium.make("vsn_rl/Sensor-v0", config=..., others=...)`` makes a :class:`SensorEnv`.
SENSOR_ENV_ID = "vsn_rl/Sensor-v0"
if SENSOR_ENV_ID not in _gymnasium.registry:
    _gymnasium.register(SENSOR_ENV_ID, entry_point="vsn_rl.envs:SensorEnv")

__all__ = [
    "ACTIONS",
    "BASELINES",
    "CREDITS",
    "ENTITY_DIM",
    "RELATION_DIM",
    "SENSOR_ENV_ID",
    "Baseline",
    "ParallelSensorEnv",
    "Policy",
    "SensorEnv",
    "VectorEnv",
    "baseline",
    "evaluate",
    "parallel_env",
]

"""Env steps per second from Python against the Rust rate of the same work (BENCHMARKS.md "Python package").

One env step is one agent step of one scene (every sensor acts). Columns: the PettingZoo env stepped from a Python
loop with random actions, VectorEnv(16) with random actions from its own `sample_actions` (drawn in Rust) and
from numpy's Generator, and the Rust rate of VectorEnv's own work
(random actions drawn in Rust, stepping, observations written; `vsn_rl._native.rust_step_rate`), on the fixed
scenes of configs/bench. The ratio is Rust's rate over Python's.

The machine's share of its host varies from second to second, so each rate is the median of ROUNDS windows of
SECONDS, the windows of the three kinds alternating, and each ratio the median of the rounds' ratios.

    python python/bench.py [SECONDS] [ROUNDS]
"""

import statistics

import pathlib
import sys
import time

import numpy as np

import vsn_rl
from vsn_rl import _native

REPO = pathlib.Path(__file__).resolve().parents[1]


def parallel_rate(config, seconds):
    env = vsn_rl.parallel_env(config)
    rng = np.random.default_rng(0)
    steps, seed, started = 0, 1, time.perf_counter()
    env.reset(seed=seed)
    while time.perf_counter() - started < seconds:
        if not env.agents:
            seed += 1
            env.reset(seed=seed)
        env.step({agent: int(rng.integers(0, 5)) for agent in env.agents})
        steps += 1
    return steps / (time.perf_counter() - started)


def vector_rate(config, n, seconds, numpy_actions):
    env = vsn_rl.VectorEnv(n, config)
    rng = np.random.default_rng(0)
    env.reset()
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        env.step(env.random_actions(rng) if numpy_actions else env.sample_actions())
        steps += n
    return steps / (time.perf_counter() - started)


def rust_rate(config, n, seconds):
    text = config.read_text()
    # Calibrate a step count that takes about `seconds`.
    done, took = _native.rust_step_rate(n, 20, text)
    steps = max(20, int(20 * seconds / max(took, 1e-6)))
    done, took = _native.rust_step_rate(n, steps, text)
    return done / took


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 9
    print(
        "| scene | Python loop, 1 env | VectorEnv(16), sample_actions | VectorEnv(16), numpy actions | Rust, 16 scenes "
        "| Rust ÷ VectorEnv(16), sample_actions | Rust ÷ VectorEnv(16), numpy | Rust, 1 scene | Rust ÷ 1 env |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in ("3x25", "5x50"):
        config = REPO / "configs" / "bench" / f"{name}.toml"
        rows = []
        for _ in range(rounds):
            rows.append(
                (
                    parallel_rate(config, seconds),
                    vector_rate(config, 16, seconds, numpy_actions=False),
                    vector_rate(config, 16, seconds, numpy_actions=True),
                    rust_rate(config, 16, seconds),
                    rust_rate(config, 1, seconds),
                )
            )
        single, vector, numpy_vector, rust16, rust1 = (statistics.median(column) for column in zip(*rows))
        vector_ratio = statistics.median(r16 / v for _, v, _, r16, _ in rows)
        numpy_ratio = statistics.median(r16 / v for _, _, v, r16, _ in rows)
        single_ratio = statistics.median(r1 / s for s, _, _, _, r1 in rows)
        print(
            f"| {name} | {single:,.0f} | {vector:,.0f} | {numpy_vector:,.0f} | {rust16:,.0f} | {vector_ratio:.2f} "
            f"| {numpy_ratio:.2f} | {rust1:,.0f} | {single_ratio:.2f} |"
        )


if __name__ == "__main__":
    main()

#!/usr/bin/env bash
# The whole test suite, as the README gives it: the Rust tests (unit, integration, the fuzz corpus), then the
# Python package's tests and the TensorBoard reader test. For those it makes what a fresh machine lacks: a virtual
# environment under target/py-venv with maturin, PettingZoo, Gymnasium, numpy, pytest and TensorBoard (no
# TensorFlow) from PyPI, and the wheel built from python/ (after checking that its build shares the tests' build
# of the common crates: scripts/check-wheel-features.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --workspace

if ! command -v python3 >/dev/null 2>&1; then
    echo "error: python3 is missing, so the Python package's tests cannot run" >&2
    exit 1
fi
venv=target/py-venv
if [ ! -x "$venv/bin/maturin" ] || ! "$venv/bin/python" -c 'import pettingzoo, gymnasium, numpy, pytest, tensorboard' 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet "maturin>=1.9,<2" pettingzoo gymnasium numpy pytest tensorboard
fi
# The wheel's build reuses the tests' build of the shared crates only while their features agree.
scripts/check-wheel-features.sh
rm -rf target/wheels
"$venv/bin/maturin" build --release --manifest-path python/Cargo.toml --out target/wheels --interpreter "$venv/bin/python"
"$venv/bin/pip" install --quiet --force-reinstall --no-deps target/wheels/vsn_rl-*.whl
(cd python && "../$venv/bin/python" -m pytest -q tests)

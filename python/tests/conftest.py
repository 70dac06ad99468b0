"""Shared fixtures: the repository's built `learner` binary (for the numbers to compare with) and a checkpoint."""

import json
import os
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def learner_bin() -> pathlib.Path:
    """`target/release/learner` (or $VSN_LEARNER_BIN): the tests compare against it, so it must exist."""
    path = pathlib.Path(os.environ.get("VSN_LEARNER_BIN", REPO / "target" / "release" / "learner"))
    if not path.is_file():
        pytest.fail(f"{path} is missing: build the workspace first (cargo build --release)")
    return path


def learner_eval(learner_bin, *args) -> list:
    """`learner eval --json ARGS`'s summaries."""
    result = subprocess.run([str(learner_bin), "eval", "--json", *args], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(scope="session")
def checkpoint_dir(learner_bin, tmp_path_factory) -> pathlib.Path:
    """A run dir with a checkpoint of a few updates of real training on the default scenario."""
    run_dir = tmp_path_factory.mktemp("run")
    result = subprocess.run(
        [str(learner_bin), "train", "--run-dir", str(run_dir), "--updates", "6", "--actors", "1",
         "--eval-episodes", "1", "--max-push-rate", "0"],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stderr
    return run_dir

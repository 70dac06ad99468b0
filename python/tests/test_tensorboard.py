"""The learner's TensorBoard event files, read with TensorBoard's own reader (no TensorFlow).

A real `learner train` (its actor processes on loopback, real gRPC) runs until the events the test asserts have
been written (a live evaluation, an episode image), is stopped with SIGTERM as a user stops it, and is then
resumed in the same run dir and stopped the same way. The test reads the run's tensorboard folder with
`EventAccumulator` (size guidance 0: nothing sampled away) and checks the tags, the step axis across the resume,
that the scalars equal `metrics.jsonl`'s values at the same weight version, and that text and images decode.
"""

import json
import pathlib
import signal
import subprocess
import time

import pytest
from tensorboard.backend.event_processing import event_accumulator
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c

REPO = pathlib.Path(__file__).resolve().parents[2]
LEARNER = REPO / "target" / "release" / "learner"
# How long one start may take to write what the test waits for before the test fails.
PATIENCE_S = 300

SCALARS = {
    # TensorBoard tag: metrics.jsonl key.
    "charts/capture_pct": "recent_capture_pct",
    "charts/env_steps": "total_agent_steps",
    "charts/episodes": "episodes",
    "charts/learning_rate": "learning_rate",
    "losses/entropy": "entropy",
    "losses/value_loss": "value_loss",
    "losses/explained_variance": "explained_variance",
    "losses/grad_norm": "grad_norm",
    "vitals/live_g_fraction": "live_g_fraction",
    "vitals/summed_feature_norm": "summed_feature_norm",
    "vitals/staleness": "staleness",
    "vitals/batch_size": "batch_size",
    "system/actors_connected": "actors_connected",
    "system/stale_dropped": "stale_dropped",
    "system/pushes_received": "pushes_received",
    "system/pushes_applied": "pushes_applied",
    "system/downweighted": "downweighted",
    "system/env_steps_computed": "agent_steps_computed",
    "system/rejected": "rejected",
}
RATES = ["system/updates_per_s", "system/env_steps_per_s"]


def accumulator(path):
    guidance = {
        event_accumulator.SCALARS: 0,
        event_accumulator.IMAGES: 0,
        event_accumulator.TENSORS: 0,
    }
    acc = event_accumulator.EventAccumulator(str(path), size_guidance=guidance)
    acc.Reload()
    return acc


def event_files(run_dir):
    return sorted((run_dir / "tensorboard").glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime_ns)


def train_until_evaluated(run_dir, after_version):
    """Starts `learner train`, waits until this start's event file holds an evaluation and an episode image at
    a version above `after_version`, then stops it with SIGTERM and waits for its final evaluation."""
    before = set(event_files(run_dir))
    command = [
        str(LEARNER), "train", "--run-dir", str(run_dir), "--minutes", "30", "--actors", "2",
        "--eval-every", "0.02", "--render-every", "0.02", "--live-eval-episodes", "2", "--eval-episodes", "2",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + PATIENCE_S
        while True:
            assert process.poll() is None, f"learner train exited early: {process.communicate()}"
            assert time.monotonic() < deadline, f"no evaluation and image within {PATIENCE_S} s"
            new = [path for path in event_files(run_dir) if path not in before]
            if new:
                acc = accumulator(new[0])
                tags = acc.Tags()
                if (
                    "eval/capture_pct" in tags["scalars"]
                    and "episode/rl-deterministic" in tags["images"]
                    and len(acc.Scalars("losses/entropy")) >= 2
                    and acc.Scalars("eval/capture_pct")[-1].step > after_version
                ):
                    break
            time.sleep(1)
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=PATIENCE_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    assert "rl-deterministic" in out, out
    return new[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    if not LEARNER.is_file():
        pytest.fail(f"{LEARNER} is missing: build the workspace first (cargo build --release)")
    run_dir = tmp_path_factory.mktemp("tensorboard") / "run"
    first = train_until_evaluated(run_dir, -1)
    first_last_step = max(e.step for e in accumulator(first).Scalars("losses/entropy"))
    second = train_until_evaluated(run_dir, first_last_step)
    return run_dir, first, second


def metrics_by_version(run_dir):
    """The first metrics.jsonl line of each weight version: the one the event file's scalars come from."""
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    first = {}
    for line in lines:
        first.setdefault(line["version"], line)
    return lines, first


def test_the_framing_constants_of_the_rust_unit_test_are_tensorboards():
    # artifacts/src/tensorboard.rs checks a hand-computed record of b"abc" with these masked CRC-32C values.
    assert masked_crc32c(b"abc") == 0x21F1576E
    assert masked_crc32c((3).to_bytes(8, "little")) == 0x0E4999B0
    assert masked_crc32c(b"123456789") == 0xC78AB0E5


def test_the_scalar_tags_exist_and_their_steps_increase(run):
    run_dir, _, _ = run
    acc = accumulator(run_dir / "tensorboard")
    tags = set(acc.Tags()["scalars"])
    wanted = set(SCALARS) | set(RATES) | {"eval/capture_pct", "eval/ci95_pct", "final/rl-deterministic", "final/greedy"}
    assert wanted <= tags, wanted - tags
    for tag in tags:
        steps = [event.step for event in acc.Scalars(tag)]
        assert steps == sorted(steps) and len(set(steps)) == len(steps), (tag, steps)
    for tag in RATES:
        assert all(event.value >= 0 for event in acc.Scalars(tag))
    assert any(event.value > 0 for event in acc.Scalars("system/updates_per_s"))


def test_the_scalars_are_the_metrics_records_values_at_the_same_version(run):
    run_dir, _, _ = run
    acc = accumulator(run_dir / "tensorboard")
    lines, first = metrics_by_version(run_dir)
    compared = 0
    for tag, key in SCALARS.items():
        for event in acc.Scalars(tag):
            expected = first[event.step][key]
            # TensorBoard keeps scalars as float32.
            assert event.value == pytest.approx(expected, rel=1e-6, abs=1e-30), (tag, event.step)
            compared += 1
    assert compared > 20
    evaluations = {point["version"]: point for line in lines for point in line.get("evals", [])}
    events = acc.Scalars("eval/capture_pct")
    assert events and {event.step for event in events} <= set(evaluations)
    for event in events:
        assert event.value == pytest.approx(evaluations[event.step]["capture_pct"], rel=1e-6, abs=1e-30)
        assert 0 <= event.value <= 100


def test_a_resumed_run_writes_a_new_file_that_continues_the_step_axis(run):
    run_dir, first, second = run
    assert first != second
    first_steps = [e.step for e in accumulator(first).Scalars("losses/entropy")]
    second_steps = [e.step for e in accumulator(second).Scalars("losses/entropy")]
    assert min(second_steps) > max(first_steps)
    # The resumed learner starts from its checkpoint: its first version is the first start's last one.
    _, first_lines = metrics_by_version(run_dir)
    assert min(second_steps) > 0 and max(first_steps) in first_lines
    # Each start and each final evaluation wrote a file of its own.
    assert len(event_files(run_dir)) == 4


def test_the_text_and_image_summaries_decode(run):
    run_dir, first, second = run
    for path in (first, second):
        acc = accumulator(path)
        config = acc.Tensors("config/run")
        assert len(config) == 1
        text = config[0].tensor_proto.string_val[0].decode()
        assert "[scenario.sensors]" in text and "[training]" in text
        images = acc.Images("episode/rl-deterministic")
        assert images
        for image in images:
            png = image.encoded_image_string
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
            # The PNG's own header agrees with the summary's size.
            assert int.from_bytes(png[16:20], "big") == image.width
            assert int.from_bytes(png[20:24], "big") == image.height
    tables = accumulator(run_dir / "tensorboard").Tensors("eval/table_1")
    assert len(tables) == 2
    table = tables[-1].tensor_proto.string_val[0].decode()
    for policy in ("random", "lawn-mower", "greedy", "rl-deterministic"):
        assert policy in table

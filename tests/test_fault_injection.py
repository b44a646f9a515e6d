"""Fault injection on the real command (`python -m hrjax train --config cpu_test`): kill -9 at
random moments, a truncated newest checkpoint, a second trainer, a corrupt PNG, a NaN batch.

Marked integration: minutes on 2 cores (every process starts JAX; the lives share the
compilation and trace caches, so only the first compiles and traces the step).
experiments/soak_kills.py is the long version.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import soak_kills
from hrjax.train.workdir_lock import LOCK_FILE, read_holder

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.integration

STEPS = 12
EVERY = 3


@pytest.fixture(scope="module")
def cache():
    """The test run's compilation cache (tests/conftest.py): the lives load the program that the
    first of them, or another module's cpu_test trainer, compiled."""
    return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture(scope="module")
def straight(tmp_path_factory, cache):
    """The uninterrupted run every faulty one is compared with."""
    workdir = tmp_path_factory.mktemp("straight") / "run"
    soak_kills.straight_run(workdir, steps=STEPS, checkpoint_every=EVERY, cache=cache)
    return workdir


def train(workdir, cache, *extra, steps=STEPS, wait=True):
    command = soak_kills.train_command(workdir, steps, EVERY, extra)
    kwargs = dict(cwd=REPO, env=soak_kills.trainer_env(cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                  text=True)
    if not wait:
        return subprocess.Popen(command, **kwargs)
    return subprocess.run(command, timeout=1800, **kwargs)


def metrics(workdir, killed: bool = False) -> list[dict]:
    """metrics.jsonl's rows; ``killed``: the writer was killed, its last line may be cut short."""
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    if killed and lines:
        try:
            json.loads(lines[-1])
        except ValueError:
            lines = lines[:-1]
    return [json.loads(line) for line in lines]


def test_kill_9_at_random_moments_leaves_the_result_of_an_uninterrupted_run(tmp_path, straight, cache):
    lives = soak_kills.kill_loop(tmp_path / "run", steps=STEPS, checkpoint_every=EVERY, kills=3, seed=1,
                                 window=2.0, modes=("step", "save", "startup"), cycle=True, cache=cache, logs=tmp_path / "logs")
    killed = [life for life in lives if life["killed"]]
    assert [life["mode"] for life in killed] == ["step", "save", "startup"], lives
    assert lives[-1]["returncode"] == 0 and lives[-1]["last_logged_step"] == STEPS
    comparison = soak_kills.compare_final(tmp_path / "run", straight, STEPS)
    assert comparison["bit_identical"], comparison
    assert comparison["metrics_losses_identical"]
    assert soak_kills.checkpoint_entries(tmp_path / "run")[1] == []  # no unfinished save left
    assert len(soak_kills.checkpoint_entries(tmp_path / "run")[0]) <= 3  # train.keep_checkpoints


def test_a_truncated_newest_checkpoint_resumes_from_the_one_before(tmp_path, straight, cache):
    """The finished straight run with its last checkpoint damaged: the resume falls back to the
    one before, trains the last interval again and ends where the straight run ended."""
    workdir = tmp_path / "run"
    shutil.copytree(straight, workdir)
    meta = workdir / "checkpoints" / str(STEPS) / "meta" / "metadata"
    meta.write_bytes(meta.read_bytes()[:50])
    resumed = train(workdir, cache)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"checkpoint {STEPS} does not restore" in resumed.stderr
    assert f"resuming from step {STEPS - EVERY}" in resumed.stderr
    assert [m["step"] for m in metrics(workdir)] == list(range(1, STEPS + 1))
    assert soak_kills.compare_final(workdir, straight, STEPS)["bit_identical"]


def test_a_second_trainer_is_refused_and_a_corrupt_png_is_skipped_and_counted(tmp_path, straight, cache):
    """One trainer on a world with a corrupt training frame (one process serves both faults): a
    second trainer on its work directory is refused while it trains, and it skips the frame with
    a warning naming it, counts it and trains on."""
    workdir = tmp_path / "run"
    shutil.copytree(straight / "synthetic", workdir / "synthetic")
    frame = sorted((workdir / "synthetic" / "sequences" / "00" / "image_2").glob("*.png"))[4]
    frame.write_bytes(frame.read_bytes()[:200])
    first = train(workdir, cache, steps=1000, wait=False)
    try:
        # Once the first holds the work directory's lock (it takes it before its compile and
        # keeps it to the end), a second must be refused; no step of the first has to run.
        deadline = time.monotonic() + 900
        while (read_holder(workdir / LOCK_FILE).get("pid") != first.pid and first.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.2)
        assert first.poll() is None, first.stderr.read()[-2000:]
        second = train(workdir, cache, steps=1000)
        assert second.returncode == 2
        err = second.stderr.strip().splitlines()
        assert err[-1].startswith("hrjax train: error: work directory") and f"pid {first.pid}" in err[-1]
        assert first.poll() is None  # the first one trains on
        # Six steps pass every one of the world's frames through the loader at least once.
        while soak_kills.logged_step(workdir) < 6 and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert first.poll() is None, first.stderr.read()[-2000:]
    finally:
        first.kill()
        _, stderr = first.communicate()
    warnings = [line for line in stderr.splitlines() if "skipping example" in line]
    assert warnings and all(frame.name in line for line in warnings)
    lines = [m for m in metrics(workdir, killed=True) if m["step"] <= 6]
    assert lines[-1]["data/skipped"] >= 1 and [m["step"] for m in lines] == list(range(1, 7))


def test_a_nan_batch_is_skipped_by_the_real_step(tmp_path, straight):
    """The full objective of cpu_test on a batch with NaN pixels: the step changes nothing and
    counts it; the steps around it train."""
    from hrjax.config import load_config
    from hrjax.data.pipeline import BatchIterator
    from hrjax.train.loop import build_source, train as train_loop

    config = load_config("cpu_test", ["train.num_steps=3", "train.checkpoint_every=100", "data.num_threads=1"])
    workdir = tmp_path / "run"
    shutil.copytree(straight / "synthetic", workdir / "synthetic")
    source = build_source(config, workdir)
    poisoned = BatchIterator(source, config.train.batch_size, seed=config.train.seed).examples(1)[0][0]

    class NaNOnce:
        """The first load of ``poisoned`` (in the second batch; one loader thread) has NaN pixels."""

        loads = 0

        def __len__(self):
            return len(source)

        def load(self, index, flip=False):
            example = source.load(index, flip)
            if index == poisoned:
                NaNOnce.loads += 1
                if NaNOnce.loads == 1:
                    example["target"] = np.full_like(example["target"], np.nan)
            return example

    result = train_loop(config, workdir, source=NaNOnce(), progress=False, async_checkpoints=False)
    lines = metrics(workdir)
    assert [m["train/skipped_steps"] for m in lines] == [0, 1, 1]
    assert np.isfinite(lines[0]["loss"]) and np.isfinite(lines[2]["loss"]) and not np.isfinite(lines[1]["loss"])
    assert result.step == 3

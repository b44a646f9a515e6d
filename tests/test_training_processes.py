"""``hrjax train`` as real processes: one device and two hosts of two devices each train alike;
the command's output, resuming, and a model that does not fit the checkpoint.

The hosts meet through ``JAX_COORDINATOR_ADDRESS`` on 127.0.0.1 and run their collectives
through gloo; every host enumerates the same global batches and loads its half of each, process 0
writes the metrics, and the checkpoint they write together resumes in a single process on one
device. The augmentation's default (Telea) filler calls the host through
``hrjax.kernels.host_callback``: jax.pure_callback deadlocked a step on several CPU devices.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
STEPS = 2
# float32: the synchronised BatchNorm sums in another order, a few auto-mask comparisons near
# ties flip, and Adam's first update turns that rounding into 1e-4-level changes. A wrong shard,
# key or statistic would be off by far more.
RTOL = 1e-3
COMPARED = ("loss", "unsupervised", "augment", "photometric", "geometry", "aug/hit_fraction")


def command(workdir: Path, world: Path, *, steps: int = STEPS, devices: int = 1, progress: bool = False,
            overrides: tuple[str, ...] = ()) -> list[str]:
    # batch 4: it splits over the two hosts' four devices
    return [sys.executable, "-m", "hrjax", "train", "--config", "cpu_test", "--workdir", str(workdir),
            "--steps", str(steps), "--devices", str(devices), *([] if progress else ["--no-progress"]),
            "--set", f"data.root={world}", "train.batch_size=4", *overrides]


def environment(**extra: str) -> dict:
    # The test run's compilation cache and unoptimised compiles come with os.environ
    # (tests/conftest.py): a resume on one device loads the program the one-device run compiled.
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", **extra)
    return env


def start(cmd: list[str], **env: str) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=REPO, env=environment(**env), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(processes: dict[str, subprocess.Popen]) -> dict[str, subprocess.CompletedProcess]:
    """Waits for every process (a deadlocked step aborts after XLA's rendezvous timeout or hangs:
    bounded); a failed one fails the test with its stderr."""
    done = {}
    try:
        for name, process in processes.items():
            out, err = process.communicate(timeout=900)
            done[name] = subprocess.CompletedProcess(process.args, process.returncode, out, err)
    finally:
        for process in processes.values():
            process.kill()
    return done


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, env=environment(), capture_output=True, text=True, timeout=900)


def metrics(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory, synthetic_world) -> Path:
    """The test run's world with its first frame corrupt: pair 0 (frames 0 and 1) cannot be read.
    In the runs' two steps only host 1 meets it (asserted below), so the hosts' ``data/skipped``
    equals the one-device run's only if they count the union of what each skipped."""
    copy = tmp_path_factory.mktemp("world")
    shutil.copytree(synthetic_world, copy / synthetic_world.name)
    shutil.copytree(synthetic_world.with_name(synthetic_world.name + "_test"),
                    copy / (synthetic_world.name + "_test"))
    frame = sorted((copy / synthetic_world.name / "sequences" / "00" / "image_2").glob("*.png"))[0]
    frame.write_bytes(frame.read_bytes()[:200])
    return copy / synthetic_world.name


def pairs_loaded(world: Path, host: int, hosts: int) -> set[int]:
    """The pair indices ``host`` of ``hosts`` loads in the runs' STEPS batches."""
    from hrjax.config import load_config
    from hrjax.data.pipeline import BatchIterator
    from hrjax.train.loop import build_source

    config = load_config("cpu_test", [f"data.root={world}", "train.batch_size=4"])
    iterator = BatchIterator(build_source(config, world.parent), 4, seed=config.train.seed, shard=(host, hosts),
                             flip=config.data.flip)
    try:
        return {index for position in range(STEPS) for index, _ in iterator.examples(position)}
    finally:
        iterator.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, world):
    """Three processes at once: one device (with the progress bar) and two hosts with two devices
    each. {name: (work directory, CompletedProcess)}.

    No one-process two-device run: each host is one (``--devices 2``, its two local devices in
    the mesh), the batch reaches the devices through the same ``shard_batch``, and
    tests/test_multidevice.py compares the real objective on one and two devices of one process
    in float64."""
    assert 0 in pairs_loaded(world, 1, 2) and 0 not in pairs_loaded(world, 0, 2)
    base = tmp_path_factory.mktemp("processes")
    coordinator = f"127.0.0.1:{free_port()}"
    processes = {
        "one": start(command(base / "one", world, progress=True)),
        **{f"host{i}": start(command(base / "hosts", world, devices=2),
                             JAX_COORDINATOR_ADDRESS=coordinator,
                             JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)) for i in range(2)},
    }
    done = finish(processes)
    for name, proc in done.items():
        assert proc.returncode == 0, f"{name}:\n{proc.stderr[-4000:]}"
    workdirs = {"one": base / "one", "host0": base / "hosts", "host1": base / "hosts"}
    return {name: (workdirs[name], proc) for name, proc in done.items()}


def test_one_device_run_logs_checkpoints_and_prints_the_final_loss(runs):
    workdir, proc = runs["one"]
    last_line = proc.stdout.strip().splitlines()[-1]
    assert last_line.startswith("final loss: ")
    final_loss = float(last_line.split(": ")[1])
    assert math.isfinite(final_loss)
    assert "train:" in proc.stderr and "loss=" in proc.stderr  # the tqdm bar and its loss
    lines = metrics(workdir)
    assert [line["step"] for line in lines] == [1, 2]
    assert lines[-1]["loss"] == pytest.approx(final_loss, rel=1e-5)
    for key in ("photometric", "geometry", "smooth", "total", "augment", "steps_per_sec", "skipped"):
        assert key in lines[-1], key
    assert lines[-1]["skipped"] == 0 and lines[-1]["augment/active"] == 1.0
    assert all(line["aug/telea_ms"] > 0 for line in lines)  # the host callback ran
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["2"]
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["name"] == "cpu_test" and saved["train"]["num_steps"] == 2 and saved["train"]["batch_size"] == 4
    assert saved["augment"]["filler"] == "telea" and saved["model"]["num_pose_nets"] == 2


def test_two_hosts_of_two_devices_train_like_one_device(runs):
    one = metrics(runs["one"][0])
    many = metrics(runs["host0"][0])
    assert [m["step"] for m in many] == [m["step"] for m in one] == [1, 2]  # written once, by process 0
    for a, b in zip(one, many):
        for key in COMPARED:
            assert b[key] == pytest.approx(a[key], rel=RTOL), (a["step"], key)
        assert b["data/skipped"] == a["data/skipped"] == 1, a["step"]  # the corrupt pair 0
    assert "skipping example 0" in runs["host1"][1].stderr
    assert "skipping example 0" not in runs["host0"][1].stderr
    assert sorted(p.name for p in (runs["host0"][0] / "checkpoints").iterdir()) == ["2"]


def test_the_hosts_checkpoint_resumes_in_one_process_on_one_device(runs, tmp_path, world):
    workdir = tmp_path / "hosts"
    shutil.copytree(runs["host0"][0], workdir)
    resumed = run(command(workdir, world, steps=3))
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert "resuming from step 2" in resumed.stderr
    assert [m["step"] for m in metrics(workdir)] == [1, 2, 3]


def test_resuming_a_finished_run_trains_nothing_and_a_mismatched_model_is_refused(runs, tmp_path, world):
    workdir = tmp_path / "one"
    shutil.copytree(runs["one"][0], workdir)
    last_line = runs["one"][1].stdout.strip().splitlines()[-1]
    again = run(command(workdir, world))
    assert again.returncode == 0, again.stderr[-4000:]
    assert "resuming from step 2" in again.stderr
    assert again.stdout.strip().splitlines()[-1] == last_line
    assert len(metrics(workdir)) == 2

    other = run(command(workdir, world, steps=4, overrides=("model.num_pose_nets=1",)))
    assert other.returncode == 2
    err = other.stderr.strip().splitlines()[-1]
    assert err.startswith("hrjax train: error: work directory ")
    assert str(workdir) in err and "model.num_pose_nets is 2 in the checkpoint, 1 in the config" in err
    assert "Traceback" not in other.stderr
    assert [line["step"] for line in metrics(workdir)] == [1, 2]  # untouched

"""hrjax train on the command line: errors, --devices before JAX starts, an end-to-end run with
resume and a mismatched model (the end-to-end part is slow: it compiles the full objective)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hrjax.cli import main

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "model.width=0.0625", "data.height=32", "data.width=64", "data.synthetic_sequences=1",
    "data.synthetic_frames=6", "train.batch_size=2", "train.log_every=1", "train.checkpoint_every=2",
    "model.num_pose_nets=1", "loss.num_scales=1",  # a smaller graph to compile
]


def hrjax(*args: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    # Compile time dominates these runs; the numerics checked here do not depend on it.
    env.update(JAX_PLATFORMS="cpu", JAX_DISABLE_MOST_OPTIMIZATIONS="1", **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "hrjax", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=1800)


@pytest.mark.parametrize("args, fragment", [
    (["--config", "no_such_config"], "unknown config 'no_such_config'"),
    (["--config", "cpu_tiny", "--set", "train.batch_size=x"], "--set train.batch_size=x"),
    (["--config", "cpu_tiny", "--set", "loss.alpha=1"], "unknown config key"),
    (["--config", "cpu_tiny", "--steps", "-3"], "--steps -3"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, capsys, args, fragment):
    assert main(["train", *args, "--workdir", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hrjax train: error: ") and fragment in err
    assert "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()


def test_devices_are_requested_before_jax_starts():
    """Importing the command and the train package leaves JAX uninitialised, so --devices can
    still fake CPU devices; a second request after start-up changes nothing."""
    code = (
        "import hrjax.commands.train, hrjax.train, hrjax.train.loop\n"
        "from hrjax.train.distributed import request_cpu_devices, make_data_mesh\n"
        "request_cpu_devices(3)\n"
        "import jax\n"
        "assert len(jax.devices()) == 3, jax.devices()\n"
        "assert make_data_mesh(2).devices.size == 2\n"
        "request_cpu_devices(5)\n"
        "assert len(jax.devices()) == 3\n"
        "from hrjax.errors import HrjaxError\n"
        "try:\n    make_data_mesh(5)\nexcept HrjaxError as e:\n    print(e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "--devices 5: 3 cpu device(s) available" in proc.stdout


def test_metrics_go_to_tensorboard_when_a_writer_is_installed(tmp_path, monkeypatch):
    """With tensorboardX importable, every logged value is also a TensorBoard scalar."""
    import types

    from hrjax.train.loop import MetricsLog

    calls = []

    class SummaryWriter:
        def __init__(self, logdir):
            calls.append(("open", logdir))

        def add_scalar(self, name, value, step):
            calls.append((name, value, step))

        def flush(self):
            calls.append(("flush",))

        def close(self):
            calls.append(("close",))

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=SummaryWriter))
    with MetricsLog(tmp_path, resume_step=0) as log:
        log.write({"step": 3, "loss": 0.5, "photometric": 0.25})
    assert calls[0] == ("open", str(tmp_path / "tensorboard"))
    assert ("loss", 0.5, 3) in calls and ("photometric", 0.25, 3) in calls
    assert calls[-2:] == [("flush",), ("close",)]
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 3, "loss": 0.5, "photometric": 0.25}


def test_metrics_of_steps_after_the_checkpoint_are_dropped_on_resume(tmp_path):
    from hrjax.train.loop import MetricsLog

    lines = [json.dumps({"step": s, "loss": float(s)}) for s in (1, 2, 3, 4)] + ['{"step": 5, "lo']
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    with MetricsLog(tmp_path, resume_step=2) as log:
        log.write({"step": 3, "loss": 30.0})
    assert [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [
        {"step": 1, "loss": 1.0}, {"step": 2, "loss": 2.0}, {"step": 3, "loss": 30.0}]


def read_metrics(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow  # renders the synthetic world and compiles the full objective (minutes on 2 busy cores)
def test_train_resume_and_mismatch_end_to_end(tmp_path):
    workdir = tmp_path / "run"
    base = ["train", "--config", "cpu_tiny", "--workdir", str(workdir), "--set", *TINY]
    first = hrjax(*base, "--steps", "2", "--devices", "2")
    assert first.returncode == 0, first.stderr[-4000:]
    last_line = first.stdout.strip().splitlines()[-1]
    assert last_line.startswith("final loss: ")
    final_loss = float(last_line.split(": ")[1])
    assert math.isfinite(final_loss)
    assert "train:" in first.stderr and "loss=" in first.stderr  # the tqdm bar and its loss
    lines = read_metrics(workdir)
    assert [line["step"] for line in lines] == [1, 2]
    assert lines[-1]["loss"] == pytest.approx(final_loss, rel=1e-5)
    for key in ("photometric", "geometry", "smooth", "total", "augment", "steps_per_sec", "skipped"):
        assert key in lines[-1], key
    assert lines[-1]["skipped"] == 0 and lines[-1]["augment/active"] == 1.0
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["2"]
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["model"]["width"] == 0.0625 and saved["train"]["num_steps"] == 2
    assert (workdir / "synthetic" / "sequences" / "00").is_dir()

    # Resuming a finished run restores the newest checkpoint and trains nothing more.
    again = hrjax(*base, "--steps", "2", "--no-progress")
    assert again.returncode == 0, again.stderr[-4000:]
    assert "resuming from step 2" in again.stderr
    assert again.stdout.strip().splitlines()[-1] == last_line
    assert len(read_metrics(workdir)) == 2

    other = hrjax(*base, "model.num_pose_nets=2", "--steps", "4")
    assert other.returncode == 2
    err = other.stderr.strip().splitlines()[-1]
    assert err.startswith("hrjax train: error: work directory ")
    assert str(workdir) in err and "model.num_pose_nets is 1 in the checkpoint, 2 in the config" in err
    assert "Traceback" not in other.stderr
    assert [line["step"] for line in read_metrics(workdir)] == [1, 2]  # untouched

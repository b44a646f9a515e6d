"""hrjax train on the command line: one-line errors, --devices before JAX starts
(tests/test_training_processes.py runs the command end to end)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hrjax.cli import main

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


@pytest.mark.integration  # a subprocess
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

"""N fake CPU devices reproduce one device on the same global batch (shard_map and pmap).

The comparisons run in a subprocess (tests/_multidevice_worker.py) because the number of fake
CPU devices is fixed when JAX initialises. Plain SGD makes the parameter update proportional to
the gradient, so equal parameters mean equal averaged gradients; Adam is checked too (with a
model whose every gradient is non-zero: Adam turns a zero gradient's rounding noise into a
full-size step, e.g. for a conv bias followed by BatchNorm, which no test tolerance could
honestly cover).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

WORKER = Path(__file__).resolve().parent / "_multidevice_worker.py"
RTOL, ATOL = 1e-5, 1e-6  # float32 reductions in another order


def run_worker(tmp_path: Path, mode: str) -> dict[str, np.ndarray]:
    out = tmp_path / f"{mode}.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(WORKER), str(out), mode], env=env,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with np.load(out) as data:
        return dict(data)


def assert_same_run(result, name, reference, rtol=RTOL, atol=ATOL):
    for part in ("loss", "params", "stats", "opt"):
        np.testing.assert_allclose(result[f"{name}_{part}"], result[f"{reference}_{part}"],
                                   rtol=rtol, atol=atol, err_msg=f"{name} vs {reference}: {part}")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return run_worker(tmp_path_factory.mktemp("multidevice"), "tiny")


@pytest.mark.integration  # a subprocess
def test_training_moved_the_parameters(tiny):
    # Otherwise equal parameters would prove nothing.
    assert np.abs(tiny["sm1_sgd_params"] - tiny["sm1_adam_params"]).max() > 1e-3
    assert tiny["sm1_sgd_loss"][0] != tiny["sm1_sgd_loss"][1]


@pytest.mark.integration  # a subprocess
@pytest.mark.parametrize("devices", [2, 4])
def test_shard_map_reproduces_one_device(tiny, devices):
    assert_same_run(tiny, f"sm{devices}_sgd", "sm1_sgd")


@pytest.mark.integration  # a subprocess
def test_adam_on_four_devices_reproduces_one_device(tiny):
    assert_same_run(tiny, "sm4_adam", "sm1_adam")


@pytest.mark.integration  # a subprocess
def test_pmap_runs_the_same_body(tiny):
    assert float(tiny["pmap4_sgd_device_spread"]) == 0.0
    assert_same_run(tiny, "pmap4_sgd", "sm1_sgd")


@pytest.mark.integration  # a subprocess
def test_unsynchronised_batchnorm_differs(tiny):
    """The control: per-device statistics on 4 devices are not the one-device statistics, so the
    equalities above do test the synchronised BatchNorm."""
    for part in ("loss", "params", "stats"):
        with pytest.raises(AssertionError):
            np.testing.assert_allclose(tiny[f"sm4_sgd_nosync_{part}"], tiny[f"sm1_sgd_{part}"],
                                       rtol=RTOL, atol=ATOL)


@pytest.mark.integration  # a subprocess
def test_one_compilation(tiny):
    assert int(tiny["traces"]) == 1


def test_batch_must_split_over_devices():
    from hrjax.errors import HrjaxError
    from hrjax.train.distributed import check_batch_split, make_data_mesh

    check_batch_split(3, make_data_mesh(1))

    class FourDevices:
        class devices:
            size = 4

    with pytest.raises(HrjaxError, match="train.batch_size 6 does not split over 4 devices"):
        check_batch_split(6, FourDevices)


def test_hosts_together_load_the_batches_of_one_host():
    """Each of 3 hosts loads its third of every global batch; side by side they are the batches
    one host loads, epoch boundaries included."""
    from hrjax.data.pipeline import BatchIterator

    class Numbers:
        def __len__(self):
            return 10

        def load(self, index, flip=False):
            return {"index": np.array(index), "flip": np.array(flip)}

    with BatchIterator(Numbers(), 6, seed=3) as one:
        single = [next(one) for _ in range(4)]
    hosts = [BatchIterator(Numbers(), 6, seed=3, shard=(p, 3)) for p in range(3)]
    try:
        for batch in single:
            parts = [next(h) for h in hosts]
            for key in ("index", "flip"):
                np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), batch[key])
    finally:
        for h in hosts:
            h.close()
    from hrjax.errors import HrjaxError

    with pytest.raises(HrjaxError, match="split evenly over the hosts"):
        BatchIterator(Numbers(), 4, seed=0, shard=(0, 3))


def test_distributed_initialisation_only_when_asked(monkeypatch):
    import jax

    from hrjax.train.distributed import maybe_initialize_distributed

    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert not maybe_initialize_distributed({})
    assert maybe_initialize_distributed(
        {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"})
    assert maybe_initialize_distributed({"HRJAX_DISTRIBUTED": "1"})
    assert calls == [dict(coordinator_address="10.0.0.1:1234", num_processes=2, process_id=1), {}]
    assert jax.config.jax_cpu_collectives_implementation == "gloo"  # CPU collectives across processes


@pytest.mark.integration  # compiles the full objective twice
def test_objective_two_devices_reproduce_one(tmp_path):
    """The real loss (both directions, 2 levels, 2 scales, masks) and the HRModel's BatchNorms:
    its batch means split evenly over shards, so 2 devices give the 1-device update. In float64
    (the worker's objective mode), so that reduction order alone cannot reach the tolerance."""
    result = run_worker(tmp_path, "objective")
    assert str(result["sm1_sgd_param_dtype"]) == str(result["sm2_sgd_param_dtype"]) == "float64"
    assert np.all(np.isfinite(result["sm1_sgd_loss"])) and result["sm1_sgd_loss"][0] != result["sm1_sgd_loss"][1]
    assert_same_run(result, "sm2_sgd", "sm1_sgd", rtol=1e-10, atol=1e-12)

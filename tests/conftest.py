"""Shared fixtures. Real KITTI samples are read from ../shared (never copied into the repo)."""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def suite_compilation_cache() -> Path:
    """The compilation cache of this checkout's tests on this machine (outside the repository)."""
    from hrjax.compilation_cache import machine_tag

    checkout = hashlib.sha256(str(REPO_ROOT).encode()).hexdigest()[:10]
    return Path(tempfile.gettempdir()) / f"hrjax-tests-{checkout}" / machine_tag()


# Compile time dominates this suite on CPU; what the tests check does not depend on XLA's
# optimisation passes. HRJAX_TEST_OPTIMIZED=1 runs the suite with them. Set before JAX is
# imported, so that the processes the tests start compile alike.
if os.environ.get("HRJAX_TEST_OPTIMIZED") != "1":
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
# One persistent compilation cache for the tests, the pytest-xdist workers and every process
# they start (which inherit the variable): a program the integration tier's trainers, resumes
# and fault-injection lives share is compiled once. JAX keys an entry on the program, its
# compile options and the versions, so a changed program compiles again; a user's own cache
# is never touched (HRJAX_COMPILATION_CACHE=0: the commands leave JAX's setting as it is).
# tests/test_compilation_cache.py runs its processes without it, in folders of their own.
# Delete the folder to start cold; it holds a few MB per program.
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(suite_compilation_cache())
os.environ["HRJAX_COMPILATION_CACHE"] = "0"
# Every program is kept, not only those that took a second to compile (JAX's default): most of
# the suite's programs compile in a fraction of a second each, many of them again and again
# across tests, workers and runs (README: what it saves). JAX writes no program that holds a
# Python host callback; the hrjax host callback names its function by a key
# (tests/test_compilation_cache.py), so a loaded program calls this process's function.
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
# The trace cache (hrjax.trace_cache, off by default): the trainer processes of one run, such as
# the fault-injection lives, load the traced step instead of tracing it again.
os.environ["HRJAX_TRACE_CACHE"] = "1"

import jax  # noqa: E402
import pytest  # noqa: E402

from benchmarks.common import kitti_samples_dir  # noqa: E402

if os.environ.get("HRJAX_TEST_OPTIMIZED") != "1":
    jax.config.update("jax_disable_most_optimizations", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def shared_folder(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """A folder made once per test run and shared by its pytest-xdist workers.

    The first worker to ask runs ``build(folder)`` under a file lock; the others wait and reuse
    it. A build that fails leaves no folder behind, so the next one asking tries again.
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, above the workers' own
    folder = base / name
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / ".complete").exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            try:
                build(folder)
            except BaseException:
                shutil.rmtree(folder, ignore_errors=True)
                raise
            (folder / ".complete").touch()
    return folder


# The trained run of the integration tier: cpu_test as `hrjax demo` trains it, two steps, a
# held-out evaluation before the first step and after each.
TRAINED_RUN_STEPS = 2
TRAINED_RUN_TEST_FRAMES = 6


def trained_run_config(*overrides: str):
    """The config the shared trained run was trained with (``hrjax demo --config cpu_test``)."""
    from hrjax.commands.demo import demo_config

    return demo_config("cpu_test", list(overrides), TRAINED_RUN_STEPS, TRAINED_RUN_TEST_FRAMES, eval_every=1)


@pytest.fixture(scope="session")
def synthetic_world(tmp_path_factory) -> Path:
    """cpu_test's synthetic world: its training drive at ``root`` and its held-out drive beside
    it, rendered once per test run (``data.root=<this>``)."""

    def build(folder: Path) -> None:
        from hrjax.eval.heldout import heldout_set
        from hrjax.train.loop import ensure_synthetic

        config = trained_run_config(f"data.root={folder / 'synthetic'}")
        ensure_synthetic(config, folder)
        heldout_set(config, folder)  # renders the held-out drive

    return shared_folder(tmp_path_factory, "synthetic_world", build) / "synthetic"


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, synthetic_world) -> Path:
    """A work directory as ``hrjax demo --config cpu_test --steps 2 --eval-every 1`` trains it
    (config.json, checkpoints/2, metrics.jsonl with held-out evaluations at steps 0, 1, 2), and
    ``final_state.npz``: the trained parameters and BatchNorm statistics as training left them.
    Trained once per test run, in-process. Copy it before changing it."""

    def build(folder: Path) -> None:
        import numpy as np

        from hrjax.train.checkpoint import flatten_state
        from hrjax.train.loop import train

        config = trained_run_config(f"data.root={synthetic_world}")
        result = train(config, folder / "run", progress=False)
        arrays = {f"params/{k}": v for k, v in flatten_state(result.state.params).items()}
        arrays.update({f"batch_stats/{k}": v for k, v in flatten_state(result.state.batch_stats).items()})
        np.savez(folder / "final_state.npz", **{k: np.asarray(v) for k, v in arrays.items()})

    return shared_folder(tmp_path_factory, "trained_run", build) / "run"


def _implementations() -> list:
    """"xla" (what GPUs and TPUs run) and, where a C++ compiler exists, "cpu_kernels"."""
    from hrjax import kernels

    if not kernels.enabled_by_env():
        marks = pytest.mark.skip(reason=f"{kernels.ENV_SWITCH}=0: the pure-JAX path only")
    elif kernels.compiler() is None:
        marks = pytest.mark.skip(reason="no C++ compiler: the kernels cannot be built")
    else:
        marks = ()
    return ["xla", pytest.param("cpu_kernels", marks=marks)]


IMPLEMENTATIONS = _implementations()


@pytest.fixture(params=IMPLEMENTATIONS)
def implementation(request) -> str:
    """Each geometry op's two implementations: a test that takes this runs once per variant."""
    return request.param


@pytest.fixture(scope="session")
def kitti_samples() -> Path:
    """The real KITTI sample files (``benchmarks.common.kitti_samples_dir``, which the studies read
    too); the test is skipped without them."""
    path = kitti_samples_dir()
    if not (path / "README.txt").exists():
        pytest.skip(f"real KITTI samples not found at {path}")
    return path


# Modules whose code runs on the C++ kernels on CPU and on pure JAX on GPU/TPU: the README's test
# command runs them a second time with HRJAX_CPU_KERNELS=0 (`pytest -m accelerator_path`), so
# the code accelerators run is tested on every change too.
# The warps' own tests take the ``implementation`` fixture instead and run both variants here; a
# test that names its implementation is not run again (the rerun would repeat it exactly).
ACCELERATOR_PATH_MODULES = {
    "test_losses",
    "test_objective", "test_stop_depth", "test_refinement", "test_augment_holes", "test_augment_loss",
    "test_augment_view", "test_train_step", "test_jax_util", "test_official_reduction",
}
# Not test_augment_shard: it runs the Telea host callback on 2 CPU devices, which needs the
# kernels' FFI callback (jax.pure_callback deadlocks there; hrjax.kernels.host_callback).


# The costliest modules, costliest first (from CI's --durations). pytest-xdist hands whole files
# to its workers in collection order (`--dist loadfile --no-loadscope-reorder` in pyproject.toml):
# the long ones start first and the short ones fill in at the end, so that no worker is left
# alone with a four-minute file (xdist's own order, by test count, put the one-test files last).
# On 2 cores the suite is bound by the CPU either way (README: measured). A module not listed
# keeps its place after these.
COSTLIEST_MODULES = (
    # integration tier
    # While test_training_processes's three trainers start, the other worker runs files that
    # train no cpu_test (test_multidevice .. test_host_callback, about 200 s), so that the
    # fault-injection runs after them load the programs the one-device trainer compiled instead
    # of compiling them at the same time. test_learning, 500 steps, after the three trainers:
    # second in the list, it ran 1.7x longer beside them.
    "test_training_processes", "test_multidevice", "test_stop_depth", "test_host_callback",
    "test_fault_injection", "test_learning", "test_cli_predict", "test_study", "test_compilation_cache",
    "test_inference", "test_demo",
    # everyday tier
    "test_official_augmentation", "test_objective", "test_inverse_warp", "test_augment_loss",
    "test_refinement", "test_models", "test_official_reduction", "test_train_step", "test_jax_util",
)


def _module_name(item) -> str:
    return item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else ""


def _names_its_implementation(item) -> bool:
    """The test runs one named implementation ("xla", "cpu_kernels"), whatever HRJAX_CPU_KERNELS says."""
    callspec = getattr(item, "callspec", None)
    return callspec is not None and isinstance(callspec.params.get("implementation"), str)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _module_name(item) in ACCELERATOR_PATH_MODULES and not _names_its_implementation(item):
            item.add_marker(pytest.mark.accelerator_path)
    rank = {name: i for i, name in enumerate(COSTLIEST_MODULES)}
    items.sort(key=lambda item: rank.get(_module_name(item), len(rank)))  # stable: a module's own order stays


def pytest_report_header(config):
    from hrjax.kernels import enabled_by_env

    path = "C++ kernels where they build" if enabled_by_env() else "pure JAX (HRJAX_CPU_KERNELS=0)"
    return f"hrjax CPU warps and losses: {path}"

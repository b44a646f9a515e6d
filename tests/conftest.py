"""Shared fixtures. Real KITTI samples are read from ../shared (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

# Compile time dominates this suite on CPU; what the tests check does not depend on XLA's
# optimisation passes. HRJAX_TEST_OPTIMIZED=1 runs the suite with them.
if os.environ.get("HRJAX_TEST_OPTIMIZED") != "1":
    jax.config.update("jax_disable_most_optimizations", True)

REPO_ROOT = Path(__file__).resolve().parents[1]


def kitti_samples_dir() -> Path:
    """The folder of real KITTI sample files: $HRJAX_KITTI_SAMPLES, else ../shared/data/kitti_samples."""
    env = os.environ.get("HRJAX_KITTI_SAMPLES")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data" / "kitti_samples"


@pytest.fixture(scope="session")
def kitti_samples() -> Path:
    path = kitti_samples_dir()
    if not (path / "README.txt").exists():
        pytest.skip(f"real KITTI samples not found at {path}")
    return path

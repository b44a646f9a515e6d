"""On an accelerator: its warp kernels against the CPU's on a KITTI-sized batch
(``benchmarks.gpu_check``). ``pytest -m gpu`` on a machine with a GPU or TPU; skipped elsewhere."""

from __future__ import annotations

import jax
import pytest

pytestmark = pytest.mark.gpu


def test_the_accelerator_warps_agree_with_the_cpu(capsys):
    if jax.devices()[0].platform == "cpu":
        pytest.skip("no accelerator: benchmarks.gpu_check compares one with the CPU")
    from benchmarks.gpu_check import main

    code = main([])
    out = capsys.readouterr().out
    assert code == 0, out  # every difference within its tolerance (printed per quantity)
    assert "FAIL" not in out

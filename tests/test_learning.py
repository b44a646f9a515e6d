"""A short regression check that the method learns (experiments/stability.py has the evidence).

500 steps of ``cpu_ablation`` shrunk to 32x96 (quarter-width networks, M = 2, augmentation on)
with the shipped defaults must bring the held-out depth error well below a constant depth's, and
the depth maps must not be flat. With the paper text's literal loss weights (alpha_2 = 0.1 for L^GC) the
DepthNet collapsed to flat maps within 250 steps and stayed at the constant-depth error.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.integration  # a real training run with XLA's optimisations on
def test_held_out_depth_error_falls_well_below_a_constant_depth(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_DISABLE_MOST_OPTIMIZATIONS")}
    env["JAX_PLATFORMS"] = "cpu"
    workdir = tmp_path / "run"
    cmd = [sys.executable, "-m", "hrjax", "train", "--config", "cpu_ablation", "--workdir", str(workdir),
           "--steps", "500", "--no-progress", "--set", "data.height=32", "data.width=96", "train.eval_every=500",
           "data.synthetic_frames=30", "data.eval_frames=20", "augment.filler=diffuse"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/abs_rel" in r]
    assert [r["step"] for r in evals] == [0, 500]

    from hrjax.data import read_depth
    from hrjax.eval import depth_metrics, mean_depth_metrics

    test_root = tmp_path / "run" / "synthetic_test"
    gts = [read_depth(test_root, "00", i) for i in range(20)]
    constant = mean_depth_metrics([depth_metrics(gt, np.ones_like(gt)) for gt in gts])["abs_rel"]
    untrained, trained = evals[0]["eval/abs_rel"], evals[-1]["eval/abs_rel"]
    assert untrained > 0.95 * constant  # a fresh DepthNet is nearly constant
    assert trained < 0.8 * constant, (trained, constant)
    spread = [r["depth/spread"] for r in rows if "depth/spread" in r][-5:]
    assert min(spread) > 0.05, spread  # structured depth maps, not the flat collapse

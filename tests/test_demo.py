"""hrjax demo end to end at toy sizes: files, report structure, the baselines' exact values.

The claim that a trained model beats the untrained one and the baselines is measured by running
``hrjax demo`` with its default budget (see the README); two training steps cannot show it.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from conftest import TRAINED_RUN_STEPS, TRAINED_RUN_TEST_FRAMES

from hrjax.cli import main
from hrjax.data import read_depth, read_poses
from hrjax.eval import depth_metrics, mean_depth_metrics
from hrjax.eval.heldout import DEPTH_KEYS, POSE_KEYS, synthetic_test_root


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory, trained_run, synthetic_world):
    """``hrjax demo`` on a copy of the shared trained run: it resumes at its last step, trains
    nothing more and writes the report."""
    workdir = tmp_path_factory.mktemp("demo") / "run"
    shutil.copytree(trained_run, workdir)
    rc = main(["demo", "--config", "cpu_test", "--workdir", str(workdir), "--steps", str(TRAINED_RUN_STEPS),
               "--minutes", "30", "--test-frames", str(TRAINED_RUN_TEST_FRAMES), "--eval-every", "1",
               "--no-progress", "--set", f"data.root={synthetic_world}"])
    assert rc == 0
    return workdir, json.loads((workdir / "report.json").read_text())


@pytest.mark.integration
def test_demo_writes_the_report(demo_run):
    workdir, report = demo_run
    for name in ("report.md", "report.json", "depth.png", "trajectory.png", "loss.png", "eval.png"):
        assert (workdir / name).is_file(), name
    for name in ("depth.png", "trajectory.png", "loss.png", "eval.png"):
        image = cv2.imread(str(workdir / name))
        assert image is not None and image.shape[0] > 100 and image.std() > 1, name
    assert set(report["depth"]) == set(report["pose"]) == {"untrained", "trained", "baseline"}
    for model in ("untrained", "trained", "baseline"):
        assert all(np.isfinite(report["depth"][model][k]) for k in DEPTH_KEYS), model
        assert all(np.isfinite(report["pose"][model][k]) for k in POSE_KEYS), model
        assert report["depth"][model]["num_images"] == TRAINED_RUN_TEST_FRAMES
    assert report["run"]["steps"] == 2 and (workdir / "checkpoints" / "2").is_dir()
    # two steps of Adam changed the model: its numbers are not the untrained ones
    assert report["depth"]["trained"]["abs_rel"] != report["depth"]["untrained"]["abs_rel"]
    text = (workdir / "report.md").read_text()
    assert "| trained |" in text and "abs_rel" in text and "ate" in text
    # held-out evaluations during training (--eval-every 1): before the first step and after each
    assert [r["step"] for r in report["evaluations"]] == [0, 1, 2]
    assert report["evaluations"][0]["eval/abs_rel"] == pytest.approx(report["depth"]["untrained"]["abs_rel"])
    assert report["evaluations"][-1]["eval/abs_rel"] == pytest.approx(report["depth"]["trained"]["abs_rel"])
    assert report["lowest"]["eval/abs_rel"] == min(r["eval/abs_rel"] for r in report["evaluations"])
    assert "lowest abs_rel: step" in text and "last: step 2" in text
    summary = report["summary"]
    assert summary["abs_rel_vs_untrained"] == pytest.approx(
        1 - report["depth"]["trained"]["abs_rel"] / report["depth"]["untrained"]["abs_rel"])


@pytest.mark.integration
def test_demo_baselines_against_the_exact_ground_truth(demo_run, synthetic_world):
    workdir, report = demo_run
    test_root = synthetic_test_root(synthetic_world)
    gts = [read_depth(test_root, "00", i) for i in range(TRAINED_RUN_TEST_FRAMES)]
    # a constant prediction, median-scaled, is the median of the valid ground truth
    expected = mean_depth_metrics([depth_metrics(gt, np.full_like(gt, 7.0)) for gt in gts])
    for key in DEPTH_KEYS:
        assert report["depth"]["baseline"][key] == pytest.approx(expected[key], rel=1e-9), key
    # the zero-motion trajectory, 7-DoF aligned, sits at the mean position: ATE = spread of positions
    xyz = read_poses(test_root / "poses" / "00.txt")[:, :3, 3]
    spread = np.sqrt(np.mean(np.sum((xyz - xyz.mean(0)) ** 2, axis=1)))
    assert report["pose"]["baseline"]["ate"] == pytest.approx(spread, rel=1e-9)
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    assert report["pose"]["baseline"]["rpe_trans"] == pytest.approx(step.mean(), rel=1e-9)
    # the test drive is another world than the training drive
    train_image = cv2.imread(str(synthetic_world / "sequences/00/image_2/000000.png"))
    test_image = cv2.imread(str(test_root / "sequences/00/image_2/000000.png"))
    assert np.abs(train_image.astype(int) - test_image.astype(int)).mean() > 5


def test_demo_errors_are_one_line(tmp_path, capsys):
    assert main(["demo", "--workdir", str(tmp_path), "--minutes", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--minutes" in err
    assert main(["demo", "--workdir", str(tmp_path), "--config", "paper_table3b_augmentation"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "synthetic" in err
    (tmp_path / "file").write_text("x")
    assert main(["demo", "--workdir", str(tmp_path / "file"), "--config", "cpu_test"]) == 2
    assert "not a folder" in capsys.readouterr().err

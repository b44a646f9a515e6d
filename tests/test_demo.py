"""hrjax demo end to end at toy sizes: files, report structure, the baselines' exact values.

The claim that a trained model beats the untrained one and the baselines is measured by running
``hrjax demo`` with its default budget (see the README); two training steps cannot show it.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hrjax.cli import main
from hrjax.data import read_depth, read_poses
from hrjax.eval import depth_metrics, mean_depth_metrics


TOY = ["model.width=0.0625", "data.height=32", "data.width=64", "data.synthetic_sequences=1", "loss.num_scales=1",
       "data.synthetic_frames=6", "train.log_every=1", "train.batch_size=2"]
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
POSE_KEYS = ("ate", "rpe_trans", "rpe_rot", "snippet_ate")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("demo")
    rc = main(["demo", "--workdir", str(workdir), "--steps", "2", "--minutes", "30", "--test-frames", "8",
               "--eval-every", "1", "--no-progress", "--set", *TOY])
    assert rc == 0
    return workdir, json.loads((workdir / "report.json").read_text())


@pytest.mark.slow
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
        assert report["depth"][model]["num_images"] == 8
    assert report["run"]["steps"] == 2 and (workdir / "checkpoints" / "2").is_dir()
    # two steps of Adam changed the model: its numbers are not the untrained ones
    assert report["depth"]["trained"]["abs_rel"] != report["depth"]["untrained"]["abs_rel"]
    text = (workdir / "report.md").read_text()
    assert "| trained |" in text and "abs_rel" in text and "ate" in text
    # held-out evaluations during training (--eval-every 1): before the first step and after each
    assert [r["step"] for r in report["evaluations"]] == [0, 1, 2]
    assert report["evaluations"][0]["eval/abs_rel"] == pytest.approx(report["depth"]["untrained"]["abs_rel"])
    assert report["evaluations"][-1]["eval/abs_rel"] == pytest.approx(report["depth"]["trained"]["abs_rel"])
    assert report["best"]["eval/abs_rel"] == min(r["eval/abs_rel"] for r in report["evaluations"])
    assert "best: step" in text and "last: step 2" in text
    summary = report["summary"]
    assert summary["abs_rel_vs_untrained"] == pytest.approx(
        1 - report["depth"]["trained"]["abs_rel"] / report["depth"]["untrained"]["abs_rel"])


@pytest.mark.slow
def test_demo_baselines_against_the_exact_ground_truth(demo_run):
    workdir, report = demo_run
    test_root = workdir / "synthetic_test"
    gts = [read_depth(test_root, "00", i) for i in range(8)]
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
    train_image = cv2.imread(str(workdir / "synthetic/sequences/00/image_2/000000.png"))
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
    assert main(["demo", "--workdir", str(tmp_path / "file"), "--set", *TOY]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_a_time_budget_shows_as_time_not_as_a_days_long_step_eta(capsys):
    import time

    from hrjax.train.loop import _ProgressBar

    started = time.perf_counter() - 30.0  # 30 s of the budget went to compiling
    with _ProgressBar(0, 1_000_000, 600.0, started) as bar:
        for step in range(1, 4):
            bar.step(step)
        time.sleep(2.0)  # an evaluation: outside the budget
        bar.pause(2.0)
        bar.step(4)
        bar.set_postfix({"loss": "0.5"})
    err = capsys.readouterr().err
    last = err.strip().split("\r")[-1]
    assert "/600 s" in last and "step=4" in last and "loss=0.5" in last, last
    assert "1000000" not in err
    seconds = float(last.split("|")[2].split("/")[0])
    assert 30.0 <= seconds < 31.9  # the compile time counts, the evaluation does not

"""hrjax evaluate-pose and evaluate-depth end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hrjax.cli import main
from hrjax.eval.depth import evaluate_depth_pairs
from hrjax.eval.depth_io import write_depth_png
from hrjax.eval.odometry import odometry_errors, snippet_ate
from hrjax.eval.trajectory_io import save_trajectory

KEYS = ("t_rel", "r_rel", "ate", "rpe_trans", "rpe_rot")


def drive(num_frames, yaw_rate, step):
    poses = [np.eye(4)]
    c, s = np.cos(yaw_rate), np.sin(yaw_rate)
    motion = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, step], [0, 0, 0, 1.0]])
    for _ in range(num_frames - 1):
        poses.append(poses[-1] @ motion)
    return np.asarray(poses)


@pytest.fixture
def pose_files(tmp_path):
    gt = drive(400, 0.004, 1.0)
    pred = drive(400, 0.0045, 0.5)
    save_trajectory(tmp_path / "gt.txt", gt)
    keep = np.arange(3, 400)
    save_trajectory(tmp_path / "pred.txt", pred[keep], frame_indices=keep)
    return tmp_path, gt, pred[keep], keep


def test_evaluate_pose_json_and_plot(pose_files, capsys):
    folder, gt, pred, keep = pose_files
    out, png = folder / "m.json", folder / "m.png"
    rc = main(["evaluate-pose", "--gt", str(folder / "gt.txt"), "--pred", str(folder / "pred.txt"),
               "--align", "7dof", "--json", str(out), "--plot", str(png)])
    assert rc == 0
    report = json.loads(out.read_text())
    expected = odometry_errors(gt, pred, "7dof", frame_indices=keep)
    for key in KEYS:
        assert report[key] == pytest.approx(expected[key], rel=1e-12)
    assert report["align"] == "7dof" and set(report["per_length"]) == {"100", "200", "300"}
    # frames 3..399 have no gaps, so the SfMLearner 5-frame ATE is reported too
    assert (report["snippet_ate"], report["snippet_ate_std"]) == pytest.approx(snippet_ate(gt[keep], pred), rel=1e-12)
    printed = capsys.readouterr().out
    assert f"{expected['t_rel']:.6f} %" in printed and "ATE" in printed
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] > image.shape[0] > 300


def test_evaluate_pose_scale_alignment_ignores_global_scale(pose_files):
    folder, gt, pred, keep = pose_files
    pred2 = pred.copy()
    pred2[:, :3, 3] *= 9.0
    save_trajectory(folder / "pred2.txt", pred2, frame_indices=keep)
    results = []
    for name in ("pred.txt", "pred2.txt"):
        out = folder / f"{name}.json"
        assert main(["evaluate-pose", "--gt", str(folder / "gt.txt"), "--pred", str(folder / name),
                     "--align", "scale", "--json", str(out)]) == 0
        results.append(json.loads(out.read_text()))
    assert results[0]["t_rel"] == pytest.approx(results[1]["t_rel"], rel=1e-10)
    assert results[0]["t_rel"] > 0.1


def test_evaluate_pose_errors_are_one_line(pose_files, capsys):
    folder, *_ = pose_files
    lines = (folder / "pred.txt").read_text().splitlines()
    lines[4] = lines[4].replace(lines[4].split()[3], "abc", 1)
    (folder / "bad.txt").write_text("\n".join(lines) + "\n")
    rc = main(["evaluate-pose", "--gt", str(folder / "gt.txt"), "--pred", str(folder / "bad.txt")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "bad.txt:5: 'abc' is not a number" in err
    save_trajectory(folder / "short.txt", drive(50, 0.0, 1.0))
    rc = main(["evaluate-pose", "--gt", str(folder / "gt.txt"), "--pred", str(folder / "short.txt")])
    assert rc == 2 and "50 poses without frame indices" in capsys.readouterr().err


def test_evaluate_pose_real_df_vo(kitti_samples, tmp_path):
    out = tmp_path / "09.json"
    rc = main(["evaluate-pose", "--gt", str(kitti_samples / "kitti_odometry/poses/09.txt"),
               "--pred", str(kitti_samples / "kitti_odom_eval_examples/example_0/09.txt"),
               "--align", "7dof", "--json", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())
    published = (2.884112511407129, 0.24905618674615418, 8.38661922878607, 0.34341307706920193, 0.0633886066529585)
    for key, value in zip(KEYS, published):
        assert report[key] == pytest.approx(value, rel=1e-9), key


def test_evaluate_depth_from_saved_disparities(tmp_path, capsys):
    rng = np.random.default_rng(0)
    gts = [np.where(rng.uniform(size=(60, 160)) < 0.3, rng.uniform(2, 70, size=(60, 160)), 0.0).astype(np.float32)
           for _ in range(3)]
    disps = rng.uniform(0.02, 0.4, size=(3, 1, 24, 64)).astype(np.float32)
    np.savez_compressed(tmp_path / "gt_depths.npz", data=np.stack(gts))
    np.save(tmp_path / "disps.npy", disps)
    out = tmp_path / "d.json"
    assert main(["evaluate-depth", "--gt", str(tmp_path / "gt_depths.npz"), "--pred", str(tmp_path / "disps.npy"),
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    expected = evaluate_depth_pairs(zip(gts, disps[:, 0])).mean
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "ratio_median", "ratio_std"):
        assert report[key] == pytest.approx(expected[key], rel=1e-12), key
    assert "abs_rel" in capsys.readouterr().out

    # the same ground truth as KITTI PNGs, predictions as depth without median scaling
    (tmp_path / "png").mkdir()
    for k, gt in enumerate(gts):
        write_depth_png(tmp_path / "png" / f"{k:010d}.png", gt)
    depths = 1.0 / disps[:, 0]
    np.savez(tmp_path / "depths.npz", depth=depths)
    assert main(["evaluate-depth", "--gt", str(tmp_path / "png"), "--pred", str(tmp_path / "depths.npz"),
                 "--pred-kind", "depth", "--no-median-scaling", "--scale", "3", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    png_gts = [np.round(g * 256) / 256 for g in gts]
    expected = evaluate_depth_pairs(zip(png_gts, depths), pred_kind="depth", median_scaling=False, scale=3.0).mean
    assert report["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-6)
    assert report["median_scaling"] is False


def test_evaluate_depth_count_mismatch(tmp_path, capsys):
    np.savez(tmp_path / "gt.npz", data=np.ones((3, 8, 8), np.float32))
    np.save(tmp_path / "pred.npy", np.ones((2, 8, 8), np.float32))
    rc = main(["evaluate-depth", "--gt", str(tmp_path / "gt.npz"), "--pred", str(tmp_path / "pred.npy")])
    assert rc == 2 and "2 predictions for 3 ground-truth maps" in capsys.readouterr().err


def test_evaluate_pose_short_drive_reports_what_it_can(pose_files, tmp_path, capsys):
    folder, gt, *_ = pose_files
    # frames 10..49 of the 400-frame drive: 39 m, shorter than the 100 m segments
    keep = np.arange(10, 50)
    scaled = gt[keep].copy()
    scaled[:, :3, 3] *= 0.3  # monocular: the right motion at another scale
    save_trajectory(folder / "short.txt", scaled, frame_indices=keep)
    out = tmp_path / "short.json"
    assert main(["evaluate-pose", "--gt", str(folder / "gt.txt"), "--pred", str(folder / "short.txt"),
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "skipped t_rel, r_rel: the ground truth covers 39.0 m, the shortest KITTI segment is 100 m" in printed
    assert "alignment: 7dof (--align none" in printed
    report = json.loads(out.read_text())
    assert report["num_frames"] == 40 and "t_rel" not in report
    for key in ("ate", "rpe_trans", "rpe_rot", "snippet_ate"):
        assert abs(report[key]) < 1e-6, key


def test_evaluate_pose_short_real_drive_constant_velocity(kitti_samples, tmp_path, capsys):
    """The 51 frames of KITTI 06 against driving straight along the optical axis at constant speed."""
    gt_file = kitti_samples / "kitti_odometry/poses/06.txt"
    num = len(gt_file.read_text().split("\n")) - (gt_file.read_text().endswith("\n"))
    forward = np.tile(np.eye(4), (num, 1, 1))
    forward[:, 2, 3] = np.arange(num)
    save_trajectory(tmp_path / "forward.txt", forward)
    out = tmp_path / "f.json"
    assert main(["evaluate-pose", "--gt", str(gt_file), "--pred", str(tmp_path / "forward.txt"),
                 "--json", str(out)]) == 0
    assert "skipped t_rel, r_rel: the ground truth covers 59.9 m" in capsys.readouterr().out
    report = json.loads(out.read_text())
    # the figures for this baseline, measured independently: ATE 0.057 m, RPE 0.026 m / 0.08 deg
    assert report["ate"] == pytest.approx(0.057, abs=0.0015)
    assert report["rpe_trans"] == pytest.approx(0.026, abs=0.0015)
    assert report["rpe_rot"] == pytest.approx(0.08, abs=0.005)

"""hrjax predict, evaluate-depth --checkpoint and evaluate-pose --checkpoint end to end."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from hrjax.cli import main
from hrjax.data import make_frame_reader, read_depth
from hrjax.eval import depth_metrics, mean_depth_metrics
from hrjax.eval.odometry import chain_relative_poses, trajectory_metrics
from hrjax.eval.trajectory_io import load_trajectory
from hrjax.inference import load_predictor


@pytest.fixture(scope="module")
def workdir(trained_run):
    """The shared trained run (tests/conftest.py): config.json and its checkpoint of step 2."""
    return trained_run


@pytest.fixture(scope="module")
def predictor(workdir):
    return load_predictor(workdir)


@pytest.fixture(scope="module")
def synthetic(synthetic_world):
    return synthetic_world


def one_line_error(capsys, rc):
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.integration
def test_predict_real_kitti_grey_frames(kitti_samples, workdir, predictor, tmp_path, capsys):
    sequence = kitti_samples / "kitti_odometry" / "sequences" / "06"
    out = tmp_path / "out"
    rc = main(["predict", "--checkpoint", str(workdir), "--images", str(sequence / "image_0"),
               "--intrinsics", str(sequence / "calib.txt"), "--out", str(out), "--limit", "5",
               "--format", "both", "--json", str(tmp_path / "p.json")])
    assert rc == 0, capsys.readouterr().err
    names = [f"{i:06d}" for i in range(5)]
    assert sorted(p.stem for p in (out / "depth").glob("*.png")) == names
    assert sorted(p.stem for p in (out / "preview").glob("*.png")) == names
    # independent reference: the frames through the folder reader (grey -> 3 channels) and the predictor
    reader = make_frame_reader("folder", sequence / "image_0", 32, 64, intrinsics_file=sequence / "calib.txt")
    images = np.stack([reader[i] for i in range(5)])
    assert np.array_equal(images[..., 0], images[..., 2])  # grey replicated
    depths = predictor.predict_depth(images)
    for name, depth in zip(names, depths):
        png = cv2.imread(str(out / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (32, 64)
        np.testing.assert_allclose(png / 1000.0, np.minimum(depth, 65.535), atol=5.1e-4)
        np.testing.assert_allclose(np.load(out / "depth" / f"{name}.npy"), depth, rtol=1e-5)
        preview = cv2.imread(str(out / "preview" / f"{name}.png"))
        assert preview.shape == (32, 64, 3) and preview.std() > 0
    trajectory = load_trajectory(out / "trajectory.txt")
    assert len(trajectory) == 5 and not trajectory.indexed
    np.testing.assert_allclose(trajectory.poses[0], np.eye(4), atol=1e-12)
    # K from P0 of calib.txt, scaled from 1226x370 to 64x32
    np.testing.assert_allclose(reader.K[0][0, 0], 707.0912 * 64 / 1226, rtol=1e-5)
    T = predictor.predict_poses(images[1:], images[:-1], reader.K[1:5])
    np.testing.assert_allclose(trajectory.poses, chain_relative_poses(T.astype(np.float64)), atol=1e-5)
    summary = json.loads((tmp_path / "p.json").read_text())
    assert summary["num_frames"] == 5 and summary["step"] == 2


@pytest.mark.integration
def test_predict_full_size_finds_calib_and_reads_video(kitti_samples, workdir, predictor, tmp_path):
    # five real frames copied into a temporary KITTI-like folder: calib.txt is found one level up
    seq = tmp_path / "seq"
    (seq / "image_0").mkdir(parents=True)
    for i in range(3):
        shutil.copy(kitti_samples / f"kitti_odometry/sequences/06/image_0/{i:06d}.png", seq / "image_0")
    shutil.copy(kitti_samples / "kitti_odometry/sequences/06/calib.txt", seq / "calib.txt")
    assert main(["predict", "--checkpoint", str(workdir), "--images", str(seq / "image_0"), "--out",
                 str(tmp_path / "full"), "--full-size", "--format", "npy", "--no-progress"]) == 0
    depth = np.load(tmp_path / "full" / "depth" / "000000.npy")
    assert depth.shape == (370, 1226) and np.all(depth > 0)
    assert len(load_trajectory(tmp_path / "full" / "trajectory.txt")) == 3

    # the same frames as a video (lossless enough to predict from; K from the same calib)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (1226, 370))
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write MJPG video here")
    for i in range(3):
        writer.write(cv2.imread(str(seq / "image_0" / f"{i:06d}.png")))
    writer.release()
    assert main(["predict", "--checkpoint", str(workdir), "--images", str(video), "--intrinsics",
                 str(seq / "calib.txt"), "--out", str(tmp_path / "video"), "--no-progress"]) == 0
    assert sorted(p.name for p in (tmp_path / "video" / "depth").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert len(load_trajectory(tmp_path / "video" / "trajectory.txt")) == 3


@pytest.mark.integration
def test_predict_errors_are_one_line(workdir, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    base = ["predict", "--checkpoint", str(workdir), "--out", str(tmp_path / "o")]
    err = one_line_error(capsys, main(base + ["--images", str(tmp_path / "empty"), "--intrinsics",
                                              str(tmp_path / "calib.txt")]))
    assert "no images" in err and "empty" in err
    err = one_line_error(capsys, main(base + ["--images", str(tmp_path / "nowhere")]))
    assert "no such folder or video" in err
    cv2.imwrite(str(tmp_path / "empty" / "000000.png"), np.zeros((8, 8), np.uint8))
    (tmp_path / "weird.txt").write_text("focal: 700\n")
    err = one_line_error(capsys, main(base + ["--images", str(tmp_path / "empty"), "--intrinsics",
                                              str(tmp_path / "weird.txt")]))
    assert "unknown intrinsics format" in err and "weird.txt" in err
    (tmp_path / "calib.txt").unlink()
    err = one_line_error(capsys, main(base + ["--images", str(tmp_path / "empty")]))
    assert "--intrinsics" in err
    err = one_line_error(capsys, main(["predict", "--checkpoint", str(tmp_path), "--images", str(tmp_path / "empty"),
                                       "--out", str(tmp_path / "o")]))
    assert "no config.json" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.integration
def test_evaluate_depth_checkpoint_on_synthetic_exact_depth(workdir, predictor, synthetic, tmp_path, capsys):
    out = tmp_path / "d.json"
    assert main(["evaluate-depth", "--checkpoint", str(workdir), "--data", "synthetic", "--root", str(synthetic),
                 "--sequence", "00", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    reader = make_frame_reader("synthetic", synthetic, 32, 64, sequence="00")
    frames = len(reader)
    depths = predictor.predict_depth(np.stack([reader[i] for i in range(frames)]))
    expected = mean_depth_metrics([depth_metrics(read_depth(synthetic, "00", i), depths[i]) for i in range(frames)])
    for key in ("abs_rel", "rmse", "a1"):
        assert report[key] == pytest.approx(expected[key], rel=1e-4), key
    assert report["num_images"] == frames and report["checkpoint"] == str(workdir)
    capsys.readouterr()
    err = one_line_error(capsys, main(["evaluate-depth", "--checkpoint", str(workdir), "--data", "kitti_raw",
                                       "--root", str(synthetic)]))
    assert "--split" in err
    err = one_line_error(capsys, main(["evaluate-depth", "--gt", str(out)]))
    assert "--checkpoint" in err


@pytest.mark.integration
def test_evaluate_pose_checkpoint_short_drive(workdir, predictor, synthetic, kitti_samples, tmp_path, capsys):
    out = tmp_path / "p.json"
    assert main(["evaluate-pose", "--checkpoint", str(workdir), "--data", "synthetic", "--root", str(synthetic),
                 "--sequence", "00", "--json", str(out), "--save-trajectory", str(tmp_path / "t.txt")]) == 0
    report = json.loads(out.read_text())
    reader = make_frame_reader("synthetic", synthetic, 32, 64, sequence="00")
    images = np.stack([reader[i] for i in range(len(reader))])
    pred = chain_relative_poses(predictor.predict_poses(images[1:], images[:-1], reader.K[1:]).astype(np.float64))
    expected = trajectory_metrics(reader.poses, pred, "7dof")
    for key in ("ate", "rpe_trans", "rpe_rot", "snippet_ate"):
        assert report[key] == pytest.approx(expected[key], rel=1e-4, abs=1e-7), key
    np.testing.assert_allclose(load_trajectory(tmp_path / "t.txt").poses, pred, atol=1e-5)
    # real KITTI odometry layout (sequence 06 sample: 51 grey frames, poses/06.txt)
    assert main(["evaluate-pose", "--checkpoint", str(workdir), "--root", str(kitti_samples / "kitti_odometry"),
                 "--sequence", "06", "--limit", "6", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["num_frames"] == 6 and np.isfinite(report["ate"]) and "t_rel" not in report
    capsys.readouterr()
    err = one_line_error(capsys, main(["evaluate-pose", "--checkpoint", str(workdir), "--root", str(synthetic)]))
    assert "--sequence" in err


@pytest.mark.integration
def test_predict_skips_an_unreadable_frame_or_stops_with_strict(workdir, synthetic, tmp_path, capsys):
    frames = tmp_path / "seq" / "image_2"
    shutil.copytree(synthetic / "sequences" / "00" / "image_2", frames)
    shutil.copy(synthetic / "sequences" / "00" / "calib.txt", tmp_path / "seq" / "calib.txt")
    bad = sorted(frames.glob("*.png"))[3]
    bad.write_bytes(bad.read_bytes()[:40])
    out = tmp_path / "out"
    rc = main(["predict", "--checkpoint", str(workdir), "--images", str(frames), "--out", str(out), "--no-progress",
               "--json", str(tmp_path / "p.json")])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert len([line for line in err.splitlines() if "warning: skipping frame" in line and bad.name in line]) == 1
    trajectory = load_trajectory(out / "trajectory.txt")
    frames_in_all = len(list(frames.glob("*.png")))
    assert trajectory.indexed and trajectory.frame_indices.tolist() == [i for i in range(frames_in_all) if i != 3]
    missing = (out / "trajectory_missing.txt").read_text()
    assert f"3 {bad.stem} cannot decode image" in missing and "bridged by (000002, 000004)" in missing
    assert not (out / "depth" / f"{bad.stem}.png").exists() and (out / "depth" / "000004.png").exists()
    assert json.loads((tmp_path / "p.json").read_text())["missing_frames"][0]["index"] == 3
    err = one_line_error(capsys, main(["predict", "--checkpoint", str(workdir), "--images", str(frames), "--out",
                                       str(tmp_path / "strict"), "--strict", "--no-progress"]))
    assert "cannot decode image" in err and bad.name in err

"""Trajectory files and depth files: formats, round trips, and errors naming file and line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hrjax.errors import HrjaxError
from hrjax.eval.depth_io import load_gt_depths, load_predictions, read_depth_png, write_depth_png
from hrjax.eval.trajectory_io import load_trajectory, match_to_ground_truth, save_trajectory


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]  # proper rotations
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = q
    poses[:, :3, 3] = rng.normal(scale=50.0, size=(n, 3))
    return poses


# ---------------------------------------------------------------- trajectories


def test_round_trip_12_and_13_columns(tmp_path):
    poses = random_poses(7)
    save_trajectory(tmp_path / "a.txt", poses)
    save_trajectory(tmp_path / "b.txt", poses, frame_indices=[3, 4, 5, 9, 10, 11, 40])
    a, b = load_trajectory(tmp_path / "a.txt"), load_trajectory(tmp_path / "b.txt")
    np.testing.assert_array_equal(a.poses, poses)  # repr() round-trips exactly
    np.testing.assert_array_equal(b.poses, poses)
    assert not a.indexed and a.frame_indices.tolist() == list(range(7))
    assert b.indexed and b.frame_indices.tolist() == [3, 4, 5, 9, 10, 11, 40]
    assert len((tmp_path / "b.txt").read_text().splitlines()[0].split()) == 13


def test_blank_lines_are_ignored_and_line_numbers_kept(tmp_path):
    row = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
    (tmp_path / "t.txt").write_text(f"{row}\n\n{row}\n")
    traj = load_trajectory(tmp_path / "t.txt")
    assert len(traj) == 2 and traj.line_numbers.tolist() == [1, 3]


IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    "content, message",
    [
        (f"{IDENTITY}\n{IDENTITY}\n1 0 0 0 0 1 0 0 0 0 1\n", r"t\.txt:3: expected 12 numbers .* found 11"),
        (f"{IDENTITY}\n1 0 0 0 0 1 0 0 0 0 1 x\n", r"t\.txt:2: 'x' is not a number"),
        (f"{IDENTITY}\n1 0 0 0 0 1 0 0 0 0 1 nan\n", r"t\.txt:2: 'nan' is not a finite number"),
        (f"{IDENTITY}\n2 0 0 0 0 1 0 0 0 0 1 0\n", r"t\.txt:2: pose is not rigid"),
        (f"{IDENTITY}\n-1 0 0 0 0 1 0 0 0 0 1 0\n", r"t\.txt:2: pose is not rigid .*det R = -1"),
        (f"0 {IDENTITY}\n{IDENTITY}\n", r"t\.txt:2: 12 numbers, but line 1 has 13"),
        (f"0 {IDENTITY}\n2.5 {IDENTITY}\n", r"t\.txt:2: frame index 2.5 is not a non-negative integer"),
        (f"4 {IDENTITY}\n4 {IDENTITY}\n", r"t\.txt:2: frame index 4 does not increase"),
        ("\n\n", r"t\.txt: no poses"),
    ],
)
def test_bad_trajectory_files(tmp_path, content, message):
    (tmp_path / "t.txt").write_text(content)
    with pytest.raises(HrjaxError, match=message):
        load_trajectory(tmp_path / "t.txt")


def test_missing_file(tmp_path):
    with pytest.raises(HrjaxError, match="nope.txt: trajectory file not found"):
        load_trajectory(tmp_path / "nope.txt")


def test_matching_a_prediction_to_ground_truth(tmp_path):
    poses = random_poses(10)
    save_trajectory(tmp_path / "gt.txt", poses)
    save_trajectory(tmp_path / "short.txt", poses[:8])
    save_trajectory(tmp_path / "long.txt", np.concatenate([poses, poses[:2]]))
    save_trajectory(tmp_path / "part.txt", poses[[2, 3, 7]], frame_indices=[2, 3, 7])
    save_trajectory(tmp_path / "beyond.txt", poses[:2], frame_indices=[8, 10])
    gt = load_trajectory(tmp_path / "gt.txt")
    assert match_to_ground_truth(gt, load_trajectory(tmp_path / "part.txt")).tolist() == [2, 3, 7]
    assert match_to_ground_truth(gt, gt).tolist() == list(range(10))
    with pytest.raises(HrjaxError, match=r"short\.txt: 8 poses without frame indices but .*gt\.txt has 10 \(it ends at line 8\)"):
        match_to_ground_truth(gt, load_trajectory(tmp_path / "short.txt"))
    with pytest.raises(HrjaxError, match=r"long\.txt: 12 poses .* \(line 11 is pose 11\)"):
        match_to_ground_truth(gt, load_trajectory(tmp_path / "long.txt"))
    with pytest.raises(HrjaxError, match=r"beyond\.txt:2: frame index 10 is beyond the 10 ground-truth poses"):
        match_to_ground_truth(gt, load_trajectory(tmp_path / "beyond.txt"))
    with pytest.raises(HrjaxError, match=r"part\.txt:1: ground truth must list frames 0, 1, 2"):
        match_to_ground_truth(load_trajectory(tmp_path / "part.txt"), gt)


def test_real_files_load(kitti_samples):
    gt = load_trajectory(kitti_samples / "kitti_odometry" / "poses" / "09.txt")
    pred = load_trajectory(kitti_samples / "kitti_odom_eval_examples" / "example_0" / "09.txt")
    assert gt.poses.shape == (1591, 4, 4) and not gt.indexed
    assert pred.indexed and pred.frame_indices[0] == 2 and pred.frame_indices[-1] == 1590
    # row 2 of poses/09.txt as printed in the file
    assert gt.poses[1, 0, 3] == 2.138869e-02 and gt.poses[1, 2, 3] == 2.880714e-01
    np.testing.assert_array_equal(match_to_ground_truth(gt, pred), np.arange(2, 1591))


# ---------------------------------------------------------------- depth files


def test_depth_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.integers(1, 80 * 256, size=(5, 7)) / 256.0  # representable values
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = -3.0
    write_depth_png(tmp_path / "d.png", depth)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[0, 0] == 0 and raw[1, 1] == 0 and raw[2, 2] == 0
    back = read_depth_png(tmp_path / "d.png")
    ok = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(back[ok], depth[ok].astype(np.float32))
    assert raw[3, 3] == round(depth[3, 3] * 256)


def test_depth_png_rejects_8_bit(tmp_path):
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(HrjaxError, match=r"rgb\.png: a KITTI depth PNG is one-channel 16-bit"):
        read_depth_png(tmp_path / "rgb.png")


def test_gt_depths_npz_as_monodepth2_writes_it(tmp_path):
    maps = [np.full((3, 4), 5.0, np.float32), np.full((2, 6), 7.0, np.float32)]
    ragged = np.empty(2, dtype=object)
    ragged[:] = maps
    np.savez_compressed(tmp_path / "gt_ragged.npz", data=ragged)
    np.savez_compressed(tmp_path / "gt_same.npz", data=np.stack([maps[0], maps[0] * 2]))
    loaded = load_gt_depths(tmp_path / "gt_ragged.npz")
    assert [m.shape for m in loaded] == [(3, 4), (2, 6)]
    np.testing.assert_array_equal(loaded[1], maps[1])
    same = load_gt_depths(tmp_path / "gt_same.npz")
    assert len(same) == 2 and same[1][0, 0] == 10.0


def test_gt_depths_from_png_folder_in_name_order(tmp_path):
    for k, value in enumerate([3.0, 1.0, 2.0]):
        write_depth_png(tmp_path / f"{k:010d}.png", np.full((2, 3), value))
    loaded = load_gt_depths(tmp_path)
    assert [float(m[0, 0]) for m in loaded] == [3.0, 1.0, 2.0]


def test_predictions_npy_and_npz(tmp_path):
    disps = np.random.default_rng(0).uniform(0.01, 1, size=(3, 1, 4, 5)).astype(np.float32)
    np.save(tmp_path / "disps.npy", disps)  # Monodepth2 saves (N, 1, H, W)
    np.savez(tmp_path / "pred.npz", disp=disps[:, 0], other=np.zeros(2))
    for path in ("disps.npy", "pred.npz"):
        loaded = load_predictions(tmp_path / path)
        assert len(loaded) == 3
        np.testing.assert_array_equal(loaded[2], disps[2, 0])
    np.savez(tmp_path / "bad.npz", a=np.zeros(2), b=np.zeros(2))
    with pytest.raises(HrjaxError, match=r"bad\.npz: expected an array named"):
        load_predictions(tmp_path / "bad.npz")
    with pytest.raises(HrjaxError, match="prediction file not found"):
        load_predictions(tmp_path / "missing.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(HrjaxError, match=r"junk\.npy: cannot read"):
        load_predictions(tmp_path / "junk.npy")

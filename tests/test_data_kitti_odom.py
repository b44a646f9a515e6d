"""KITTI odometry loader: the real sequence 06 sample, and every bad input on a fake layout."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from hrjax.data import KittiOdometryPairs, make_pair_source, odometry_frames, read_poses
from hrjax.errors import HrjaxError

K_ODOM_06 = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def odometry_root(kitti_samples):
    return kitti_samples / "kitti_odometry"


def test_real_sequence_06_pairs(odometry_root):
    source = make_pair_source(dataset="kitti_odom", root=str(odometry_root), sequences=[6], height=128, width=416)
    assert len(source) == 50  # 51 frames
    sx, sy = 416 / 1226, 128 / 370
    expected_K = np.array(
        [[707.0912 * sx, 0, (601.8873 + 0.5) * sx - 0.5], [0, 707.0912 * sy, (183.1104 + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    example = source.load(10)
    assert example["target"].shape == example["reference"].shape == (128, 416, 3)
    assert example["target"].dtype == np.float32 and example["K"].dtype == np.float32
    np.testing.assert_allclose(example["K"], expected_K, rtol=1e-6)
    # grey replicated to 3 identical channels
    np.testing.assert_array_equal(example["target"][..., 0], example["target"][..., 2])
    # target is frame t+1, reference frame t: compare with the files themselves (area resize
    # keeps the mean intensity)
    folder = odometry_root / "sequences" / "06" / "image_0"
    for key, frame in (("reference", 10), ("target", 11)):
        raw = cv2.imread(str(folder / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE) / 255.0
        assert abs(example[key].mean() - raw.mean()) < 2e-3
    other = cv2.imread(str(folder / "000012.png"), cv2.IMREAD_GRAYSCALE) / 255.0
    assert abs(example["target"].mean() - other.mean()) > abs(example["target"].mean() - raw.mean())
    flipped = source.load(10, flip=True)
    np.testing.assert_array_equal(flipped["target"], example["target"][:, ::-1])
    assert flipped["K"][0, 2] == pytest.approx(415 - example["K"][0, 2])


def test_real_sequence_06_poses_and_frames(odometry_root):
    source = KittiOdometryPairs(odometry_root, "06", 64, 208)
    poses = source.poses("06")
    assert poses.shape == (51, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 1.15 < steps.min() and steps.max() < 1.25  # README: 1.19-1.21 m per frame
    assert np.sum(steps) == pytest.approx(59.9, abs=0.1)
    np.testing.assert_allclose(source.sequences[0].K, K_ODOM_06)
    reader = odometry_frames(odometry_root, 6, 64, 208)
    assert len(reader) == 51 and reader.names[0] == "000000" and reader.names[-1] == "000050"
    np.testing.assert_array_equal(reader.poses, poses)
    batches = list(reader.batches(16, num_threads=2))
    assert [len(b[2]) for b in batches] == [16, 16, 16, 3]
    np.testing.assert_array_equal(np.concatenate([b[2] for b in batches]), np.arange(51))
    np.testing.assert_array_equal(batches[0][0][3], reader[3])
    np.testing.assert_array_equal(batches[3][0][2], source.load(49)["target"])  # frame 50
    np.testing.assert_allclose(reader.K[0], source.intrinsics(0))
    with pytest.raises(HrjaxError, match="sequence 07 is not part"):
        source.poses(7)


def test_read_poses_errors(tmp_path):
    path = tmp_path / "00.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n")
    with pytest.raises(HrjaxError, match=r"00\.txt:2: expected 12 numbers"):
        read_poses(path)
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(HrjaxError, match=r"00\.txt:1: not a line of numbers"):
        read_poses(path)
    with pytest.raises(HrjaxError, match="poses file not found"):
        read_poses(tmp_path / "missing.txt")
    path.write_text("7 1 0 0 0 0 1 0 0 0 0 1 5\n")  # frame index + 12 numbers
    assert read_poses(path)[0, 2, 3] == 5.0


def _fake_odometry(root, frames=4, size=(20, 60), colour=True, poses=True):
    seq = root / "sequences" / "03"
    folder = seq / ("image_2" if colour else "image_0")
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(frames):
        shape = size + ((3,) if colour else ())
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, shape, dtype=np.uint8))
    row = "500 0 29.5 0 0 500 9.5 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {row}\nP1: {row}\nP2: {row}\nP3: {row}\n")
    if poses:
        (root / "poses").mkdir()
        (root / "poses" / "03.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * frames)
    return seq, folder


def test_bad_inputs_raise_one_clear_error(tmp_path):
    seq, folder = _fake_odometry(tmp_path / "ok")
    source = KittiOdometryPairs(tmp_path / "ok", [3], 10, 30)
    assert len(source) == 3

    with pytest.raises(HrjaxError, match="sequence folder not found: .*sequences/04"):
        KittiOdometryPairs(tmp_path / "ok", [4], 10, 30)
    with pytest.raises(HrjaxError, match="KITTI odometry root not found"):
        KittiOdometryPairs(tmp_path / "nowhere", [3], 10, 30)
    with pytest.raises(HrjaxError, match="height and width must be positive"):
        KittiOdometryPairs(tmp_path / "ok", [3], 0, 30)

    # calibration without the needed camera
    (seq / "calib.txt").write_text("P0: 500 0 29.5 0 0 500 9.5 0 0 0 1 0\n")
    with pytest.raises(HrjaxError, match=r"calib\.txt: no P2 line for camera 2"):
        KittiOdometryPairs(tmp_path / "ok", [3], 10, 30)
    (seq / "calib.txt").unlink()
    with pytest.raises(HrjaxError, match=r"calibration file not found: .*03/calib\.txt"):
        KittiOdometryPairs(tmp_path / "ok", [3], 10, 30)

    # a gap in the frame numbers
    seq, folder = _fake_odometry(tmp_path / "gap")
    (folder / "000002.png").unlink()
    with pytest.raises(HrjaxError, match=r"missing frame .*image_2/000002\.png"):
        KittiOdometryPairs(tmp_path / "gap", [3], 10, 30)

    # poses that do not match the frames
    seq, folder = _fake_odometry(tmp_path / "poses")
    (tmp_path / "poses" / "poses" / "03.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    with pytest.raises(HrjaxError, match=r"poses/03\.txt: 3 poses for 4 frames"):
        KittiOdometryPairs(tmp_path / "poses", [3], 10, 30)

    # a corrupt image and an image of another size: raised when loaded, naming the file
    seq, folder = _fake_odometry(tmp_path / "bad", frames=5)
    (folder / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    cv2.imwrite(str(folder / "000004.png"), np.zeros((21, 60, 3), np.uint8))
    source = KittiOdometryPairs(tmp_path / "bad", [3], 10, 30)
    source.load(2)
    with pytest.raises(HrjaxError, match=r"cannot decode image .*000001\.png"):
        source.load(0)
    with pytest.raises(HrjaxError, match=r"000004\.png: image is 60x21, expected 60x20 .*03/calib\.txt"):
        source.load(3)
    shutil.rmtree(folder)
    with pytest.raises(HrjaxError, match="image folder not found"):
        KittiOdometryPairs(tmp_path / "bad", [3], 10, 30)


def test_grey_sequence_without_poses(tmp_path):
    seq, folder = _fake_odometry(tmp_path, frames=3, colour=False, poses=False)
    source = KittiOdometryPairs(tmp_path, None, 20, 60)
    assert source.sequences[0].camera == 0 and source.poses(3) is None
    example = source.load(1)
    raw = cv2.imread(str(folder / "000002.png"), cv2.IMREAD_GRAYSCALE) / np.float32(255)
    np.testing.assert_allclose(example["target"], np.repeat(raw[..., None], 3, -1), atol=1e-6)

"""Calibration and intrinsics files (real KITTI files where available)."""

from __future__ import annotations

import numpy as np
import pytest

from hrjax.data.intrinsics import (
    flip_intrinsics,
    kitti_camera_matrix,
    kitti_raw_camera,
    read_calib_file,
    read_intrinsics,
    resized_intrinsics,
)
from hrjax.errors import HrjaxError

K_ODOM_06 = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])


def test_real_kitti_calibration_files(kitti_samples):
    seq = kitti_samples / "kitti_odometry" / "sequences" / "06"
    # labelled calib.txt with P0/P1 only: P0; the label-less rows of calib_P0_P1.txt: the same
    np.testing.assert_allclose(read_intrinsics(seq / "calib.txt", (370, 1226)), K_ODOM_06)
    np.testing.assert_allclose(read_intrinsics(seq / "calib_P0_P1.txt", (370, 1226)), K_ODOM_06)
    assert read_calib_file(seq / "calib_P0_P1.txt")["P1"][3] == pytest.approx(-379.8145)
    np.testing.assert_allclose(kitti_camera_matrix(seq / "calib.txt", 0), K_ODOM_06)
    with pytest.raises(HrjaxError, match=r"calib\.txt: no P2 line for camera 2"):
        kitti_camera_matrix(seq / "calib.txt", 2)
    # KITTI object calib (P0..P3, R0_rect, Tr_*): P2
    K = read_intrinsics(kitti_samples / "kitti_object" / "training" / "calib" / "000000.txt", (370, 1224))
    np.testing.assert_allclose(K, [[707.0493, 0, 604.0814], [0, 707.0493, 180.5066], [0, 0, 1]])
    # KITTI raw calib_cam_to_cam.txt: P_rect_02 / P_rect_03 and the rectified size
    raw = kitti_samples / "kitti_raw_calib" / "2011_09_26" / "calib_cam_to_cam.txt"
    K2, size = kitti_raw_camera(raw, 2)
    np.testing.assert_allclose(K2, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    assert size == (375, 1242)
    np.testing.assert_allclose(read_intrinsics(raw, (375, 1242)), K2)
    with pytest.raises(HrjaxError, match="no P_rect_05"):
        kitti_raw_camera(raw, 5)


def test_matrix_and_normalised_formats(tmp_path):
    K = np.array([[500.0, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]])
    three_rows = tmp_path / "K.txt"
    np.savetxt(three_rows, K)
    np.testing.assert_allclose(read_intrinsics(three_rows, (480, 640)), K)
    one_row = tmp_path / "K_row.txt"
    one_row.write_text(" ".join(map(str, K.reshape(-1))) + "\n")
    np.testing.assert_allclose(read_intrinsics(one_row, (480, 640)), K)
    # Normalised (edge units): cx/W = 0.5 is the image centre (W - 1) / 2 in pixel-centre units.
    normalised = tmp_path / "normalised.txt"
    normalised.write_text(f"{500 / 640} {480 / 480} 0.5 0.5\n")
    np.testing.assert_allclose(read_intrinsics(normalised, (480, 640)), K)
    # The same file describes a resized image consistently with scale_intrinsics.
    np.testing.assert_allclose(
        read_intrinsics(normalised, (240, 320)), resized_intrinsics(K, (480, 640), 240, 320), rtol=1e-6
    )


@pytest.mark.parametrize(
    "text, message",
    [
        ("1 2 3\n4 5 6\n", "unknown intrinsics format"),
        ("", "unknown intrinsics format"),
        ("P5: 1 2 3\n", "unknown intrinsics format"),
        ("fx: 500\nfy: 500\n", "unknown intrinsics format"),
        ("hello world\n", "cannot parse"),
        ("-500 0 320 0 500 240 0 0 1\n", "not a valid pinhole"),
    ],
)
def test_bad_intrinsics_files_name_the_file(tmp_path, text, message):
    path = tmp_path / "weird_calib.txt"
    path.write_text(text)
    with pytest.raises(HrjaxError, match=message) as info:
        read_intrinsics(path, (100, 200))
    assert "weird_calib.txt" in str(info.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(HrjaxError, match="calibration file not found: .*nope.txt"):
        read_intrinsics(tmp_path / "nope.txt", (10, 10))


def test_resize_and_flip_follow_the_pixel_centre_convention():
    K = np.array([[700.0, 0.0, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]])
    small = resized_intrinsics(K, (370, 1226), 128, 416)
    sx, sy = 416 / 1226, 128 / 370
    expected = np.array([[700 * sx, 0, (600 + 0.5) * sx - 0.5], [0, 710 * sy, (180 + 0.5) * sy - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(small, expected, rtol=1e-6)
    assert small.dtype == np.float32
    flipped = flip_intrinsics(small, 416)
    assert flipped[0, 2] == pytest.approx(415 - small[0, 2])
    np.testing.assert_array_equal(np.delete(flipped.reshape(-1), 2), np.delete(small.reshape(-1), 2))
    # Mirroring twice is the identity; a pixel u maps to W - 1 - u under both K's.
    np.testing.assert_allclose(flip_intrinsics(flipped, 416), small)
    X = np.array([3.0, -1.0, 20.0])
    u = small[0, 0] * X[0] / X[2] + small[0, 2]
    u_mirror = flipped[0, 0] * (-X[0]) / X[2] + flipped[0, 2]
    assert u_mirror == pytest.approx(415 - u, abs=1e-4)

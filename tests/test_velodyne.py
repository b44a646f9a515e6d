"""Ground truth from velodyne scans (Monodepth2's projection), and the gt export tool."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hrjax.errors import HrjaxError
from hrjax.eval.depth_io import write_depth_png
from hrjax.eval.velodyne import (
    generate_depth_map,
    generate_depth_map_object,
    load_velodyne_points,
    raw_velo_to_image,
    read_calib_file,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
H, W, F, CX, CY = 10, 20, 10.0, 10.0, 5.0
BASELINE = 0.5
VELO_TO_CAM_T = -0.5  # camera z = velodyne x - 0.5


def write_calib(folder, height=H, width=W):
    folder.mkdir(parents=True, exist_ok=True)
    p2 = [F, 0, CX, 0, 0, F, CY, 0, 0, 0, 1, 0]
    p3 = [F, 0, CX, -F * BASELINE, 0, F, CY, 0, 0, 0, 1, 0]
    fmt = lambda v: " ".join(f"{x:.6e}" for x in v)  # noqa: E731
    (folder / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        f"S_rect_02: {width:.6e} {height:.6e}\n"
        f"R_rect_00: {fmt([1, 0, 0, 0, 1, 0, 0, 0, 1])}\n"
        f"P_rect_02: {fmt(p2)}\nP_rect_03: {fmt(p3)}\n"
    )
    # velodyne x forward, y left, z up -> camera x right, y down, z forward
    (folder / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt([0, -1, 0, 0, 0, -1, 1, 0, 0])}\nT: {fmt([0, 0, VELO_TO_CAM_T])}\n"
    )


def velo_point(row, col, z):
    """A velodyne point seen by camera 2 at 0-based pixel (row, col) with camera depth z.

    Monodepth2's pixel is round(u) - 1, so u = col + 1.2 lands in column col.
    """
    u, v = col + 1.2, row + 1.2
    return [z - VELO_TO_CAM_T, -(u - CX) * z / F, -(v - CY) * z / F, 0.5]


POINTS = [
    velo_point(2, 3, 5.0),
    velo_point(4, 7, 6.0),
    velo_point(4, 7, 4.0),  # same pixel, nearer: kept
    velo_point(6, 19, 10.0),  # last column of row 6 ...
    velo_point(7, 0, 3.0),  # ... and first of row 7 share Monodepth2's linear index
    velo_point(8, 15, -0.3),  # velodyne x = 0.2 >= 0 but behind the camera
    velo_point(3, 25, 5.0),  # right of the image
    [-4.0, 0.0, 0.0, 0.5],  # behind the velodyne
]


def write_scan(path, points=POINTS):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(points, dtype=np.float32).tofile(path)


def test_synthetic_scan_camera_depth(tmp_path):
    write_calib(tmp_path / "calib")
    write_scan(tmp_path / "scan.bin")
    depth = generate_depth_map(tmp_path / "calib", tmp_path / "scan.bin", cam=2, vel_depth=False)
    expected = np.zeros((H, W))
    expected[2, 3] = 5.0
    expected[4, 7] = 4.0
    # the quirk: the first point of the joined pair takes the smaller depth of both
    expected[6, 19] = 3.0
    expected[7, 0] = 3.0
    # a negative camera depth is set to 0
    np.testing.assert_allclose(depth, expected, atol=1e-5)


def test_synthetic_scan_velodyne_depth_and_other_camera(tmp_path):
    write_calib(tmp_path / "calib")
    write_scan(tmp_path / "scan.bin")
    depth = generate_depth_map(tmp_path / "calib", tmp_path / "scan.bin", cam=2, vel_depth=True)
    expected = np.zeros((H, W))
    expected[2, 3], expected[4, 7], expected[6, 19], expected[7, 0] = 5.5, 4.5, 3.5, 3.5
    expected[8, 15] = np.float32(0.2)  # velodyne x stays positive
    np.testing.assert_allclose(depth, expected, atol=1e-6)
    # camera 3 sits 0.5 m to the right: u shifts by -f b / z = -1 px at z = 5
    depth3 = generate_depth_map(tmp_path / "calib", tmp_path / "scan.bin", cam=3)
    assert depth3[2, 2] == pytest.approx(5.0, abs=1e-5) and depth3[2, 3] == 0.0


def test_load_points_and_calib(tmp_path):
    write_scan(tmp_path / "scan.bin")
    points = load_velodyne_points(tmp_path / "scan.bin")
    assert points.shape == (len(POINTS), 4) and points.dtype == np.float32
    assert (points[:, 3] == 1.0).all()  # reflectance replaced by the homogeneous 1
    (tmp_path / "bad.bin").write_bytes(b"\0" * 20)
    with pytest.raises(HrjaxError, match=r"bad\.bin: 5 float32 values, not a multiple of 4"):
        load_velodyne_points(tmp_path / "bad.bin")
    write_calib(tmp_path / "calib")
    calib = read_calib_file(tmp_path / "calib" / "calib_cam_to_cam.txt")
    assert calib["calib_time"] == "09-Jan-2012 13:57:47"
    np.testing.assert_array_equal(calib["S_rect_02"], [W, H])
    (tmp_path / "calib" / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(HrjaxError, match=r"calib_velo_to_cam\.txt: no 'T'"):
        raw_velo_to_image(tmp_path / "calib")


def test_real_kitti_raw_calibration(kitti_samples):
    calib_dir = kitti_samples / "kitti_raw_calib" / "2011_09_26"
    P, shape = raw_velo_to_image(calib_dir, cam=2)
    assert shape == (375, 1242)
    # a point 60 m straight ahead of the velodyne lands near the principal point (609.6, 172.9)
    uvw = P @ np.array([60.0, 0.0, 0.0, 1.0])
    u, v = uvw[:2] / uvw[2]
    assert abs(u - 609.6) < 10 and abs(v - 172.9) < 20
    assert uvw[2] == pytest.approx(60.0, abs=0.5)  # camera z ~ velodyne x


def test_real_object_scan_sees_the_pedestrian(kitti_samples):
    root = kitti_samples / "kitti_object" / "training"
    depth = generate_depth_map_object(root / "calib" / "000000.txt", root / "velodyne" / "000000.bin", (370, 1224))
    valid = depth[depth > 0]
    assert valid.size == 20280  # as stated with the sample
    assert 4.0 < valid.min() < 4.5 and 72.0 < valid.max() < 73.0
    # label_2: Pedestrian, 2-D box (712.40, 143.00, 810.73, 307.92), location z = 8.41 m
    label = (root / "label_2" / "000000.txt").read_text().split()
    left, top, right, bottom = (float(x) for x in label[4:8])
    z_label = float(label[13])
    box = depth[int(top) : int(bottom) + 1, int(left) : int(right) + 1]
    box = box[box > 0]
    near = np.abs(box - z_label) < 0.5
    assert near.sum() > 300  # the body surface
    assert box.min() > z_label - 0.5  # nothing in front of the pedestrian
    assert np.percentile(box, 10) == pytest.approx(z_label, abs=0.2)
    # depth from velodyne x instead: the same pixels, further by the velodyne-camera offset
    depth_x = generate_depth_map_object(
        root / "calib" / "000000.txt", root / "velodyne" / "000000.bin", (370, 1224), vel_depth=True
    )
    np.testing.assert_array_equal(depth_x > 0, depth > 0)
    assert np.median(depth_x[depth > 0] - depth[depth > 0]) == pytest.approx(0.3, abs=0.1)


# ---------------------------------------------------------------- export tool


def load_tool():
    spec = importlib.util.spec_from_file_location("export_gt_depth", REPO_ROOT / "tools" / "export_gt_depth.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_raw_tree(root):
    drive = "2011_01_01/2011_01_01_drive_0001_sync"
    write_calib(root / "2011_01_01")
    write_scan(root / drive / "velodyne_points" / "data" / "0000000005.bin")
    write_scan(root / drive / "velodyne_points" / "data" / "0000000007.bin", POINTS[:1])
    split = root / "test_files.txt"
    split.write_text(f"{drive} 0000000005 l\n{drive} 7 r\n")
    return drive, split


def test_export_from_velodyne(tmp_path):
    tool = load_tool()
    drive, split = make_raw_tree(tmp_path)
    out = tmp_path / "gt_depths.npz"
    assert tool.main(["--data-root", str(tmp_path), "--split-file", str(split), "--out", str(out)]) == 0
    data = np.load(out)["data"]
    assert data.shape == (2, H, W) and data.dtype == np.float32
    assert data[0, 2, 3] == pytest.approx(5.5, abs=1e-6)  # velodyne x, as Monodepth2's Eigen export
    assert data[1, 2, 3] == pytest.approx(5.5, abs=1e-6) and (data[1] > 0).sum() == 1
    expected = generate_depth_map(tmp_path / "2011_01_01", tmp_path / drive / "velodyne_points/data/0000000005.bin",
                                  2, True)
    np.testing.assert_array_equal(data[0], expected.astype(np.float32))
    assert tool.main(["--data-root", str(tmp_path), "--split-file", str(split), "--out", str(out),
                      "--depth-from", "camera-z"]) == 0
    assert np.load(out)["data"][0, 2, 3] == pytest.approx(5.0, abs=1e-5)


def test_export_from_benchmark_pngs(tmp_path, capsys):
    tool = load_tool()
    drive, split = make_raw_tree(tmp_path)
    folder = tmp_path / drive / "proj_depth" / "groundtruth" / "image_02"
    folder.mkdir(parents=True)
    for frame, value in ((5, 12.5), (7, 30.25)):
        write_depth_png(folder / f"{frame:010d}.png", np.full((4, 6), value))
    out = tmp_path / "gt.npz"
    assert tool.main(["--data-root", str(tmp_path), "--split-file", str(split), "--out", str(out),
                      "--source", "png"]) == 0
    data = np.load(out)["data"]
    assert data.shape == (2, 4, 6) and data[1, 0, 0] == 30.25
    (folder / "0000000007.png").unlink()
    assert tool.main(["--data-root", str(tmp_path), "--split-file", str(split), "--out", str(out),
                      "--source", "png"]) == 2
    assert "test_files.txt:2:" in capsys.readouterr().err


def test_maps_of_different_sizes_are_stored_as_monodepth2_does():
    tool = load_tool()
    stacked = tool.stack_depths([np.zeros((2, 3), np.float32), np.ones((4, 5), np.float32)])
    assert stacked.dtype == object and stacked[1].shape == (4, 5)

"""Sparse ground-truth depth from velodyne scans, as Monodepth2 exports it for KITTI raw.

Projection (Monodepth2's kitti_utils, after the KITTI devkit's MATLAB code): keep points with
velodyne x >= 0, project with P_rect @ R_rect @ T_velo_to_cam, pixel = round(u) - 1,
round(v) - 1, drop pixels outside the image, and where several points land on one pixel keep
the nearest. The depth is camera z, or velodyne x with `vel_depth=True` (what Monodepth2's
export_gt_depth uses for the Eigen split).

One of Monodepth2's quirks is kept so exported maps match its gt_depths.npz: duplicates are
found with the linear index row * (W - 1) + col - 1, which also joins the last pixel of a row
with the first of the next (the first point's pixel then takes the smaller depth of both).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """(N, 4) float32 points x, y, z, 1 from a KITTI .bin scan (the reflectance is replaced by 1)."""
    path = str(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise HrjaxError(f"{path}: velodyne scan not found") from None
    if raw.size % 4:
        raise HrjaxError(f"{path}: {raw.size} float32 values, not a multiple of 4 (x, y, z, reflectance)")
    points = raw.reshape(-1, 4)
    points[:, 3] = 1.0
    return points


def read_calib_file(path: str | Path) -> dict:
    """KITTI calibration text ("key: numbers"): {key: float64 array}, or the text where not numeric."""
    path = str(path)
    data = {}
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except FileNotFoundError:
        raise HrjaxError(f"{path}: calibration file not found") from None
    for line in lines:
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        value = value.strip()
        try:
            data[key.strip()] = np.array([float(x) for x in value.split()])
        except ValueError:
            data[key.strip()] = value
    return data


def _matrix(calib: dict, key: str, shape: tuple[int, int], path: str) -> np.ndarray:
    if key not in calib:
        raise HrjaxError(f"{path}: no '{key}' in calibration file")
    value = calib[key]
    if not isinstance(value, np.ndarray) or value.size != shape[0] * shape[1]:
        raise HrjaxError(f"{path}: '{key}' must hold {shape[0] * shape[1]} numbers")
    return value.reshape(shape)


def _homogeneous(matrix: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: matrix.shape[0], : matrix.shape[1]] = matrix
    return out


def raw_velo_to_image(calib_dir: str | Path, cam: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """KITTI raw: (3, 4) projection velodyne -> rectified image of camera `cam`, and (H, W).

    From calib_cam_to_cam.txt (R_rect_00, P_rect_0{cam}, S_rect_02) and calib_velo_to_cam.txt.
    """
    cam_path = os.path.join(calib_dir, "calib_cam_to_cam.txt")
    velo_path = os.path.join(calib_dir, "calib_velo_to_cam.txt")
    cam2cam, velo2cam = read_calib_file(cam_path), read_calib_file(velo_path)
    T_cam_from_velo = np.eye(4)
    T_cam_from_velo[:3, :3] = _matrix(velo2cam, "R", (3, 3), velo_path)
    T_cam_from_velo[:3, 3] = _matrix(velo2cam, "T", (3, 1), velo_path)[:, 0]
    R_rect = _homogeneous(_matrix(cam2cam, "R_rect_00", (3, 3), cam_path))
    P_rect = _matrix(cam2cam, f"P_rect_0{cam}", (3, 4), cam_path)
    # Monodepth2 takes the size of camera 2 for every camera.
    width, height = _matrix(cam2cam, "S_rect_02", (1, 2), cam_path)[0].astype(np.int32)
    return P_rect @ R_rect @ T_cam_from_velo, (int(height), int(width))


def object_velo_to_image(calib_path: str | Path, cam: int = 2) -> np.ndarray:
    """KITTI object format (calib/xxxxxx.txt): (3, 4) projection P{cam} @ R0_rect @ Tr_velo_to_cam."""
    calib_path = str(calib_path)
    calib = read_calib_file(calib_path)
    P = _matrix(calib, f"P{cam}", (3, 4), calib_path)
    R0 = _homogeneous(_matrix(calib, "R0_rect", (3, 3), calib_path))
    Tr = _homogeneous(_matrix(calib, "Tr_velo_to_cam", (3, 4), calib_path))
    return P @ R0 @ Tr


def project_to_depth_map(
    points: np.ndarray, P_image_from_velo: np.ndarray, image_shape: tuple[int, int], *, vel_depth: bool = False
) -> np.ndarray:
    """(H, W) float64 sparse depth (0 = no return) from (N, 4) homogeneous velodyne points."""
    height, width = image_shape
    velo = points[points[:, 0] >= 0, :]
    pts = (P_image_from_velo @ velo.T).T
    pts[:, :2] = pts[:, :2] / pts[:, 2][:, None]
    if vel_depth:
        pts[:, 2] = velo[:, 0]
    # the "- 1" gives the same pixels as KITTI's MATLAB code (1-based)
    pts[:, 0] = np.round(pts[:, 0]) - 1
    pts[:, 1] = np.round(pts[:, 1]) - 1
    inside = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < width) & (pts[:, 1] < height)
    pts = pts[inside]
    col, row, z = pts[:, 0].astype(np.int64), pts[:, 1].astype(np.int64), pts[:, 2]

    depth = np.zeros((height, width))
    depth[row, col] = z
    # Nearest return per (Monodepth2-)linear index; the first point of a group names the pixel.
    linear = row * (width - 1) + col - 1
    order = np.argsort(linear, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(linear[order]) != 0])
    counts = np.diff(np.r_[starts, len(order)])
    nearest = np.minimum.reduceat(z[order], starts) if len(order) else z[:0]
    dupes = counts > 1
    first = order[starts[dupes]]
    depth[row[first], col[first]] = nearest[dupes]
    depth[depth < 0] = 0
    return depth


def generate_depth_map(calib_dir: str | Path, velo_path: str | Path, cam: int = 2, vel_depth: bool = False) -> np.ndarray:
    """KITTI raw ground-truth depth (H, W) of camera `cam` from one scan (Monodepth2's kitti_utils).

    calib_dir: the date folder holding calib_cam_to_cam.txt and calib_velo_to_cam.txt.
    vel_depth: depth = velodyne x instead of camera z.
    """
    P, shape = raw_velo_to_image(calib_dir, cam)
    return project_to_depth_map(load_velodyne_points(velo_path), P, shape, vel_depth=vel_depth)


def generate_depth_map_object(
    calib_path: str | Path,
    velo_path: str | Path,
    image_shape: tuple[int, int],
    cam: int = 2,
    vel_depth: bool = False,
) -> np.ndarray:
    """The same projection for the KITTI object format: calib/xxxxxx.txt, image (H, W) given."""
    P = object_velo_to_image(calib_path, cam)
    return project_to_depth_map(load_velodyne_points(velo_path), P, image_shape, vel_depth=vel_depth)

"""Trajectory files: KITTI rows of 12 numbers, or 13 with a leading frame index.

A KITTI row is the top 3x4 block of a camera-to-world pose, row-major. The indexed form
("frame_idx T00 .. T23", as kitti-odom-eval reads it) lets a prediction cover only part of a
sequence; frames it does not list are simply absent from the evaluation.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError

# Largest |R^T R - I| accepted as a rotation. KITTI ground truth and float32 trajectories are
# orthonormal to ~1e-6; anything far beyond is not a pose.
RIGID_TOLERANCE = 1e-3


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Poses read from a file.

    poses: (N, 4, 4) float64 camera-to-world. frame_indices: (N,) int64, increasing (row
    numbers from 0 when the file has no indices). line_numbers: (N,) the 1-based line of each
    pose in the file, for messages. indexed: whether the file had 13 columns.
    """

    poses: np.ndarray
    frame_indices: np.ndarray
    line_numbers: np.ndarray
    indexed: bool
    path: str = "<array>"

    def __len__(self) -> int:
        return len(self.poses)


def _parse_number(token: str, path: str, line_no: int) -> float:
    try:
        value = float(token)
    except ValueError:
        raise HrjaxError(f"{path}:{line_no}: '{token}' is not a number") from None
    if not math.isfinite(value):
        raise HrjaxError(f"{path}:{line_no}: '{token}' is not a finite number")
    return value


def check_rigid(poses: np.ndarray, *, tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """Per pose (N,) bool: the 3x3 block is a rotation (orthonormal to `tolerance`, det > 0)."""
    rot = np.asarray(poses, dtype=np.float64)[..., :3, :3]
    gram = np.einsum("...ji,...jk->...ik", rot, rot)
    ortho = np.abs(gram - np.eye(3)).max(axis=(-2, -1)) <= tolerance
    return ortho & (np.linalg.det(rot) > 0)


def load_trajectory(path: str | Path, *, rigid_tolerance: float = RIGID_TOLERANCE) -> Trajectory:
    """Read a KITTI trajectory file (12 or 13 numbers per row; blank lines are ignored)."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except FileNotFoundError:
        raise HrjaxError(f"{path}: trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise HrjaxError(f"{path}: cannot read trajectory file ({err})") from None

    rows, line_numbers = [], []
    num_columns = first_line = None
    for line_no, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (12, 13):
            raise HrjaxError(
                f"{path}:{line_no}: expected 12 numbers (3x4 pose) or 13 (frame index + pose), "
                f"found {len(tokens)}"
            )
        if num_columns is None:
            num_columns, first_line = len(tokens), line_no
        elif len(tokens) != num_columns:
            raise HrjaxError(
                f"{path}:{line_no}: {len(tokens)} numbers, but line {first_line} has {num_columns}"
            )
        rows.append([_parse_number(t, path, line_no) for t in tokens])
        line_numbers.append(line_no)
    if not rows:
        raise HrjaxError(f"{path}: no poses in trajectory file")

    table = np.asarray(rows, dtype=np.float64)
    line_numbers = np.asarray(line_numbers, dtype=np.int64)
    indexed = num_columns == 13
    if indexed:
        raw_index = table[:, 0]
        for k, value in enumerate(raw_index):
            if value != int(value) or value < 0:
                raise HrjaxError(
                    f"{path}:{line_numbers[k]}: frame index {float(value)!r} is not a non-negative integer"
                )
        frame_indices = raw_index.astype(np.int64)
        decreasing = np.flatnonzero(np.diff(frame_indices) <= 0)
        if decreasing.size:
            k = decreasing[0] + 1
            raise HrjaxError(
                f"{path}:{line_numbers[k]}: frame index {frame_indices[k]} does not increase "
                f"(previous row has {frame_indices[k - 1]})"
            )
        table = table[:, 1:]
    else:
        frame_indices = np.arange(len(table), dtype=np.int64)

    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :] = table.reshape(-1, 3, 4)
    rigid = check_rigid(poses, tolerance=rigid_tolerance)
    if not rigid.all():
        k = int(np.flatnonzero(~rigid)[0])
        rot = poses[k, :3, :3]
        dev = np.abs(rot.T @ rot - np.eye(3)).max()
        raise HrjaxError(
            f"{path}:{line_numbers[k]}: pose is not rigid (|R^T R - I| = {dev:.3g}, "
            f"det R = {np.linalg.det(rot):.6g})"
        )
    return Trajectory(poses, frame_indices, line_numbers, indexed, path)


def format_pose_row(pose: np.ndarray, frame_index: int | None = None) -> str:
    """One KITTI row: (optional index and) the 12 numbers of the 3x4 block, exact round trip."""
    numbers = [repr(float(x)) for x in np.asarray(pose, dtype=np.float64)[:3, :4].reshape(-1)]
    if frame_index is not None:
        numbers.insert(0, str(int(frame_index)))
    return " ".join(numbers)


def save_trajectory(path: str | Path, poses: np.ndarray, frame_indices=None) -> None:
    """Write (N, 4, 4) or (N, 3, 4) poses as KITTI rows; with frame_indices, the 13-column form."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    if frame_indices is not None and len(frame_indices) != len(poses):
        raise ValueError(f"{len(frame_indices)} frame indices for {len(poses)} poses")
    with open(path, "w", encoding="utf-8") as f:
        for k, pose in enumerate(poses):
            index = None if frame_indices is None else frame_indices[k]
            f.write(format_pose_row(pose, index) + "\n")


def match_to_ground_truth(gt: Trajectory, pred: Trajectory) -> np.ndarray:
    """Frame indices of the predicted poses in the ground truth, checked.

    The ground truth must hold frames 0..M-1. A prediction with indices may list any subset;
    one without must have exactly M poses.
    """
    num_gt = len(gt)
    if gt.indexed and not np.array_equal(gt.frame_indices, np.arange(num_gt)):
        k = int(np.flatnonzero(gt.frame_indices != np.arange(num_gt))[0])
        raise HrjaxError(
            f"{gt.path}:{gt.line_numbers[k]}: ground truth must list frames 0, 1, 2, ... "
            f"without gaps; found frame {gt.frame_indices[k]} where {k} was expected"
        )
    if pred.indexed:
        beyond = np.flatnonzero(pred.frame_indices >= num_gt)
        if beyond.size:
            k = int(beyond[0])
            raise HrjaxError(
                f"{pred.path}:{pred.line_numbers[k]}: frame index {pred.frame_indices[k]} is "
                f"beyond the {num_gt} ground-truth poses of {gt.path}"
            )
        return pred.frame_indices
    if len(pred) != num_gt:
        if len(pred) > num_gt:
            where = f"line {pred.line_numbers[num_gt]} is pose {num_gt + 1}"
        else:
            where = f"it ends at line {pred.line_numbers[-1]}"
        raise HrjaxError(
            f"{pred.path}: {len(pred)} poses without frame indices but {gt.path} has {num_gt} "
            f"({where}); write rows as 'frame_index T00 .. T23' to evaluate part of a sequence"
        )
    return pred.frame_indices

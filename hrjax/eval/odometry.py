"""Trajectory metrics of the KITTI odometry benchmark and its community tools, in float64 NumPy.

Poses are (N, 4, 4) camera-to-world. `evaluate_odometry` follows the KITTI devkit for t_rel and
r_rel and kitti-odom-eval (Zhan et al.) for the alignment modes, ATE and RPE:

- both trajectories are re-based to the first frame the prediction has;
- `align` changes the prediction: "none"; "scale" (least-squares scale of the positions);
  "scale_7dof" (the scale of a 7-DoF Umeyama fit only); "7dof" (Umeyama with scale);
  "6dof" (Umeyama without scale);
- segments of 100..800 m start every 10 ground-truth frames; a segment ends at the first frame
  whose ground-truth path length exceeds start + length; segments whose first or last frame
  the prediction lacks are skipped; t_rel (%) and r_rel (deg/100 m) average the per-metre
  errors of all segments together;
- ATE is the RMSE of the aligned positions; RPE averages the error of the motion between
  frames i and i+1 over the pairs the prediction has (translation in m, rotation in deg).

`snippet_ate` is the 5-frame ATE of SfMLearner / Monodepth2; `trajectory_metrics` is what a
drive of any length gets (ATE, RPE and the 5-frame ATE, plus t_rel / r_rel from 100 m on).
A prediction that does not move gets the limit of every scale fit (scale 0), not a NaN.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from hrjax.errors import HrjaxError

SEGMENT_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
SEGMENT_STEP = 10
ALIGN_MODES = ("none", "scale", "scale_7dof", "7dof", "6dof")
METRIC_KEYS = ("t_rel", "r_rel", "ate", "rpe_trans", "rpe_rot")
# What trajectory_metrics scores a drive of any length with, and the KITTI segment metrics it
# adds for drives of 100 m and more.
TRAJECTORY_KEYS = ("ate", "rpe_trans", "rpe_rot", "snippet_ate")
KITTI_KEYS = ("t_rel", "r_rel")


def _as_poses(poses, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) poses, got shape {poses.shape}")
    return poses


def rotation_angle(transforms: np.ndarray) -> np.ndarray:
    """(...,) angle in radians of the rotation block, arccos((trace - 1) / 2) clipped to [-1, 1]."""
    rot = transforms[..., :3, :3]
    cos = 0.5 * (rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2] - 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def translation_norm(transforms: np.ndarray) -> np.ndarray:
    """(...,) length of the translation column."""
    t = transforms[..., :3, 3]
    return np.sqrt(t[..., 0] ** 2 + t[..., 1] ** 2 + t[..., 2] ** 2)


def trajectory_distances(positions: np.ndarray) -> np.ndarray:
    """(N,) path length from frame 0 to each frame of (N, 3) positions."""
    step = np.diff(positions, axis=0)
    step_length = np.sqrt(step[:, 0] ** 2 + step[:, 1] ** 2 + step[:, 2] ** 2)
    return np.concatenate([[0.0], np.cumsum(step_length)])


def last_frames_from_segment_length(distances: np.ndarray, first_frames, length: float) -> np.ndarray:
    """End frame of each segment: the first frame whose distance exceeds distance[first] + length.

    -1 where the sequence is too short (the devkit's lastFrameFromSegmentLength).
    """
    first_frames = np.asarray(first_frames)
    last = np.searchsorted(distances, distances[first_frames] + length, side="right")
    return np.where(last < len(distances), last, -1)


def least_squares_scale(source: np.ndarray, target: np.ndarray) -> float:
    """Scale s minimising |s * source - target|^2 over (N, 3) points."""
    return float(np.sum(source * target) / np.sum(source**2))


def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool):
    """Similarity (R, t, c) minimising |target - (c R source + t)|^2 (Umeyama 1991).

    source, target: (N, 3). Returns R (3, 3), t (3,), c (1.0 when not with_scale).
    """
    mean_src = source.mean(axis=0)
    mean_tgt = target.mean(axis=0)
    src_c = source - mean_src
    tgt_c = target - mean_tgt
    n = len(source)
    var_src = np.sum(src_c**2) / n
    cov = tgt_c.T @ src_c / n
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2, 2] = -1.0  # a rotation, not a reflection
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / var_src) if with_scale else 1.0
    trans = mean_tgt - scale * rot @ mean_src
    return rot, trans, scale


def chain_relative_poses(T_ref_from_tgt, start=None) -> np.ndarray:
    """(N + 1, 4, 4) camera-to-world trajectory from N motions T_{t <- t+1}.

    T_ref_from_tgt[t] maps frame t+1 (target) to frame t (reference), so
    pose[t + 1] = pose[t] @ T_ref_from_tgt[t]; pose[0] = start (identity by default).
    """
    motions = _as_poses(T_ref_from_tgt, "T_ref_from_tgt")
    poses = np.empty((len(motions) + 1, 4, 4))
    poses[0] = np.eye(4) if start is None else np.asarray(start, dtype=np.float64)
    for t, motion in enumerate(motions):
        poses[t + 1] = poses[t] @ motion
    return poses


def rebase(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """inv(origin) @ poses: the trajectory seen from the frame `origin`."""
    return np.linalg.inv(origin) @ poses


def align_prediction(gt_poses: np.ndarray, pred_poses: np.ndarray, align: str) -> np.ndarray:
    """The prediction after the alignment `align` to the ground truth at the same frames.

    Both (N, 4, 4), already re-based to a common first frame.
    """
    if align not in ALIGN_MODES:
        raise HrjaxError(f"unknown alignment '{align}'; choose one of {', '.join(ALIGN_MODES)}")
    aligned = np.array(pred_poses, np.float64, copy=True)
    gt_xyz, pred_xyz = gt_poses[:, :3, 3], pred_poses[:, :3, 3]
    if align == "none":
        return aligned
    # A prediction that does not move (a collapsed PoseNet, the zero-motion baseline) has no
    # scale to fit: take the limit of the fit, scale 0, instead of dividing by zero.
    if align == "scale":
        scale = least_squares_scale(pred_xyz, gt_xyz) if np.sum(pred_xyz**2) > 0 else 0.0
        aligned[:, :3, 3] = scale * pred_xyz
        return aligned
    if np.sum((pred_xyz - pred_xyz.mean(0)) ** 2) == 0.0:
        # every position at the best constant: the ground truth's mean (the common first
        # position after re-basing for scale_7dof, whose positions are only scaled)
        aligned[:, :3, 3] = gt_xyz.mean(0) if align in ("7dof", "6dof") else 0.0 * pred_xyz
        return aligned
    rot, trans, scale = umeyama_alignment(pred_xyz, gt_xyz, with_scale=align != "6dof")
    aligned[:, :3, 3] *= scale
    if align in ("7dof", "6dof"):
        similarity = np.eye(4)
        similarity[:3, :3], similarity[:3, 3] = rot, trans
        aligned = similarity @ aligned
    return aligned


@dataclasses.dataclass(frozen=True)
class SegmentErrors:
    """One entry per evaluated segment: first frame, nominal length (m), errors per metre."""

    first_frame: np.ndarray  # (S,) int
    length: np.ndarray  # (S,) m
    t_err: np.ndarray  # (S,) translation error / length
    r_err: np.ndarray  # (S,) rotation error (rad) / length

    def __len__(self) -> int:
        return len(self.first_frame)


def segment_errors(
    gt_poses: np.ndarray,
    pred_poses: np.ndarray,
    frame_indices: np.ndarray,
    *,
    lengths: Sequence[float] = SEGMENT_LENGTHS,
    step: int = SEGMENT_STEP,
) -> SegmentErrors:
    """Devkit segment errors. gt_poses (M, 4, 4) all frames; pred_poses (N, 4, 4) at frame_indices.

    Segments are ordered by first frame, then length (as the devkit lists them).
    """
    num_gt = len(gt_poses)
    distances = trajectory_distances(gt_poses[:, :3, 3])
    pred_row = np.full(num_gt, -1, dtype=np.int64)
    pred_row[frame_indices] = np.arange(len(frame_indices))
    first = np.arange(0, num_gt, step)
    firsts, lasts, which = [], [], []
    for k, length in enumerate(lengths):
        last = last_frames_from_segment_length(distances, first, length)
        keep = (last >= 0) & (pred_row[first] >= 0) & (pred_row[np.maximum(last, 0)] >= 0)
        firsts.append(first[keep])
        lasts.append(last[keep])
        which.append(np.full(keep.sum(), k))
    first_frame, last_frame, which = (np.concatenate(a) for a in (firsts, lasts, which))
    order = np.lexsort((which, first_frame))
    first_frame, last_frame = first_frame[order], last_frame[order]
    length = np.asarray(lengths, dtype=np.float64)[which[order]]

    inv = np.linalg.inv
    delta_gt = inv(gt_poses[first_frame]) @ gt_poses[last_frame]
    p_first, p_last = pred_poses[pred_row[first_frame]], pred_poses[pred_row[last_frame]]
    delta_pred = inv(p_first) @ p_last
    error = inv(delta_pred) @ delta_gt
    return SegmentErrors(
        first_frame=first_frame,
        length=length,
        t_err=translation_norm(error) / length,
        r_err=rotation_angle(error) / length,
    )


def absolute_trajectory_error(gt_positions: np.ndarray, pred_positions: np.ndarray) -> float:
    """RMSE (m) of the position differences, (N, 3) each."""
    diff = gt_positions - pred_positions
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=-1))))


def relative_pose_errors(gt_poses: np.ndarray, pred_poses: np.ndarray, frame_indices: np.ndarray):
    """Errors of the motion i -> i+1 for every pair of consecutive frames the prediction has.

    gt_poses and pred_poses: (N, 4, 4) at the same frame_indices (N,). Returns the translation
    errors (m) and rotation errors (deg), each (P,).
    """
    pair = np.flatnonzero(np.diff(frame_indices) == 1)
    inv = np.linalg.inv
    gt_rel = inv(gt_poses[pair]) @ gt_poses[pair + 1]
    pred_rel = inv(pred_poses[pair]) @ pred_poses[pair + 1]
    error = inv(gt_rel) @ pred_rel
    return translation_norm(error), np.degrees(rotation_angle(error))


@dataclasses.dataclass(frozen=True)
class OdometryResult:
    """Metrics and what they were computed from.

    metrics: t_rel (%), r_rel (deg/100 m), ate (m), rpe_trans (m), rpe_rot (deg).
    gt_poses / pred_poses: (N, 4, 4) at frame_indices, re-based, the prediction aligned.
    """

    metrics: dict
    segments: SegmentErrors
    gt_poses: np.ndarray
    pred_poses: np.ndarray
    frame_indices: np.ndarray
    align: str
    lengths: tuple

    def per_length(self) -> dict:
        """{length: (t_rel %, r_rel deg/100 m, number of segments)} for lengths with segments."""
        table = {}
        for length in self.lengths:
            sel = self.segments.length == length
            if sel.any():
                table[float(length)] = (
                    float(np.mean(self.segments.t_err[sel]) * 100.0),
                    float(np.degrees(np.mean(self.segments.r_err[sel])) * 100.0),
                    int(sel.sum()),
                )
        return table


def evaluate_odometry(
    gt_poses,
    pred_poses,
    align: str = "none",
    *,
    frame_indices=None,
    lengths: Sequence[float] = SEGMENT_LENGTHS,
    step: int = SEGMENT_STEP,
    rebase_first: bool = True,
) -> OdometryResult:
    """KITTI t_rel / r_rel, ATE and RPE of a predicted trajectory.

    gt_poses: (M, 4, 4) the whole ground-truth sequence. pred_poses: (N, 4, 4) at the
    increasing ground-truth frames frame_indices (N,); None means all M frames.
    rebase_first: re-base both to the prediction's first frame (kitti-odom-eval). False keeps
    both world frames (evo's convention): t_rel, r_rel and RPE do not change, the scale fit and
    ATE then see the raw positions; after a 6dof / 7dof alignment they differ only as far as
    the first poses are not exactly rigid.
    """
    gt_all = _as_poses(gt_poses, "gt_poses")
    pred = _as_poses(pred_poses, "pred_poses")
    if align not in ALIGN_MODES:
        raise HrjaxError(f"unknown alignment '{align}'; choose one of {', '.join(ALIGN_MODES)}")
    if frame_indices is None:
        if len(pred) != len(gt_all):
            raise HrjaxError(
                f"{len(pred)} predicted poses for {len(gt_all)} ground-truth poses; "
                "pass frame_indices to evaluate part of a sequence"
            )
        frame_indices = np.arange(len(gt_all))
    frame_indices = np.asarray(frame_indices, dtype=np.int64)
    if frame_indices.shape != (len(pred),):
        raise ValueError(f"frame_indices must be ({len(pred)},), got {frame_indices.shape}")
    if len(pred) < 2:
        raise HrjaxError(f"a trajectory needs at least 2 poses, got {len(pred)}")
    if np.any(np.diff(frame_indices) <= 0) or frame_indices[0] < 0 or frame_indices[-1] >= len(gt_all):
        raise HrjaxError(f"frame indices must increase within 0..{len(gt_all) - 1}")

    # kitti-odom-eval re-bases the ground truth only at predicted frames, which bends its path
    # lengths at gaps in a prediction that does not start at frame 0. Re-basing all of it is
    # one change of world frame: distances and relative motions stay those of the devkit.
    if rebase_first:
        gt_all = rebase(gt_all, gt_all[frame_indices[0]])
        pred = rebase(pred, pred[0])
    gt = gt_all[frame_indices]
    pred = align_prediction(gt, pred, align)

    segments = segment_errors(gt_all, pred, frame_indices, lengths=lengths, step=step)
    if len(segments) == 0:
        path_length = trajectory_distances(gt_all[:, :3, 3])[-1]
        if path_length <= min(lengths):
            raise HrjaxError(
                f"trajectory too short for the KITTI segments: the ground truth covers "
                f"{path_length:.1f} m, the shortest segment is {min(lengths):g} m"
            )
        raise HrjaxError(
            "no segment of the KITTI protocol has both its first and last frame in the prediction"
        )
    rpe_trans, rpe_rot = relative_pose_errors(gt, pred, frame_indices)
    if len(rpe_trans) == 0:
        raise HrjaxError("the prediction has no two consecutive frames, so RPE is undefined")
    metrics = {
        "t_rel": float(np.mean(segments.t_err) * 100.0),
        "r_rel": float(np.degrees(np.mean(segments.r_err)) * 100.0),
        "ate": absolute_trajectory_error(gt[:, :3, 3], pred[:, :3, 3]),
        "rpe_trans": float(np.mean(rpe_trans)),
        "rpe_rot": float(np.mean(rpe_rot)),
    }
    return OdometryResult(metrics, segments, gt, pred, frame_indices, align, tuple(lengths))


def odometry_errors(gt_poses, pred_poses, align: str = "none", **kwargs) -> dict:
    """{t_rel (%), r_rel (deg/100 m), ate (m), rpe_trans (m), rpe_rot (deg)}; see evaluate_odometry."""
    return evaluate_odometry(gt_poses, pred_poses, align, **kwargs).metrics


def _local_motions(poses: np.ndarray) -> np.ndarray:
    # Monodepth2's gt_local_poses: inv(inv(P[i-1]) @ P[i]) for i = 1..N-1.
    return np.linalg.inv(np.linalg.inv(poses[:-1]) @ poses[1:])


def _chain_positions(motions: np.ndarray) -> np.ndarray:
    # SfMLearner's dump_xyz: positions of the running product I, M1, M1 M2, ...
    current = np.eye(4)
    xyz = [current[:3, 3].copy()]
    for motion in motions:
        current = current @ motion
        xyz.append(current[:3, 3].copy())
    return np.asarray(xyz)


def _snippet_rmse(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    pred_xyz = pred_xyz + (gt_xyz[0] - pred_xyz[0])
    denominator = np.sum(pred_xyz**2)
    scale = np.sum(gt_xyz * pred_xyz) / denominator if denominator > 0 else 0.0  # the scale-0 limit
    return float(np.sqrt(np.sum((pred_xyz * scale - gt_xyz) ** 2)) / len(gt_xyz))


def snippet_ate(gt_poses, pred_poses, track_length: int = 5) -> tuple[float, float]:
    """SfMLearner / Monodepth2 ATE over snippets of `track_length` frames: (mean, std) in m.

    Both (N, 4, 4) trajectories at the same frames. Their relative motions are taken as
    Monodepth2 takes the ground truth's; a snippet starts at every frame (the shorter ones at
    the end are kept), its first positions are made to coincide, a least-squares scale is
    fitted, and its error is sqrt(sum of squared residuals) / snippet length.
    """
    gt = _as_poses(gt_poses, "gt_poses")
    pred = _as_poses(pred_poses, "pred_poses")
    if gt.shape != pred.shape:
        raise HrjaxError(f"snippet ATE needs poses at the same frames, got {len(gt)} and {len(pred)}")
    if len(gt) < 2 or track_length < 2:
        raise HrjaxError("snippet ATE needs at least 2 poses and track_length >= 2")
    gt_motion, pred_motion = _local_motions(gt), _local_motions(pred)
    span = track_length - 1
    errors = [
        _snippet_rmse(_chain_positions(gt_motion[i : i + span]), _chain_positions(pred_motion[i : i + span]))
        for i in range(len(gt) - 1)
    ]
    return float(np.mean(errors)), float(np.std(errors))


SHORT_ALIGN_MODES = ("7dof", "scale")


def identity_trajectory(num_frames: int) -> np.ndarray:
    """(N, 4, 4) the zero-motion baseline: the camera never moves."""
    return np.tile(np.eye(4), (int(num_frames), 1, 1))


def trajectory_metrics(gt_poses, pred_poses, align: str = "7dof", *, frame_indices=None) -> dict:
    """ATE and RPE (after ``align``: "7dof" Umeyama with scale, or "scale"), the 5-frame snippet ATE
    and, when the ground truth covers more than 100 m, KITTI t_rel / r_rel (same alignment).

    Both (N, 4, 4) camera-to-world at the same frames, ``frame_indices`` (N,) increasing (default
    0..N-1); re-based to their first frame here. RPE uses the pairs of consecutive frames; the
    snippet ATE needs every frame (with gaps it is left out and ``skipped`` says so). A monocular
    trajectory has no scale of its own, hence only the two fits with scale. ``skipped`` maps each
    metric that could not be computed to the reason.
    """
    if align not in SHORT_ALIGN_MODES:
        raise HrjaxError(f"unknown alignment {align!r}; choose one of {', '.join(SHORT_ALIGN_MODES)}")
    gt = np.asarray(gt_poses, np.float64)
    pred = np.asarray(pred_poses, np.float64)
    if gt.shape != pred.shape or gt.ndim != 3 or len(gt) < 2:
        raise HrjaxError(f"trajectory metrics need two (N >= 2, 4, 4) trajectories, got {gt.shape} and {pred.shape}")
    frames = np.arange(len(gt)) if frame_indices is None else np.asarray(frame_indices, np.int64)
    if frames.shape != (len(gt),) or np.any(np.diff(frames) <= 0):
        raise HrjaxError(f"frame indices must be {len(gt)} increasing numbers, got shape {frames.shape}")
    gt = rebase(gt, gt[0])
    pred = rebase(pred, pred[0])
    aligned = align_prediction(gt, pred, align)
    rpe_trans, rpe_rot = relative_pose_errors(gt, aligned, frames)
    if len(rpe_trans) == 0:
        raise HrjaxError("the prediction has no two consecutive frames, so RPE is undefined")
    path_length = float(trajectory_distances(gt[:, :3, 3])[-1])
    metrics = {
        "align": align,
        "num_frames": int(len(gt)),
        "path_length": path_length,
        "ate": absolute_trajectory_error(gt[:, :3, 3], aligned[:, :3, 3]),
        "rpe_trans": float(np.mean(rpe_trans)),
        "rpe_rot": float(np.mean(rpe_rot)),
    }
    skipped = {}
    if np.all(np.diff(frames) == 1):
        metrics["snippet_ate"], metrics["snippet_ate_std"] = snippet_ate(gt, pred)
    else:
        skipped["snippet_ate"] = "the prediction has gaps; the 5-frame ATE chains consecutive motions"
    if path_length <= min(SEGMENT_LENGTHS):
        reason = (f"the ground truth covers {path_length:.1f} m, the shortest KITTI segment is "
                  f"{min(SEGMENT_LENGTHS):g} m")
        skipped["t_rel"] = skipped["r_rel"] = reason
    elif np.sum((pred[:, :3, 3] - pred[0, :3, 3]) ** 2) == 0:
        skipped["t_rel"] = skipped["r_rel"] = "the prediction does not move"
    elif "snippet_ate" in skipped:
        # the segments' path lengths need every ground-truth frame: evaluate_odometry takes them
        skipped["t_rel"] = skipped["r_rel"] = "the prediction has gaps; use evaluate_odometry with all frames"
    else:
        result = evaluate_odometry(gt, pred, align)
        metrics["t_rel"], metrics["r_rel"] = result.metrics["t_rel"], result.metrics["r_rel"]
    if skipped:
        metrics["skipped"] = skipped
    return metrics

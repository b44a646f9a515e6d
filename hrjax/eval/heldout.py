"""Held-out evaluation during and after training: frames with ground truth the model never saw.

``heldout_set(config, workdir)`` builds the evaluation set of a run's config:

- synthetic: one drive rendered from another world seed (``data.synthetic_seed`` + 1000) with
  ``data.eval_frames`` frames, beside the training world (``<root>_test``); exact depth and poses;
- kitti_odom with ``data.eval_sequence``: that sequence's first ``data.eval_frames`` frames and
  its ground-truth poses (``poses/NN.txt``);
- kitti_raw with ``data.eval_split_file`` and ``data.eval_gt_depths`` (``gt_depths.npz`` in split
  order, e.g. from ``tools/export_gt_depth.py``): the first ``data.eval_frames`` frames of the split.

``evaluate(predictor, heldout)`` scores a model on it: depth with the Eigen protocol (per-image
median scaling, depth capped at 80; predictions resized to the ground truth), poses of the last
PoseNet level chained into a trajectory (ATE after a 7-DoF alignment, RPE, 5-frame snippet ATE).
``HeldOutEvaluator`` scores train states on it for ``train.eval_every`` (``make_evaluator``).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from hrjax.config import Config
from hrjax.data import make_frame_reader, read_depth
from hrjax.data.synthetic.worlds import TEST_SEED_OFFSET, ensure_test_drive  # noqa: F401 -- its old path
from hrjax.errors import HrjaxError
from hrjax.eval.depth import METRIC_NAMES, evaluate_depth_pairs
from hrjax.eval.depth_io import load_gt_depths
from hrjax.eval.odometry import TRAJECTORY_KEYS, chain_relative_poses, trajectory_metrics
from hrjax.predictor import fresh_predictor
from hrjax.workdir import synthetic_root, synthetic_test_root  # noqa: F401 -- synthetic_test_root's old path

DEPTH_KEYS = METRIC_NAMES  # the headline numbers of metrics.jsonl (flat_metrics)
POSE_KEYS = TRAJECTORY_KEYS
render_synthetic_test_drive = ensure_test_drive  # the old name


@dataclasses.dataclass
class HeldOut:
    """images (N, H, W, 3) at the network size, K (N, 3, 3); depths: N ground-truth maps of any
    size (0 = no measurement) or None; poses (N, 4, 4) camera-to-world or None."""

    name: str
    images: np.ndarray
    K: np.ndarray
    depths: np.ndarray | list | None
    poses: np.ndarray | None


def load_synthetic_drive(root: str | Path, height: int, width: int, sequence: str = "00") -> HeldOut:
    reader = make_frame_reader("synthetic", root, height, width, sequence=sequence)
    images = np.stack([reader[i] for i in range(len(reader))])
    depths = np.stack([read_depth(root, sequence, i) for i in range(len(reader))])
    return HeldOut(f"synthetic test drive {Path(root).name}/{sequence}", images, reader.K,
                   depths, np.asarray(reader.poses))


def _frames(reader, limit: int) -> tuple[np.ndarray, np.ndarray]:
    n = min(len(reader), limit)
    return np.stack([reader[i] for i in range(n)]), reader.K[:n]


def heldout_set(config: Config, workdir: str | Path) -> HeldOut | None:
    """The evaluation set of ``config`` (module docstring), or None when its data has none."""
    data = config.data
    limit = int(data.eval_frames)
    if data.dataset == "synthetic":
        root = synthetic_test_root(synthetic_root(data, workdir))
        root = ensure_test_drive(config, root, limit)
        return load_synthetic_drive(root, data.height, data.width)
    if data.dataset == "kitti_odom" and data.eval_sequence:
        reader = make_frame_reader("kitti_odom", data.root, data.height, data.width,
                                   sequence=data.eval_sequence)
        if reader.poses is None:
            raise HrjaxError(f"data.eval_sequence {data.eval_sequence}: no poses/{data.eval_sequence}.txt "
                             f"under {data.root}")
        images, K = _frames(reader, limit)
        return HeldOut(f"KITTI odometry {data.eval_sequence}", images, K, None,
                       np.asarray(reader.poses)[: len(images)])
    if data.dataset == "kitti_raw" and data.eval_split_file:
        if not data.eval_gt_depths:
            raise HrjaxError("data.eval_split_file needs data.eval_gt_depths (gt_depths.npz in split order, "
                             "from tools/export_gt_depth.py)")
        reader = make_frame_reader("kitti_raw", data.root, data.height, data.width,
                                   split_file=data.eval_split_file)
        images, K = _frames(reader, limit)
        gts = load_gt_depths(data.eval_gt_depths)
        if len(gts) < len(images):
            raise HrjaxError(f"data.eval_gt_depths {data.eval_gt_depths}: {len(gts)} maps for the "
                             f"{len(images)} frames of {data.eval_split_file}")
        return HeldOut(f"KITTI raw {Path(data.eval_split_file).name}", images, K,
                       [gts[i] for i in range(len(images))], None)
    return None


def depth_scores(gt_depths, pred_depths) -> dict:
    """Eigen-style metrics (Garg crop, median scaling, cap 80) of depth predictions, averaged."""
    return evaluate_depth_pairs(zip(gt_depths, pred_depths), pred_kind="depth").mean


def evaluate(predictor, heldout: HeldOut) -> tuple[dict, np.ndarray | None, np.ndarray | None]:
    """(metrics, predicted depths (N, H, W), predicted camera-to-world trajectory (N, 4, 4)).

    metrics: ``{"depth": {...}, "pose": {...}}`` with whichever the set has ground truth for.
    """
    metrics: dict = {}
    depths = trajectory = None
    if heldout.depths is not None:
        depths = predictor.predict_depth(heldout.images)
        metrics["depth"] = depth_scores(heldout.depths, depths)
    if heldout.poses is not None:
        motion = predictor.predict_poses(heldout.images[1:], heldout.images[:-1], heldout.K[1:])
        trajectory = chain_relative_poses(motion.astype(np.float64))
        metrics["pose"] = trajectory_metrics(heldout.poses, trajectory)
    return metrics, depths, trajectory


def flat_metrics(metrics: dict, prefix: str = "eval/") -> dict[str, float]:
    """``{"eval/abs_rel": ..., "eval/rpe_trans": ...}``: the headline numbers for metrics.jsonl."""
    flat = {}
    for key in DEPTH_KEYS:
        if key in metrics.get("depth", {}):
            flat[prefix + key] = float(metrics["depth"][key])
    for key in POSE_KEYS:
        if key in metrics.get("pose", {}):
            flat[prefix + key] = float(metrics["pose"][key])
    return flat


class HeldOutEvaluator:
    """Scores train states on a run's held-out set in eval mode: ``evaluator(state) -> flat_metrics``."""

    def __init__(self, config: Config, heldout: HeldOut):
        self.heldout = heldout
        self.predictor = fresh_predictor(config)  # its weights are replaced at every call

    def __call__(self, state) -> dict[str, float]:
        self.predictor.set_weights(state.params, state.batch_stats)
        metrics, _, _ = evaluate(self.predictor, self.heldout)
        return flat_metrics(metrics)


def make_evaluator(config: Config, workdir: str | Path) -> HeldOutEvaluator | None:
    """The evaluator of ``train.eval_every``, or None (off, or no held-out set: a warning)."""
    if config.train.eval_every <= 0:
        return None
    heldout = heldout_set(config, workdir)
    if heldout is None:
        print(f"hrjax train: train.eval_every is set but data.dataset {config.data.dataset!r} has no held-out "
              "set (kitti_odom: data.eval_sequence; kitti_raw: data.eval_split_file and data.eval_gt_depths); "
              "training without held-out evaluation", file=sys.stderr)
        return None
    return HeldOutEvaluator(config, heldout)

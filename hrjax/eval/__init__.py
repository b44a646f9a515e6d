"""Evaluation with the community's protocols (plain float64 NumPy, no JAX).

depth: Eigen-split depth metrics (Monodepth2). odometry: KITTI t_rel / r_rel, ATE, RPE with
kitti-odom-eval's alignments, and the SfMLearner 5-frame ATE; trajectory_metrics for drives of any length. trajectory_io: KITTI pose files.
depth_io: KITTI 16-bit depth PNGs, gt_depths.npz, saved predictions. velodyne: ground-truth
depth from velodyne scans. plots: figures (imported on its own, it loads matplotlib).
Imported on their own as well: heldout (a run's held-out set and its evaluator, which runs the
networks: JAX) and demo_report (the demo's report).
"""

from hrjax.eval.depth import (
    CROPS,
    METRIC_NAMES,
    DepthEvaluation,
    compute_depth_errors,
    crop_mask,
    depth_metrics,
    evaluate_depth_pairs,
    mean_depth_metrics,
    prediction_to_depth,
    valid_mask,
)
from hrjax.eval.depth_io import load_gt_depths, load_predictions, read_depth_png, write_depth_png
from hrjax.eval.odometry import (
    ALIGN_MODES,
    METRIC_KEYS,
    SEGMENT_LENGTHS,
    SHORT_ALIGN_MODES,
    OdometryResult,
    SegmentErrors,
    align_prediction,
    chain_relative_poses,
    evaluate_odometry,
    identity_trajectory,
    odometry_errors,
    snippet_ate,
    trajectory_metrics,
    umeyama_alignment,
)
from hrjax.eval.trajectory_io import Trajectory, load_trajectory, match_to_ground_truth, save_trajectory
from hrjax.eval.velodyne import (
    generate_depth_map,
    generate_depth_map_object,
    load_velodyne_points,
    project_to_depth_map,
    read_calib_file,
)

__all__ = [
    "ALIGN_MODES",
    "CROPS",
    "METRIC_KEYS",
    "METRIC_NAMES",
    "SEGMENT_LENGTHS",
    "SHORT_ALIGN_MODES",
    "DepthEvaluation",
    "OdometryResult",
    "SegmentErrors",
    "Trajectory",
    "align_prediction",
    "chain_relative_poses",
    "compute_depth_errors",
    "crop_mask",
    "depth_metrics",
    "evaluate_depth_pairs",
    "evaluate_odometry",
    "generate_depth_map",
    "identity_trajectory",
    "generate_depth_map_object",
    "load_gt_depths",
    "load_predictions",
    "load_trajectory",
    "load_velodyne_points",
    "match_to_ground_truth",
    "mean_depth_metrics",
    "odometry_errors",
    "prediction_to_depth",
    "project_to_depth_map",
    "read_calib_file",
    "read_depth_png",
    "save_trajectory",
    "snippet_ate",
    "trajectory_metrics",
    "umeyama_alignment",
    "valid_mask",
    "write_depth_png",
]

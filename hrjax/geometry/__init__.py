"""Geometry kernels: SE(3), the pinhole camera, inverse and forward warps.

Every function works on one example and is jit- and vmap-friendly; the SE(3) functions also
broadcast over leading dimensions.
"""

from hrjax.geometry.camera import (
    MIN_DEPTH,
    backproject,
    pixel_grid,
    project,
    reproject,
    scale_intrinsics,
    transform_points,
)
from hrjax.geometry.se3 import (
    axis_angle_to_matrix,
    compose,
    invert,
    make_transform,
    mat_to_pose_vec,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    pose_vec_to_mat,
    quaternion_to_matrix,
    skew,
)
from hrjax.geometry.splat import forward_warp, landing_counts
from hrjax.geometry.warp import bilinear_sample, inverse_warp

__all__ = [
    "MIN_DEPTH",
    "axis_angle_to_matrix",
    "backproject",
    "bilinear_sample",
    "compose",
    "forward_warp",
    "invert",
    "inverse_warp",
    "landing_counts",
    "make_transform",
    "mat_to_pose_vec",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "pixel_grid",
    "pose_vec_to_mat",
    "project",
    "quaternion_to_matrix",
    "reproject",
    "scale_intrinsics",
    "skew",
    "transform_points",
]

"""6-DoF pose augmentation (design.md 2.3): random poses, augmented views, supervised pose loss.

``sample_pose`` draws T_aug (T_new_from_old) from per-axis clipped Gaussians; ``augment_view``
forward-warps a frame through it and fills the H3 = dilate(H') - H' pixels; ``augmentation_loss``
supervises every level of the PoseNet chain on (X^t, X^t_aug) with T_aug; ``augmentation_term``
is that loss as a term of the objective (the gate, the PoseNets' BatchNorm policy).

Where Telea runs. ``filler="telea"`` calls OpenCV through a host callback inside the jitted
step (``hrjax.kernels.host_callback``; batch-aware: one host call per shard and step) rather
than between two jitted stages of the input pipeline, which would need a second DepthNet pass
for the depth to splat with and a device-host-device round trip between two dispatches; the
callback also keeps the train step one pure function for shard_map. On an accelerator it
stalls the device for the host's Telea time: ``filler="diffuse"`` is pure JAX and stays on the
device. docs/performance.md has the measurements.
"""

from hrjax.augment.holes import (
    TeleaFill,
    collision_free_hits,
    compose_fill,
    diffuse_fill,
    gauss_padding,
    dilate,
    hole_masks,
    telea_fill,
    telea_fill_timed,
    telea_inpaint_host,
    telea_mask,
)
from hrjax.augment.loss import (
    augmentation_loss,
    augmentation_poses,
    augmented_views,
    inverse_label,
    official_euler_to_quaternion,
    padding_keys,
    pose_distances,
    safe_norm,
    sample_poses,
    scene_scale,
    supervised_pose_loss,
    view_options,
)
from hrjax.augment.sampling import (
    euler_to_matrix,
    matrix_to_euler,
    negated_pose,
    params_to_pose,
    sample_pose,
    sample_pose_params,
)
from hrjax.augment.sharpen import disparity_edges, nearest_fill, sharpen_depth, sobel_magnitude
from hrjax.augment.term import augment_start_step, augmentation_gate, augmentation_term, example_keys
from hrjax.augment.view import AugmentedView, ViewOptions, augment_view, augment_view_timed
from hrjax.choices import FILLERS

__all__ = [
    "AugmentedView",
    "TeleaFill",
    "ViewOptions",
    "FILLERS",
    "collision_free_hits",
    "disparity_edges",
    "gauss_padding",
    "inverse_label",
    "matrix_to_euler",
    "nearest_fill",
    "negated_pose",
    "official_euler_to_quaternion",
    "padding_keys",
    "sharpen_depth",
    "sobel_magnitude",
    "view_options",
    "augment_view",
    "augment_view_timed",
    "augment_start_step",
    "augmentation_gate",
    "augmentation_term",
    "example_keys",
    "augmentation_loss",
    "augmentation_poses",
    "augmented_views",
    "compose_fill",
    "diffuse_fill",
    "dilate",
    "euler_to_matrix",
    "hole_masks",
    "params_to_pose",
    "pose_distances",
    "safe_norm",
    "sample_pose",
    "sample_pose_params",
    "sample_poses",
    "scene_scale",
    "supervised_pose_loss",
    "telea_fill",
    "telea_fill_timed",
    "telea_inpaint_host",
    "telea_mask",
]

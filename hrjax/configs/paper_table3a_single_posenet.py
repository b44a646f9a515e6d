"""Table III(a) baseline: one PoseNet, no refinement, no augmentation."""

from hrjax.configs._base import paper_config


def get_config():
    return paper_config(
        "paper_table3a_single_posenet",
        "Table III(a) baseline: one PoseNet, no refinement, no augmentation.",
        num_pose_nets=1,
        stop_depth_coarse=True,
        augment=False,
    )

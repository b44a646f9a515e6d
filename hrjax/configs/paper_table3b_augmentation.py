"""Table III(b) pose augmentation: 2 PoseNets with stop_D and 6-DoF pose augmentation."""

from hrjax.configs._base import paper_config


def get_config():
    return paper_config(
        "paper_table3b_augmentation",
        "Table III(b) pose augmentation: 2 PoseNets with stop_D and 6-DoF pose augmentation.",
        num_pose_nets=2,
        stop_depth_coarse=True,
        augment=True,
    )

"""Table III(c) 4-pose: 4 PoseNets with stop_D and pose augmentation."""

from hrjax.configs._base import paper_config


def get_config():
    return paper_config(
        "paper_table3c_4_posenets",
        "Table III(c) 4-pose: 4 PoseNets with stop_D and pose augmentation.",
        num_pose_nets=4,
        stop_depth_coarse=True,
        augment=True,
    )

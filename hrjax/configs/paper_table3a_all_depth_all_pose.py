"""Table III(a) A-depth <-> A-pose: 2 PoseNets, depth gradients from every level."""

from hrjax.configs._base import paper_config


def get_config():
    return paper_config(
        "paper_table3a_all_depth_all_pose",
        "Table III(a) A-depth <-> A-pose: 2 PoseNets, depth gradients from every level.",
        num_pose_nets=2,
        stop_depth_coarse=False,
        augment=False,
    )

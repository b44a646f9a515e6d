"""Table III(a) A-depth <-> H-pose, A-depth -> C-pose: 2 PoseNets, stop_D on the coarse level."""

from hrjax.configs._base import paper_config


def get_config():
    return paper_config(
        "paper_table3a_stop_depth",
        "Table III(a) A-depth <-> H-pose, A-depth -> C-pose: 2 PoseNets, stop_D on the coarse level.",
        num_pose_nets=2,
        stop_depth_coarse=True,
        augment=False,
    )

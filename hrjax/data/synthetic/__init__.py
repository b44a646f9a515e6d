"""A procedural street with exact depth and poses, rendered by vectorised ray casting.

The world is a ring road (a closed street of radius ``RING_RADIUS``) lined with box-shaped
buildings at varying set-backs, parked and stopped box cars, lamp posts and box trees, enclosed
by two painted backdrop cylinders (a distant skyline under a sky) and a sky ceiling. Because the
street always curves and the world is closed, every ray hits a surface at a finite distance
(under about 90 m on the street), so every pixel has an exact depth.

Appearance is pure albedo (multi-octave value noise, bricks, windows, lane markings) times a
shading factor that depends only on the surface normal, all fixed in world coordinates:
photometric consistency between views is exact up to interpolation and disocclusions. Textures
are box-filtered over each pixel's footprint (from ray differentials), so they do not alias.

Frames (KITTI camera axes: x right, y down, z forward): the ``world`` frame of a trajectory is
its first camera, as in KITTI's ``poses/XX.txt``. Everything here is NumPy (float64 inside), no JAX.

scene: the constants, the boxes along the ring and the trajectories. textures: the albedo.
raycast: ``render``. dataset: ``synthetic_pair`` in memory, ``write_dataset`` on disk.
"""

from hrjax.data.synthetic.dataset import sequence_seed, synthetic_pair, write_dataset
from hrjax.data.synthetic.raycast import render
from hrjax.data.synthetic.scene import (
    BACKDROP_OFFSET,
    CAMERA_HEIGHT,
    CEILING_HEIGHT,
    LANE_OFFSET,
    RING_RADIUS,
    ROAD_HALF_WIDTH,
    SIDEWALK_WIDTH,
    STEREO_BASELINE,
    Scene,
    TrajectoryParams,
    kitti_like_intrinsics,
    make_scene,
    make_trajectory,
    trajectory_params,
)

__all__ = [
    "BACKDROP_OFFSET",
    "CAMERA_HEIGHT",
    "CEILING_HEIGHT",
    "LANE_OFFSET",
    "RING_RADIUS",
    "ROAD_HALF_WIDTH",
    "SIDEWALK_WIDTH",
    "STEREO_BASELINE",
    "Scene",
    "TrajectoryParams",
    "kitti_like_intrinsics",
    "make_scene",
    "make_trajectory",
    "render",
    "sequence_seed",
    "synthetic_pair",
    "trajectory_params",
    "write_dataset",
]

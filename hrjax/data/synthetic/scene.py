"""The world of the synthetic street: its constants, the scene (boxes along a ring road) and
the trajectories driven through it.

Frames (KITTI camera axes: x right, y down, z forward): the ``world`` frame of a trajectory is
its first camera, as in KITTI's ``poses/XX.txt``; the scene stores where that frame sits in the
ring's own frame (``T_ring_from_world``). NumPy, float64.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from hrjax.errors import HrjaxError

CAMERA_HEIGHT = 1.65  # m above the road (KITTI's camera height)
RING_RADIUS = 120.0  # radius of the road's centre line
LANE_OFFSET = 1.75  # the camera drives this far right of the centre line
ROAD_HALF_WIDTH = 7.0
SIDEWALK_WIDTH = 3.0
BACKDROP_OFFSET = 32.0  # backdrop cylinders at RING_RADIUS +- this
CEILING_HEIGHT = 40.0  # sky ceiling, m above the road
STEREO_BASELINE = 0.54  # only written into calib.txt (P1, P3), as KITTI

# Surface ids of the per-pixel hit buffer; boxes are SURF_BOX + box index.
SURF_GROUND, SURF_CEILING, SURF_OUTER, SURF_INNER, SURF_BOX = 0, 1, 2, 3, 4
# Box kinds.
BUILDING, CAR_BODY, CAR_CABIN, POLE, TRUNK, CANOPY = 0, 1, 2, 3, 4, 5

GROUND_Y = CAMERA_HEIGHT  # y is down; the camera rides at y = 0 in the ring frame
LIGHT = np.array([0.45, -1.0, 0.3]) / np.linalg.norm([0.45, -1.0, 0.3])  # towards the sun

_BUILDING_COLOURS = np.array(
    [
        [0.78, 0.70, 0.56], [0.62, 0.32, 0.24], [0.56, 0.56, 0.55], [0.86, 0.81, 0.68],
        [0.55, 0.60, 0.67], [0.77, 0.57, 0.32], [0.86, 0.86, 0.82], [0.42, 0.32, 0.26],
        [0.60, 0.68, 0.56], [0.80, 0.62, 0.60], [0.70, 0.45, 0.35], [0.47, 0.50, 0.58],
    ]
)
_CAR_COLOURS = np.array(
    [
        [0.90, 0.90, 0.90], [0.70, 0.72, 0.75], [0.12, 0.12, 0.14], [0.70, 0.10, 0.10],
        [0.12, 0.25, 0.60], [0.15, 0.35, 0.22], [0.85, 0.70, 0.15], [0.40, 0.42, 0.45],
    ]
)


@dataclass(frozen=True)
class TrajectoryParams:
    """The smooth functions of arc length that define a drive around the ring."""

    direction: int  # +1: counter-clockwise seen from above (left turns), -1: clockwise
    theta0: float  # start angle on the ring
    drift: np.ndarray  # (3, 3) rows (amplitude m, wavelength m, phase) of the lateral drift
    speed: np.ndarray  # (2, 3) rows (amplitude m/frame, period frames, phase) around 1 m/frame
    pitch: np.ndarray  # (2, 3) rows (amplitude rad, wavelength m, phase)
    roll: np.ndarray  # (2, 3)
    bounce: np.ndarray  # (1, 3) vertical camera motion (amplitude m, wavelength m, phase)


@dataclass(frozen=True, eq=False)
class Scene:
    """A street made from a seed. Box arrays are indexed by box; frames are described above."""

    seed: int
    trajectory: TrajectoryParams
    T_ring_from_world: np.ndarray  # (4, 4) the trajectory's first camera in the ring frame
    box_center: np.ndarray  # (N, 3) ring frame
    box_half: np.ndarray  # (N, 3) half extents along the box axes (radial, down, tangential)
    box_rotation: np.ndarray  # (N, 3, 3) columns = box axes in the ring frame
    box_kind: np.ndarray  # (N,) int
    box_colour: np.ndarray  # (N, 3)
    box_style: np.ndarray  # (N, 6) per-kind pattern parameters
    box_seed: np.ndarray  # (N,) uint32
    box_corners: np.ndarray  # (N, 8, 3) ring frame


def _periodic(spec: np.ndarray, x: np.ndarray | float) -> np.ndarray:
    """Sum of sinusoids: ``spec`` rows are (amplitude, wavelength, phase)."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    for amplitude, wavelength, phase in spec:
        out = out + amplitude * np.sin(2.0 * np.pi * x / wavelength + phase)
    return out


def _periodic_derivative(spec: np.ndarray, x: np.ndarray | float) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    for amplitude, wavelength, phase in spec:
        k = 2.0 * np.pi / wavelength
        out = out + amplitude * k * np.cos(k * x + phase)
    return out


def trajectory_params(seed: int) -> TrajectoryParams:
    rng = np.random.default_rng([int(seed), 1])
    deg = np.pi / 180.0

    def spec(n, amp, wavelength):
        return np.stack(
            [rng.uniform(*amp, n), rng.uniform(*wavelength, n), rng.uniform(0, 2 * np.pi, n)], axis=1
        )

    return TrajectoryParams(
        direction=int(rng.choice([-1, 1])),
        theta0=float(rng.uniform(-np.pi, np.pi)),
        drift=spec(3, (0.1, 0.25), (40.0, 120.0)),
        speed=spec(2, (0.03, 0.08), (30.0, 120.0)),
        pitch=spec(2, (0.2 * deg, 0.5 * deg), (8.0, 40.0)),
        roll=spec(2, (0.2 * deg, 0.5 * deg), (10.0, 50.0)),
        bounce=spec(1, (0.005, 0.015), (5.0, 15.0)),
    )


def _lane_radius(params: TrajectoryParams) -> float:
    return RING_RADIUS + params.direction * LANE_OFFSET


def _poses_at(params: TrajectoryParams, s: np.ndarray) -> np.ndarray:
    """(N,) arc lengths -> (N, 4, 4) T_ring_from_cam."""
    s = np.asarray(s, dtype=np.float64)
    d = params.direction
    lane = _lane_radius(params)
    r = lane + d * _periodic(params.drift, s)
    dr = d * _periodic_derivative(params.drift, s)
    theta = params.theta0 + d * s / lane
    e_r = np.stack([np.cos(theta), np.zeros_like(s), np.sin(theta)], axis=-1)
    e_t = np.stack([-np.sin(theta), np.zeros_like(s), np.cos(theta)], axis=-1)
    tangent = dr[:, None] * e_r + (r * d / lane)[:, None] * e_t
    forward = tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)
    down = np.broadcast_to(np.array([0.0, 1.0, 0.0]), forward.shape)
    right = np.cross(down, forward)
    R_heading = np.stack([right, down, forward], axis=-1)  # columns: camera axes in ring frame
    pitch = _periodic(params.pitch, s)
    roll = _periodic(params.roll, s)
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(s), np.zeros_like(s)
    R_pitch = np.stack(
        [np.stack([one, zero, zero], -1), np.stack([zero, cp, -sp], -1), np.stack([zero, sp, cp], -1)], -2
    )
    R_roll = np.stack(
        [np.stack([cr, -sr, zero], -1), np.stack([sr, cr, zero], -1), np.stack([zero, zero, one], -1)], -2
    )
    T = np.zeros(s.shape + (4, 4))
    T[..., :3, :3] = R_heading @ R_pitch @ R_roll
    T[..., :3, 3] = r[:, None] * e_r + _periodic(params.bounce, s)[:, None] * down
    T[..., 3, 3] = 1.0
    return T


def _arc_lengths(params: TrajectoryParams, num_frames: int) -> np.ndarray:
    frames = np.arange(num_frames, dtype=np.float64)
    step = 1.0 + _periodic(params.speed, frames)
    return np.concatenate([[0.0], np.cumsum(step[:-1])])[:num_frames]


def make_trajectory(num_frames: int, seed: int) -> np.ndarray:
    """(N, 4, 4) float64 camera-to-world poses of the drive of ``seed``; the first is identity.

    The camera moves forward 0.9-1.1 m per frame around the ring, turning 0.1-1 deg per frame
    (the curve plus a slow drift in its lane; left or right turns by seed), with pitch and roll
    under 1 deg and a centimetre of bounce.
    """
    if num_frames < 1:
        raise HrjaxError(f"make_trajectory: num_frames must be positive, got {num_frames}")
    params = trajectory_params(seed)
    T_ring_from_cam = _poses_at(params, _arc_lengths(params, num_frames))
    poses = np.linalg.inv(T_ring_from_cam[0])[None] @ T_ring_from_cam
    poses[0] = np.eye(4)  # exactly, as KITTI
    return poses


def _box_rotation(theta: np.ndarray) -> np.ndarray:
    """Boxes aligned with the ring at angle theta: axes (radial, down, tangential)."""
    c, s = np.cos(theta), np.sin(theta)
    zero, one = np.zeros_like(theta), np.ones_like(theta)
    e_r = np.stack([c, zero, s], -1)
    e_y = np.stack([zero, one, zero], -1)
    e_t = np.stack([-s, zero, c], -1)
    return np.stack([e_r, e_y, e_t], axis=-1)


class _BoxList:
    def __init__(self):
        self.rows = []

    def add(self, theta, radius, radial_half, height_bottom, height_top, tangential_half,
            kind, colour, style, box_seed, shift=0.0):
        """A box centred at ring angle ``theta`` (rad), ``radius``, between two heights above road."""
        self.rows.append(
            (theta, radius, radial_half, height_bottom, height_top, tangential_half, shift,
             kind, np.asarray(colour, np.float64), np.asarray(style, np.float64), box_seed)
        )


def _populate(rng: np.random.Generator, params: TrajectoryParams) -> _BoxList:
    boxes = _BoxList()
    two_pi = 2.0 * np.pi

    def next_seed():
        return int(rng.integers(0, 2**32 - 1))

    # Buildings on both sides, in blocks with occasional alleys.
    for side in (-1.0, 1.0):
        front = ROAD_HALF_WIDTH + SIDEWALK_WIDTH
        radius_front = RING_RADIUS + side * front
        arc = 0.0
        circumference = two_pi * radius_front
        while arc < circumference - 12.0:
            length = rng.uniform(8.0, 24.0)
            length = min(length, circumference - arc - 1.0)
            setback = rng.choice([0.0, 0.0, rng.uniform(0.5, 5.0)])
            depth = rng.uniform(7.0, 13.0)
            height = rng.choice([rng.uniform(6.0, 12.0), rng.uniform(10.0, 26.0)])
            theta = (arc + 0.5 * length) / radius_front
            centre_radius = radius_front + side * (setback + 0.5 * depth)
            colour = _BUILDING_COLOURS[rng.integers(len(_BUILDING_COLOURS))] + rng.uniform(-0.05, 0.05, 3)
            floor_height = rng.uniform(2.9, 3.6)
            window_period = rng.uniform(2.2, 3.6)
            window_width = rng.uniform(0.45, 0.7) * window_period
            window_height = rng.uniform(0.4, 0.6) * floor_height
            pattern = rng.integers(0, 3)  # plaster, bricks, panels
            shop = float(rng.random() < 0.5)
            boxes.add(theta, centre_radius, 0.5 * depth, 0.0, height, 0.5 * length, BUILDING, colour,
                      [floor_height, window_period, window_width, window_height, pattern, shop],
                      next_seed())
            gap = rng.choice([0.0, 0.0, rng.uniform(0.3, 1.5), rng.uniform(3.0, 8.0)])
            arc += length + gap

    # Parked cars along both kerbs and a few stopped in the oncoming lane.
    lanes = [(-5.25, 0.7), (5.25, 0.7), (-params.direction * LANE_OFFSET, 0.05)]
    for offset, density in lanes:
        radius = RING_RADIUS + offset
        arc = rng.uniform(0.0, 10.0)
        while arc < two_pi * radius - 10.0:
            length = rng.uniform(3.8, 4.8)
            if rng.random() < density:
                width = rng.uniform(1.65, 1.9)
                body_top = rng.uniform(0.85, 1.05)
                cabin_top = body_top + rng.uniform(0.4, 0.6)
                theta = (arc + 0.5 * length) / radius
                lateral = offset + rng.uniform(-0.15, 0.15)
                colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] + rng.uniform(-0.04, 0.04, 3)
                cabin_length = length * rng.uniform(0.45, 0.6)
                cabin_shift = rng.uniform(-0.15, 0.1) * length
                seed = next_seed()
                boxes.add(theta, RING_RADIUS + lateral, 0.5 * width, 0.0, body_top, 0.5 * length,
                          CAR_BODY, colour, [body_top, 0, 0, 0, 0, 0], seed)
                boxes.add(theta, RING_RADIUS + lateral, 0.5 * width - 0.08, body_top, cabin_top,
                          0.5 * cabin_length, CAR_CABIN, colour, [body_top, cabin_top, 0, 0, 0, 0], seed,
                          shift=cabin_shift)
                arc += length + rng.uniform(0.8, 3.0)
            else:
                arc += length + rng.uniform(2.0, 12.0)

    # Lamp posts and box trees on the sidewalks.
    for side in (-1.0, 1.0):
        radius_posts = RING_RADIUS + side * (ROAD_HALF_WIDTH + 0.6)
        radius_trees = RING_RADIUS + side * (ROAD_HALF_WIDTH + 1.8)
        arc = rng.uniform(0.0, 20.0)
        while arc < two_pi * radius_posts - 20.0:
            theta = arc / radius_posts
            boxes.add(theta, radius_posts, 0.1, 0.0, rng.uniform(5.5, 7.0), 0.1, POLE,
                      [0.45, 0.47, 0.5], [0] * 6, next_seed())
            if rng.random() < 0.6:
                theta_tree = (arc + rng.uniform(8.0, 14.0)) / radius_posts
                trunk_top = rng.uniform(2.0, 3.0)
                crown = rng.uniform(1.2, 2.0)
                boxes.add(theta_tree, radius_trees, 0.18, 0.0, trunk_top + 0.3, 0.18, TRUNK,
                          [0.36, 0.26, 0.18], [0] * 6, next_seed())
                green = np.array([0.22, 0.42, 0.16]) + rng.uniform(-0.06, 0.06, 3)
                boxes.add(theta_tree, radius_trees, crown, trunk_top, trunk_top + rng.uniform(2.0, 3.5),
                          crown, CANOPY, green, [0] * 6, next_seed())
            arc += rng.uniform(20.0, 32.0)
    return boxes


@functools.lru_cache(maxsize=16)
def make_scene(seed: int = 0) -> Scene:
    """The street of ``seed`` (deterministic; cached, arrays are read-only)."""
    seed = int(seed)
    params = trajectory_params(seed)
    rng = np.random.default_rng([seed, 2])
    rows = _populate(rng, params).rows
    theta = np.array([r[0] for r in rows])
    radius = np.array([r[1] for r in rows])
    rotation = _box_rotation(theta)
    bottom = np.array([r[3] for r in rows])
    top = np.array([r[4] for r in rows])
    shift = np.array([r[6] for r in rows])
    half = np.stack([np.array([r[2] for r in rows]), 0.5 * (top - bottom), np.array([r[5] for r in rows])], -1)
    centre = radius[:, None] * rotation[:, :, 0] + shift[:, None] * rotation[:, :, 2]
    centre[:, 1] = GROUND_Y - 0.5 * (top + bottom)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
    corners = centre[:, None, :] + np.einsum("nij,nkj->nki", rotation, signs[None] * half[:, None, :])
    T_ring_from_world = _poses_at(params, np.zeros(1))[0]
    arrays = dict(
        T_ring_from_world=T_ring_from_world,
        box_center=centre,
        box_half=half,
        box_rotation=rotation,
        box_kind=np.array([r[7] for r in rows], np.int64),
        box_colour=np.clip(np.stack([r[8] for r in rows]), 0.0, 1.0),
        box_style=np.stack([r[9] for r in rows]),
        box_seed=np.array([r[10] for r in rows], np.uint32),
        box_corners=corners,
    )
    for value in arrays.values():
        value.setflags(write=False)
    return Scene(seed=seed, trajectory=params, **arrays)


def kitti_like_intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) float64 K with KITTI's field of view: fx = fy = 0.58 W, principal point near centre."""
    f = 0.58 * width
    return np.array([[f, 0.0, 0.5 * width - 0.5], [0.0, f, 0.47 * height - 0.5], [0.0, 0.0, 1.0]])

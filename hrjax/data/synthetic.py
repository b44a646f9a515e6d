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
its first camera, as in KITTI's ``poses/XX.txt``; the scene stores where that frame sits in the
ring's own frame (``T_ring_from_world``). Everything here is NumPy (float64 inside), no JAX.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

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

_GROUND_Y = CAMERA_HEIGHT  # y is down; the camera rides at y = 0 in the ring frame
_LIGHT = np.array([0.45, -1.0, 0.3]) / np.linalg.norm([0.45, -1.0, 0.3])  # towards the sun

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


# ----------------------------------------------------------------------------------------------
# Scene and trajectory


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


def _trajectory_params(seed: int) -> TrajectoryParams:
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


def _invert(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def make_trajectory(num_frames: int, seed: int) -> np.ndarray:
    """(N, 4, 4) float64 camera-to-world poses of the drive of ``seed``; the first is identity.

    The camera moves forward 0.9-1.1 m per frame around the ring, turning 0.1-1 deg per frame
    (the curve plus a slow drift in its lane; left or right turns by seed), with pitch and roll
    under 1 deg and a centimetre of bounce.
    """
    if num_frames < 1:
        raise HrjaxError(f"make_trajectory: num_frames must be positive, got {num_frames}")
    params = _trajectory_params(seed)
    T_ring_from_cam = _poses_at(params, _arc_lengths(params, num_frames))
    poses = _invert(T_ring_from_cam[0])[None] @ T_ring_from_cam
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
    params = _trajectory_params(seed)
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
    centre[:, 1] = _GROUND_Y - 0.5 * (top + bottom)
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


# ----------------------------------------------------------------------------------------------
# Procedural textures (all evaluated at world points with a per-axis pixel footprint)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1) (a murmur-style finaliser on uint32)."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h.astype(np.float64) * (1.0 / 4294967296.0)


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int, period_x: int | None = None) -> np.ndarray:
    """Smooth value noise in [-1, 1] on the unit lattice (optionally periodic in x)."""
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    ix = x0.astype(np.int64)
    iy = y0.astype(np.int64)
    ix1 = ix + 1
    if period_x is not None:
        ix = np.mod(ix, period_x)
        ix1 = np.mod(ix1, period_x)
    iy1 = iy + 1
    sx = fx * fx * (3.0 - 2.0 * fx)
    sy = fy * fy * (3.0 - 2.0 * fy)
    top = _hash(ix, iy, seed) * (1.0 - sx) + _hash(ix1, iy, seed) * sx
    bottom = _hash(ix, iy1, seed) * (1.0 - sx) + _hash(ix1, iy1, seed) * sx
    return 2.0 * (top * (1.0 - sy) + bottom * sy) - 1.0


def _band_limit(footprint: np.ndarray, frequency: float) -> np.ndarray:
    """Weight of a texture component of ``frequency`` (cycles/m) seen with ``footprint`` (m/pixel).

    Full weight below 0.2 cycles per pixel, none above 0.5 (value noise has harmonics above its
    lattice frequency, so the fade starts well below Nyquist).
    """
    cycles_per_pixel = footprint * frequency
    return np.clip((0.5 - cycles_per_pixel) / 0.3, 0.0, 1.0)


def _fbm(x, y, footprint, seed, base_frequency, octaves, gain=0.5, period_x=None):
    """Band-limited multi-octave value noise, roughly in [-1, 1]."""
    out = np.zeros_like(x)
    amplitude = 1.0
    total = 0.0
    frequency = base_frequency
    for octave in range(octaves):
        weight = _band_limit(footprint, frequency)
        if np.any(weight > 0):
            if period_x is not None:
                cells = max(1, int(round(period_x * frequency)))
                fx = cells / period_x
                noise = _value_noise(x * fx, y * frequency, seed + 7919 * octave, cells)
            else:
                noise = _value_noise(x * frequency, y * frequency, seed + 7919 * octave)
            out = out + amplitude * weight * noise
        total += amplitude
        amplitude *= gain
        frequency *= 2.0
    return out / total


def _pulse_integral(x: np.ndarray, period: float, width: float) -> np.ndarray:
    cell = np.floor(x / period)
    return cell * width + np.clip(x - cell * period, 0.0, width)


def _pulse(x: np.ndarray, period: float | np.ndarray, width: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train: 1 where (x mod period) < width, averaged over the footprint."""
    half = 0.5 * np.maximum(footprint, 1e-6)
    return (_pulse_integral(x + half, period, width) - _pulse_integral(x - half, period, width)) / (2 * half)


def _box_step(x: np.ndarray, edge: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered step: 1 for x > edge."""
    return np.clip((x - edge) / np.maximum(footprint, 1e-6) + 0.5, 0.0, 1.0)


def _band(x, low, high, footprint):
    """Box-filtered indicator of low < x < high."""
    return _box_step(x, low, footprint) * (1.0 - _box_step(x, high, footprint))


def _noise_footprint(fp_a: np.ndarray, fp_b: np.ndarray) -> np.ndarray:
    # Between the geometric mean and the max of the two axes: value noise is isotropic, the
    # footprint is not (grazing views); the max would blur the road, the mean alone aliases.
    return np.sqrt(np.sqrt(fp_a * fp_b) * np.maximum(fp_a, fp_b))


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t)[..., None]
    return a * (1.0 - t) + b * t


def _sky_colour(height: np.ndarray, x: np.ndarray, y: np.ndarray, footprint: np.ndarray, seed: int,
                period_x: float | None = None) -> np.ndarray:
    """Sky albedo: a gradient with height above the road plus soft clouds."""
    h = np.clip(height / CEILING_HEIGHT, 0.0, 1.0)[..., None]
    horizon = np.array([0.80, 0.86, 0.93])
    zenith = np.array([0.42, 0.60, 0.88])
    colour = horizon * (1.0 - h) + zenith * h
    clouds = _fbm(x, y, footprint, seed + 11, 1.0 / 40.0, 4, gain=0.55, period_x=period_x)
    cover = np.clip(2.5 * clouds + 0.2, 0.0, 1.0)
    return _mix(colour, np.array([0.95, 0.95, 0.96]), 0.8 * cover)


def _texture_ground(P, dPdu, dPdv, seed):
    """Road, kerbs, sidewalks and the ground between buildings (ring-frame points)."""
    x, z = P[:, 0], P[:, 2]
    r = np.hypot(x, z)
    e_r = np.stack([x / r, np.zeros_like(r), z / r], -1)
    e_t = np.stack([-z / r, np.zeros_like(r), x / r], -1)
    fp_offset = np.abs(np.sum(e_r * dPdu, -1)) + np.abs(np.sum(e_r * dPdv, -1))
    fp_arc = (RING_RADIUS / r) * (np.abs(np.sum(e_t * dPdu, -1)) + np.abs(np.sum(e_t * dPdv, -1)))
    fp = _noise_footprint(fp_offset, fp_arc)
    offset = r - RING_RADIUS
    circumference = 2 * np.pi * RING_RADIUS
    arc = np.mod(np.arctan2(z, x), 2 * np.pi) * RING_RADIUS

    noise = _fbm(x, z, fp, seed + 1, 0.25, 7, gain=0.7)
    fine = _fbm(x, z, fp, seed + 2, 4.0, 3, gain=0.8)
    asphalt = np.array([0.30, 0.30, 0.31]) * (1.0 + 0.6 * noise + 0.6 * fine)[:, None]
    patches = _fbm(x, z, fp, seed + 3, 1.0 / 12.0, 2)
    asphalt = asphalt * (1.0 + 0.15 * np.clip(patches, -1, 1))[:, None]

    dash_period = circumference / round(circumference / 9.0)
    dashes = _pulse(arc, dash_period, 3.0, fp_arc)
    markings = np.zeros_like(offset)
    for centre, dashed in ((0.0, True), (-3.5, True), (3.5, True), (-6.8, False), (6.8, False)):
        line = _band(offset, centre - 0.075, centre + 0.075, fp_offset)
        markings = np.maximum(markings, line * (dashes if dashed else 1.0))
    road = _mix(asphalt, np.array([0.88, 0.88, 0.84]), markings)

    tile_period = circumference / round(circumference / 0.6)
    joints = np.maximum(
        1.0 - _pulse(arc, tile_period, tile_period - 0.04, fp_arc),
        1.0 - _pulse(offset + 0.02, 0.6, 0.56, fp_offset),
    )
    pavement = np.array([0.62, 0.60, 0.56]) * (1.0 + 0.25 * noise + 0.2 * fine)[:, None]
    pavement = _mix(pavement, np.array([0.40, 0.39, 0.37]), 0.8 * joints)
    kerb = np.array([0.72, 0.72, 0.70]) * (1.0 + 0.1 * fine)[:, None]
    yard = np.array([0.36, 0.40, 0.26]) * (1.0 + 0.35 * noise + 0.15 * fine)[:, None]

    distance = np.abs(offset)
    out = _mix(road, kerb, _box_step(distance, ROAD_HALF_WIDTH, fp_offset))
    out = _mix(out, pavement, _box_step(distance, ROAD_HALF_WIDTH + 0.25, fp_offset))
    out = _mix(out, yard, _box_step(distance, ROAD_HALF_WIDTH + SIDEWALK_WIDTH + 0.5, fp_offset))
    return out


def _texture_backdrop(P, dPdu, dPdv, radius, seed):
    """Backdrop cylinder: a distant skyline under the sky."""
    x, z = P[:, 0], P[:, 2]
    circumference = 2 * np.pi * radius
    e_t = np.stack([-z / radius, np.zeros_like(x), x / radius], -1)
    fp_a = np.abs(np.sum(e_t * dPdu, -1)) + np.abs(np.sum(e_t * dPdv, -1))
    fp_b = np.abs(dPdu[:, 1]) + np.abs(dPdv[:, 1])
    fp = _noise_footprint(fp_a, fp_b)
    a = np.mod(np.arctan2(z, x), 2 * np.pi) * radius
    height = _GROUND_Y - P[:, 1]
    blocks = int(round(circumference / 14.0))
    block = np.mod(np.floor(a / (circumference / blocks)).astype(np.int64), blocks)
    skyline = 12.0 + 22.0 * _hash(block, np.zeros_like(block), seed + 5) ** 1.5
    tone = 0.45 + 0.2 * _hash(block, np.ones_like(block), seed + 5)
    city = np.array([0.85, 0.9, 1.0]) * tone[:, None]
    windows = _pulse(a, 3.0, 1.4, fp_a) * _pulse(height, 3.2, 1.5, fp_b)
    city = city * (1.0 - 0.25 * windows + 0.1 * _fbm(a, height, fp, seed + 6, 0.2, 4, period_x=circumference))[:, None]
    sky = _sky_colour(height, a, height, fp, seed, period_x=circumference)
    return _mix(sky, city, 1.0 - _box_step(height, skyline, fp_b))


def _texture_ceiling(P, dPdu, dPdv, seed):
    fp = np.maximum(np.hypot(dPdu[:, 0], dPdu[:, 2]), np.hypot(dPdv[:, 0], dPdv[:, 2]))
    return _sky_colour(np.full(len(P), CEILING_HEIGHT), P[:, 0], P[:, 2], fp, seed)


def _texture_boxes(P, dPdu, dPdv, box, axis, scene):
    """All box hits at once: per-pixel box index and hit face axis (0 radial, 1 vertical, 2 tangential)."""
    R = scene.box_rotation[box]
    half = scene.box_half[box]
    q = np.einsum("nji,nj->ni", R, P - scene.box_center[box])  # local coordinates
    dq_du = np.einsum("nji,nj->ni", R, dPdu)
    dq_dv = np.einsum("nji,nj->ni", R, dPdv)
    # face coordinates: a horizontal along the face (from its left corner), b height above road
    along = np.where(axis == 0, 2, 0)
    rows = np.arange(len(box))
    a = q[rows, along] + half[rows, along]
    fp_a = np.abs(dq_du[rows, along]) + np.abs(dq_dv[rows, along])
    b = _GROUND_Y - P[:, 1]
    fp_b = np.abs(dPdu[:, 1]) + np.abs(dPdv[:, 1])
    top = axis == 1
    b = np.where(top, q[:, 2] + half[:, 2], b)  # roofs: a radial, b tangential
    fp_b = np.where(top, np.abs(dq_du[:, 2]) + np.abs(dq_dv[:, 2]), fp_b)
    a = np.where(top, q[:, 0] + half[:, 0], a)
    fp_a = np.where(top, np.abs(dq_du[:, 0]) + np.abs(dq_dv[:, 0]), fp_a)
    fp = _noise_footprint(fp_a, fp_b)
    kind = scene.box_kind[box]
    colour = scene.box_colour[box]
    style = scene.box_style[box]
    seeds = scene.box_seed[box]
    out = np.zeros((len(box), 3))

    for k, painter in ((BUILDING, _paint_building), (CAR_BODY, _paint_car_body), (CAR_CABIN, _paint_car_cabin),
                       (POLE, _paint_plain), (TRUNK, _paint_plain), (CANOPY, _paint_canopy)):
        sel = np.flatnonzero(kind == k)
        if sel.size:
            out[sel] = painter(a[sel], b[sel], fp_a[sel], fp_b[sel], fp[sel], axis[sel], colour[sel],
                               style[sel], seeds[sel], half[sel], box[sel])
    return out


def _seeded_noise(a, b, fp, seeds, base_frequency, octaves, gain=0.5):
    # The per-box seed shifts the lattice instead of reseeding the hash (vectorised over boxes).
    shift = (seeds.astype(np.float64) % 9973.0) * 17.0
    return _fbm(a + shift, b + shift * 0.5, fp, 12345, base_frequency, octaves, gain)


def _paint_building(a, b, fp_a, fp_b, fp, axis, colour, style, seeds, half, box):
    floor_h, period, win_w, win_h, pattern, shop = (style[:, i] for i in range(6))
    grain = _seeded_noise(a, b, fp, seeds, 0.5, 7, gain=0.75)
    wall = colour * (1.0 + 0.35 * grain)[:, None]
    # Bricks (pattern 1): 0.5 x 0.25 m with offset rows; panels (pattern 2): 1.5 m grid.
    row = np.floor(b / 0.25)
    brick_joint = np.maximum(
        1.0 - _pulse(b, 0.25, 0.22, fp_b), 1.0 - _pulse(a + 0.25 * np.mod(row, 2), 0.5, 0.47, fp_a)
    )
    panel_joint = np.maximum(1.0 - _pulse(b, 1.5, 1.45, fp_b), 1.0 - _pulse(a, 1.5, 1.45, fp_a))
    joints = np.where(pattern == 1, brick_joint, np.where(pattern == 2, panel_joint, 0.0))
    wall = wall * (1.0 - 0.3 * joints)[:, None]
    brick_tint = 1.0 + 0.1 * _value_noise(np.floor(a / 0.5 + 0.5 * np.mod(row, 2)), row, 77)
    wall = wall * np.where(pattern == 1, brick_tint, 1.0)[:, None]

    width = 2 * np.where(axis == 0, half[:, 2], half[:, 0])
    height = 2 * half[:, 1]
    count = np.maximum(np.floor((width - 0.6) / period), 0)
    start = 0.5 * (width - count * period)
    in_range = _band(a, start, start + count * period, fp_a) * _band(b, floor_h, height - 0.8, fp_b)
    sill = 0.35 * floor_h
    windows = (
        _pulse(a - start - 0.5 * (period - win_w), period, win_w, fp_a)
        * _pulse(b - sill, floor_h, win_h, fp_b)
        * in_range
    )
    cell = np.floor((a - start) / period) + 131.0 * np.floor(b / floor_h)
    glass_tone = _hash(cell.astype(np.int64), seeds.astype(np.int64), 3)
    glass = np.array([0.16, 0.20, 0.26]) * (0.7 + 0.9 * glass_tone)[:, None]
    lit = (glass_tone > 0.9)[:, None]
    glass = np.where(lit, np.array([0.85, 0.75, 0.45]), glass)
    # Ground floor: shop windows (style[5]) or a plinth; a cornice at the top.
    shop_glass = _pulse(a - 0.6, 4.5, 3.3, fp_a) * _band(b, 0.4, 0.72 * floor_h, fp_b) * shop
    plinth = _band(b, -1.0, 0.5, fp_b)
    cornice = _band(b, height - 0.5, height + 1.0, fp_b)
    out = _mix(wall, glass, np.maximum(windows, shop_glass))
    out = _mix(out, colour * 0.55, np.maximum(plinth * (1 - shop_glass), cornice))
    roof = np.array([0.30, 0.28, 0.27]) * (1.0 + 0.2 * grain)[:, None]
    return np.where((axis == 1)[:, None], roof, out)


def _paint_car_body(a, b, fp_a, fp_b, fp, axis, colour, style, seeds, half, box):
    grain = _seeded_noise(a, b, fp, seeds, 1.0, 6, gain=0.75)
    paint = colour * (1.0 + 0.25 * grain)[:, None]
    wheels = _band(b, -1.0, 0.38, fp_b)
    tyres = np.array([0.07, 0.07, 0.08]) * (1.0 + 0.3 * grain)[:, None]
    stripe = _band(b, 0.55, 0.6, fp_b) * (axis == 0)  # a trim line along the sides
    lights = _band(b, 0.6, 0.78, fp_b) * (axis == 2) * (
        _band(a, 0.1, 0.45, fp_a) + _band(a, 2 * half[:, 0] - 0.45, 2 * half[:, 0] - 0.1, fp_a)
    )
    out = _mix(paint, tyres, wheels)
    out = _mix(out, paint * 0.6, stripe)
    return _mix(out, np.array([0.95, 0.85, 0.6]), np.clip(lights, 0, 1))


def _paint_car_cabin(a, b, fp_a, fp_b, fp, axis, colour, style, seeds, half, box):
    body_top, cabin_top = style[:, 0], style[:, 1]
    side_width = 2 * half[:, 2]
    glass_side = _band(a, 0.15, side_width - 0.15, fp_a) * (1 - _band(a, 0.5 * side_width - 0.06, 0.5 * side_width + 0.06, fp_a))
    glass_front = _band(a, 0.12, 2 * half[:, 0] - 0.12, fp_a)
    glass = np.where(axis == 0, glass_side, glass_front) * _band(b, body_top + 0.08, cabin_top - 0.08, fp_b)
    glass = np.where(axis == 1, 0.0, glass)
    tone = np.array([0.10, 0.12, 0.15]) * (1.0 + 0.5 * _seeded_noise(a, b, fp, seeds, 1.0, 3))[:, None]
    return _mix(colour, tone, glass)


def _paint_plain(a, b, fp_a, fp_b, fp, axis, colour, style, seeds, half, box):
    grain = _seeded_noise(a, b, fp, seeds, 1.0, 5, gain=0.7)
    return colour * (1.0 + 0.3 * grain)[:, None]


def _paint_canopy(a, b, fp_a, fp_b, fp, axis, colour, style, seeds, half, box):
    leaves = _seeded_noise(a, b, fp, seeds, 0.7, 6, gain=0.8)
    return colour * (1.0 + 0.6 * leaves)[:, None]


# ----------------------------------------------------------------------------------------------
# Ray casting


def _cylinder_hit(O, D, radius, inside):
    """Ray parameter of the hit with the vertical cylinder x^2 + z^2 = radius^2 (inf if none)."""
    a = D[..., 0] ** 2 + D[..., 2] ** 2
    b = 2.0 * (O[0] * D[..., 0] + O[2] * D[..., 2])
    c = O[0] ** 2 + O[2] ** 2 - radius**2
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (-b + root) / (2.0 * a) if inside else (-b - root) / (2.0 * a)
    ok = (disc >= 0.0) & (a > 0.0) & (t > 0.0)
    return np.where(ok, t, np.inf)


def _cast_world(O, D, t, surf):
    """Nearest hits of the rays ``O + t D`` (D: (H, W, 3)) with the road plane, the ceiling and
    the backdrop cylinders, updated in place in t and surf."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(D[..., 1] > 0, (_GROUND_Y - O[1]) / D[..., 1], np.inf)
        t_ceiling = np.where(D[..., 1] < 0, (_GROUND_Y - CEILING_HEIGHT - O[1]) / D[..., 1], np.inf)
    t_outer = _cylinder_hit(O, D, RING_RADIUS + BACKDROP_OFFSET, inside=True)
    t_inner = _cylinder_hit(O, D, RING_RADIUS - BACKDROP_OFFSET, inside=False)
    for candidate, sid in ((t_ground, SURF_GROUND), (t_ceiling, SURF_CEILING), (t_outer, SURF_OUTER),
                           (t_inner, SURF_INNER)):
        closer = candidate < t
        t[closer] = candidate[closer]
        surf[closer] = sid


_BOX_EDGES = np.array([(a, a ^ bit) for a in range(8) for bit in (1, 2, 4) if a < a ^ bit])
_NEAR = 1e-2  # near plane for screen-space bounds of boxes that cross the camera plane


def _box_rectangles(scene, T_cam_from_ring, K, height, width):
    """Screen rectangles [u0, u1) x [v0, v1) bounding each box's part in front of the camera,
    and the nearest camera z of that part (an exact lower bound: z is linear, so a vertex)."""
    corners = scene.box_corners @ T_cam_from_ring[:3, :3].T + T_cam_from_ring[:3, 3]  # (N, 8, 3)
    a = corners[:, _BOX_EDGES[:, 0]]
    b = corners[:, _BOX_EDGES[:, 1]]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (_NEAR - a[..., 2]) / (b[..., 2] - a[..., 2])
    crosses = (s > 0) & (s < 1)
    clipped = a + np.where(crosses, s, 0.0)[..., None] * (b - a)
    points = np.concatenate([corners, clipped], axis=1)  # corners and edge/near-plane crossings
    usable = np.concatenate([corners[..., 2] >= _NEAR, crosses], axis=1)
    z = np.where(usable, points[..., 2], np.inf)
    z_safe = np.where(usable, points[..., 2], 1.0)
    u = (K[0, 0] * points[..., 0] + K[0, 1] * points[..., 1]) / z_safe + K[0, 2]
    v = K[1, 1] * points[..., 1] / z_safe + K[1, 2]
    big = 1e9
    u0 = np.floor(np.where(usable, u, big).min(axis=1).clip(-1, width + 1))
    u1 = np.ceil(np.where(usable, u, -big).max(axis=1).clip(-1, width + 1)) + 1
    v0 = np.floor(np.where(usable, v, big).min(axis=1).clip(-1, height + 1))
    v1 = np.ceil(np.where(usable, v, -big).max(axis=1).clip(-1, height + 1)) + 1
    rect = np.stack([u0.clip(0, width), u1.clip(0, width), v0.clip(0, height), v1.clip(0, height)], 1)
    z_min = z.min(axis=1)
    on_screen = usable.any(axis=1) & (rect[:, 1] > rect[:, 0]) & (rect[:, 3] > rect[:, 2])
    return rect.astype(np.int64), z_min, on_screen


def _cast_boxes(scene, T_cam_from_ring, K, O, D, t, surf, face):
    """Nearest hits with the boxes, near to far, each tested only inside its screen rectangle."""
    H, W = t.shape
    rect, z_min, on_screen = _box_rectangles(scene, T_cam_from_ring, K, H, W)
    candidates = np.flatnonzero(on_screen)
    for n in candidates[np.argsort(z_min[candidates], kind="stable")]:
        u0, u1, v0, v1 = rect[n]
        t_rect = t[v0:v1, u0:u1]
        if z_min[n] > t_rect.max():  # behind everything already seen in its rectangle
            continue
        R = scene.box_rotation[n]
        half = scene.box_half[n]
        o = R.T @ (O - scene.box_center[n])
        d = D[v0:v1, u0:u1] @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-half - o) * inv
            t2 = (half - o) * inv
        t_min = np.minimum(t1, t2)
        t_near = t_min.max(axis=-1)
        t_far = np.maximum(t1, t2).min(axis=-1)
        hit = (t_near <= t_far) & (t_near > 1e-4) & (t_near < t_rect)
        if not hit.any():
            continue
        t_rect[hit] = t_near[hit]
        surf[v0:v1, u0:u1][hit] = SURF_BOX + n
        face[v0:v1, u0:u1][hit] = np.argmax(t_min, axis=-1)[hit]


def render(scene: Scene, T_world_from_cam, K, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one view of ``scene``.

    Args:
      scene: from ``make_scene``.
      T_world_from_cam: (4, 4) camera-to-world pose (world = the trajectory's first camera).
      K: (3, 3) intrinsics (last row 0, 0, 1), pixel centres at integer coordinates.
      height, width: image size.

    Returns:
      image: (H, W, 3) float32 in [0, 1], the colour at each pixel centre's ray.
      depth: (H, W) float32 z-depth in the camera, finite and positive everywhere.
    """
    T_world_from_cam = np.asarray(T_world_from_cam, np.float64)
    K = np.asarray(K, np.float64)
    if T_world_from_cam.shape != (4, 4) or K.shape != (3, 3):
        raise HrjaxError(f"render: expected a (4, 4) pose and (3, 3) K, got {T_world_from_cam.shape}, {K.shape}")
    if height < 1 or width < 1:
        raise HrjaxError(f"render: image size must be positive, got {height}x{width}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise HrjaxError("render: K must have last row (0, 0, 1)")
    T_ring_from_cam = scene.T_ring_from_world @ T_world_from_cam
    T_cam_from_ring = _invert(T_ring_from_cam)
    R = T_ring_from_cam[:3, :3]
    O = T_ring_from_cam[:3, 3]
    K_inv = np.linalg.inv(K)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    # Camera rays with z = 1, so the ray parameter of a hit is its z-depth.
    rays = K_inv[:, 0] * u[..., None] + K_inv[:, 1] * v[..., None] + K_inv[:, 2]
    rays = rays / rays[..., 2:3]
    D = rays @ R.T
    t = np.full((height, width), np.inf)
    surf = np.full((height, width), -1, np.int64)
    face = np.zeros((height, width), np.int64)
    _cast_world(O, D, t, surf)
    _cast_boxes(scene, T_cam_from_ring, K, O, D, t, surf, face)

    # Hit points, normals and ray differentials (the pixel footprint on each surface).
    t_flat = t.reshape(-1)
    surf_flat = surf.reshape(-1)
    face_flat = face.reshape(-1)
    D_flat = D.reshape(-1, 3)
    P = O + t_flat[:, None] * D_flat
    normal = np.zeros_like(P)
    normal[surf_flat == SURF_GROUND] = [0.0, -1.0, 0.0]
    normal[surf_flat == SURF_CEILING] = [0.0, 1.0, 0.0]
    for sid, sign in ((SURF_OUTER, -1.0), (SURF_INNER, 1.0)):
        sel = surf_flat == sid
        radial = P[sel] * np.array([1.0, 0.0, 1.0])
        normal[sel] = sign * radial / np.linalg.norm(radial, axis=-1, keepdims=True)
    boxes = np.flatnonzero(surf_flat >= SURF_BOX)
    box = surf_flat[boxes] - SURF_BOX
    axis = face_flat[boxes]
    rot = scene.box_rotation[box]
    box_axis = rot[np.arange(len(box)), :, axis]
    local = np.einsum("nji,nj->ni", rot, P[boxes] - scene.box_center[box])
    sign = np.sign(local[np.arange(len(box)), axis])
    normal[boxes] = box_axis * sign[:, None]
    D_u = R @ K_inv[:, 0]
    D_v = R @ K_inv[:, 1]
    n_dot_D = np.sum(normal * D_flat, -1)
    n_dot_D = np.where(np.abs(n_dot_D) < 1e-9, -1e-9, n_dot_D)
    dPdu = t_flat[:, None] * (D_u - (normal @ D_u / n_dot_D)[:, None] * D_flat)
    dPdv = t_flat[:, None] * (D_v - (normal @ D_v / n_dot_D)[:, None] * D_flat)

    seed = scene.seed * 7 + 1
    colour = np.zeros_like(P)
    sel = np.flatnonzero(surf_flat == SURF_GROUND)
    colour[sel] = _texture_ground(P[sel], dPdu[sel], dPdv[sel], seed)
    sel = np.flatnonzero(surf_flat == SURF_CEILING)
    colour[sel] = _texture_ceiling(P[sel], dPdu[sel], dPdv[sel], seed)
    for sid, radius in ((SURF_OUTER, RING_RADIUS + BACKDROP_OFFSET), (SURF_INNER, RING_RADIUS - BACKDROP_OFFSET)):
        sel = np.flatnonzero(surf_flat == sid)
        colour[sel] = _texture_backdrop(P[sel], dPdu[sel], dPdv[sel], radius, seed + sid)
    if boxes.size:
        colour[boxes] = _texture_boxes(P[boxes], dPdu[boxes], dPdv[boxes], box, axis, scene)
    # View-independent shading: a function of the surface normal only; the sky is unlit.
    lit = surf_flat != SURF_CEILING
    shade = np.where(lit, 0.62 + 0.38 * np.clip(normal @ _LIGHT, 0.0, 1.0), 1.0)
    backdrop = (surf_flat == SURF_OUTER) | (surf_flat == SURF_INNER)
    shade = np.where(backdrop, 1.0, shade)
    image = np.clip(colour * shade[:, None], 0.0, 1.0).reshape(height, width, 3)
    return image.astype(np.float32), t.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Convenience: pairs in memory, datasets on disk


def synthetic_pair(height: int, width: int, seed: int = 0, frame: int = 0) -> dict[str, np.ndarray]:
    """A consecutive pair with exact depths, K and ``T_ref_from_tgt`` (target = frame + 1).

    Returns dict(target (H,W,3), reference (H,W,3), target_depth (H,W), reference_depth (H,W),
    K (3,3), T_ref_from_tgt (4,4)); images and depths float32, K and the pose float64.
    """
    scene = make_scene(seed)
    poses = make_trajectory(frame + 2, seed)
    K = kitti_like_intrinsics(height, width)
    reference, reference_depth = render(scene, poses[frame], K, height, width)
    target, target_depth = render(scene, poses[frame + 1], K, height, width)
    return dict(
        target=target,
        reference=reference,
        target_depth=target_depth,
        reference_depth=reference_depth,
        K=K,
        T_ref_from_tgt=_invert(poses[frame]) @ poses[frame + 1],
    )


def sequence_seed(seed: int, sequence: int) -> int:
    """The scene seed of sequence ``sequence`` of a dataset made with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(sequence)]).generate_state(1)[0] >> 1)


def _format_row(values) -> str:
    return " ".join(f"{x:.12e}" for x in values)


def write_dataset(
    out_dir,
    num_sequences: int,
    num_frames: int,
    height: int,
    width: int,
    seed: int = 0,
    *,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Render ``num_sequences`` drives of ``num_frames`` frames in KITTI odometry layout.

    Writes ``sequences/XX/image_2/NNNNNN.png`` (8-bit RGB), ``sequences/XX/depth/NNNNNN.npy``
    (float32 exact z-depth of the rendered view), ``sequences/XX/calib.txt`` (P0..P3 as KITTI,
    P0 = P2 = K [I | 0]), ``sequences/XX/times.txt`` (10 Hz), ``poses/XX.txt`` (camera-to-world,
    12 numbers per line, first pose identity) and ``synthetic.json`` (the parameters). Output is
    a pure function of the arguments. ``progress(n)`` is called after every n frames written.
    """
    import cv2

    for name, value in (("sequences", num_sequences), ("frames", num_frames), ("height", height), ("width", width)):
        if int(value) < 1:
            raise HrjaxError(f"make-synthetic: --{name} must be positive, got {value}")
    if num_frames < 2:
        raise HrjaxError(f"make-synthetic: --frames must be at least 2 (training uses pairs), got {num_frames}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise HrjaxError(f"make-synthetic: {out} exists and is not a folder")
    K = kitti_like_intrinsics(height, width)
    P_left = np.hstack([K, np.zeros((3, 1))])
    P_right = np.hstack([K, np.array([[-K[0, 0] * STEREO_BASELINE], [0.0], [0.0]])])
    threads = num_threads or min(4, os.cpu_count() or 1)

    def write_frame(scene, pose, folder, index):
        image, depth = render(scene, pose, K, height, width)
        bgr = np.round(image[..., ::-1] * 255.0).astype(np.uint8)
        path = folder / "image_2" / f"{index:06d}.png"
        if not cv2.imwrite(str(path), bgr):
            raise HrjaxError(f"make-synthetic: cannot write {path}")
        np.save(folder / "depth" / f"{index:06d}.npy", depth)

    (out / "poses").mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(threads) as pool:
        for sequence in range(num_sequences):
            name = f"{sequence:02d}"
            folder = out / "sequences" / name
            (folder / "image_2").mkdir(parents=True, exist_ok=True)
            (folder / "depth").mkdir(parents=True, exist_ok=True)
            scene_seed = sequence_seed(seed, sequence)
            scene = make_scene(scene_seed)
            poses = make_trajectory(num_frames, scene_seed)
            with open(folder / "calib.txt", "w") as f:
                for label, P in (("P0", P_left), ("P1", P_right), ("P2", P_left), ("P3", P_right)):
                    f.write(f"{label}: {_format_row(P.reshape(-1))}\n")
            with open(folder / "times.txt", "w") as f:
                f.writelines(f"{0.1 * i:.6e}\n" for i in range(num_frames))
            with open(out / "poses" / f"{name}.txt", "w") as f:
                f.writelines(_format_row(T[:3].reshape(-1)) + "\n" for T in poses)
            futures = [pool.submit(write_frame, scene, poses[i], folder, i) for i in range(num_frames)]
            for future in futures:
                future.result()
                if progress is not None:
                    progress(1)
    meta = dict(generator="hrjax.data.synthetic", seed=int(seed), sequences=int(num_sequences),
                frames=int(num_frames), height=int(height), width=int(width), K=K.tolist(),
                sequence_seeds=[sequence_seed(seed, s) for s in range(num_sequences)])
    (out / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out

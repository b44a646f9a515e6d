"""Procedural textures of the synthetic street, evaluated at world points with a per-axis
pixel footprint (from ray differentials) and box-filtered over it, so they do not alias.

Appearance is pure albedo (multi-octave value noise, bricks, windows, lane markings) fixed in
world coordinates, so photometric consistency between views is exact up to interpolation.
"""

from __future__ import annotations

import numpy as np

from hrjax.data.synthetic.scene import (
    BUILDING, CANOPY, CAR_BODY, CAR_CABIN, CEILING_HEIGHT, GROUND_Y, POLE, RING_RADIUS, ROAD_HALF_WIDTH,
    SIDEWALK_WIDTH, TRUNK,
)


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


def texture_ground(P, dPdu, dPdv, seed):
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


def texture_backdrop(P, dPdu, dPdv, radius, seed):
    """Backdrop cylinder: a distant skyline under the sky."""
    x, z = P[:, 0], P[:, 2]
    circumference = 2 * np.pi * radius
    e_t = np.stack([-z / radius, np.zeros_like(x), x / radius], -1)
    fp_a = np.abs(np.sum(e_t * dPdu, -1)) + np.abs(np.sum(e_t * dPdv, -1))
    fp_b = np.abs(dPdu[:, 1]) + np.abs(dPdv[:, 1])
    fp = _noise_footprint(fp_a, fp_b)
    a = np.mod(np.arctan2(z, x), 2 * np.pi) * radius
    height = GROUND_Y - P[:, 1]
    blocks = int(round(circumference / 14.0))
    block = np.mod(np.floor(a / (circumference / blocks)).astype(np.int64), blocks)
    skyline = 12.0 + 22.0 * _hash(block, np.zeros_like(block), seed + 5) ** 1.5
    tone = 0.45 + 0.2 * _hash(block, np.ones_like(block), seed + 5)
    city = np.array([0.85, 0.9, 1.0]) * tone[:, None]
    windows = _pulse(a, 3.0, 1.4, fp_a) * _pulse(height, 3.2, 1.5, fp_b)
    city = city * (1.0 - 0.25 * windows + 0.1 * _fbm(a, height, fp, seed + 6, 0.2, 4, period_x=circumference))[:, None]
    sky = _sky_colour(height, a, height, fp, seed, period_x=circumference)
    return _mix(sky, city, 1.0 - _box_step(height, skyline, fp_b))


def texture_ceiling(P, dPdu, dPdv, seed):
    fp = np.maximum(np.hypot(dPdu[:, 0], dPdu[:, 2]), np.hypot(dPdv[:, 0], dPdv[:, 2]))
    return _sky_colour(np.full(len(P), CEILING_HEIGHT), P[:, 0], P[:, 2], fp, seed)


def texture_boxes(P, dPdu, dPdv, box, axis, scene):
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
    b = GROUND_Y - P[:, 1]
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

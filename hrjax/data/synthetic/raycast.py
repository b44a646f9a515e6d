"""Rendering the synthetic street by vectorised ray casting: exact depth for every pixel.

Each ray hits the ground, the two backdrop cylinders, the sky ceiling or a box; the colour is
the hit surface's albedo times a shading factor that depends only on its normal.
"""

from __future__ import annotations

import numpy as np

from hrjax.data.synthetic.scene import (
    BACKDROP_OFFSET, CEILING_HEIGHT, GROUND_Y, LIGHT, RING_RADIUS, SURF_BOX, SURF_CEILING, SURF_GROUND,
    SURF_INNER, SURF_OUTER, Scene,
)
from hrjax.data.synthetic.textures import texture_backdrop, texture_boxes, texture_ceiling, texture_ground
from hrjax.errors import HrjaxError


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
        t_ground = np.where(D[..., 1] > 0, (GROUND_Y - O[1]) / D[..., 1], np.inf)
        t_ceiling = np.where(D[..., 1] < 0, (GROUND_Y - CEILING_HEIGHT - O[1]) / D[..., 1], np.inf)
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
    T_cam_from_ring = np.linalg.inv(T_ring_from_cam)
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
    colour[sel] = texture_ground(P[sel], dPdu[sel], dPdv[sel], seed)
    sel = np.flatnonzero(surf_flat == SURF_CEILING)
    colour[sel] = texture_ceiling(P[sel], dPdu[sel], dPdv[sel], seed)
    for sid, radius in ((SURF_OUTER, RING_RADIUS + BACKDROP_OFFSET), (SURF_INNER, RING_RADIUS - BACKDROP_OFFSET)):
        sel = np.flatnonzero(surf_flat == sid)
        colour[sel] = texture_backdrop(P[sel], dPdu[sel], dPdv[sel], radius, seed + sid)
    if boxes.size:
        colour[boxes] = texture_boxes(P[boxes], dPdu[boxes], dPdv[boxes], box, axis, scene)
    # View-independent shading: a function of the surface normal only; the sky is unlit.
    lit = surf_flat != SURF_CEILING
    shade = np.where(lit, 0.62 + 0.38 * np.clip(normal @ LIGHT, 0.0, 1.0), 1.0)
    backdrop = (surf_flat == SURF_OUTER) | (surf_flat == SURF_INNER)
    shade = np.where(backdrop, 1.0, shade)
    image = np.clip(colour * shade[:, None], 0.0, 1.0).reshape(height, width, 3)
    return image.astype(np.float32), t.astype(np.float32)

"""Float64 NumPy references of the warps, written from the formulas (shared by several test modules)."""

from __future__ import annotations

import numpy as np

from hrjax.geometry.camera import MIN_DEPTH


def np_bilinear(image, u, v):
    """Float64 bilinear sampling in pixel coordinates, each outside neighbour counting as zero."""
    Hh, Ww, C = image.shape
    u0, v0 = np.floor(u), np.floor(v)
    out = np.zeros(u.shape + (C,))
    for cv, wv in ((v0, 1 - (v - v0)), (v0 + 1, v - v0)):
        for cu, wu in ((u0, 1 - (u - u0)), (u0 + 1, u - u0)):
            inside = (cu >= 0) & (cu <= Ww - 1) & (cv >= 0) & (cv <= Hh - 1)
            vals = image[np.clip(cv, 0, Hh - 1).astype(int), np.clip(cu, 0, Ww - 1).astype(int)]
            out += np.where(inside, wu * wv, 0.0)[..., None] * vals
    return out


def np_inverse_warp(ref_image, tgt_depth, T, K, ref_depth=None):
    Hh, Ww = tgt_depth.shape
    v, u = np.mgrid[0:Hh, 0:Ww].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    pts = (rays * tgt_depth[..., None]) @ T[:3, :3].T + T[:3, 3]
    z = pts[..., 2]
    xy = pts[..., :2] / np.maximum(z, MIN_DEPTH)[..., None]
    uv = xy @ K[:2, :2].T + K[:2, 2]
    pu, pv = uv[..., 0], uv[..., 1]
    valid = (z > MIN_DEPTH) & (pu >= 0) & (pu <= Ww - 1) & (pv >= 0) & (pv <= Hh - 1)
    image = np_bilinear(ref_image, pu, pv)
    sampled = None if ref_depth is None else np_bilinear(ref_depth[..., None], pu, pv)[..., 0]
    return image, valid.astype(np.float64), z, sampled, (pu, pv)

"""Coordinates within a few ulps of integers (bilinear sampling) and of half-integers (the splat's
rounding), under ``jit`` with XLA's optimisations, against float64 NumPy.

XLA may compute a coordinate again in each fusion that reads it, and two copies can round
differently (FMA contraction). The sampler's weights must still belong to the window it gathers,
and the splat's two scatters must use one pixel per point, so that a disagreement costs float
rounding, never a pixel. The suite compiles with most optimisations off (conftest.py), which
hides such disagreements: these tests compile with them on, with the pure-JAX implementations
(GPU and TPU's). Images are checkerboards, so a one-pixel slip is an error of O(1) where
rounding is O(1e-4).
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from _references import np_bilinear, np_inverse_warp

from hrjax.geometry import MIN_DEPTH, bilinear_sample, forward_warp, inverse_warp, pose_vec_to_mat


@contextlib.contextmanager
def xla_optimizations():
    """Compile (and run) with XLA's optimisations, which conftest.py turns off for the suite."""
    previous = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", previous)


def ulps_from(values, steps):
    """float32 ``values`` moved by ``steps`` (an integer array, either sign) ulps."""
    x = np.asarray(values, np.float32)
    for step in range(1, int(np.abs(steps).max()) + 1):
        x = np.where(steps >= step, np.nextafter(x, np.float32(np.inf)), x)
        x = np.where(steps <= -step, np.nextafter(x, np.float32(-np.inf)), x)
    return x


def near_grid(rng, n, lo, hi):
    """n float32 coordinates within 4 ulps (either side) of the integers and half-integers in
    [lo, hi], a quarter of them uniform instead."""
    grid = rng.integers(2 * lo, 2 * hi + 1, n) / 2.0
    x = ulps_from(grid, rng.integers(-4, 5, n))
    return np.where(rng.uniform(size=n) < 0.25, rng.uniform(lo, hi, n), x).astype(np.float32)


def checkerboard(rng, shape):
    """(H, W) values in [0, 1] whose 4-neighbours differ by at least 0.6."""
    r, c = np.mgrid[0 : shape[0], 0 : shape[1]]
    return 0.1 + 0.8 * ((r + c) % 2) + rng.uniform(-0.1, 0.1, shape)


# ----------------------------------------------------------------------------- sampler


def np_coordinate_grads(image, u, v, ct):
    """Float64 (d/du, d/dv) of sum(bilinear(image, u, v) * ct), zero outside the support."""
    Hh, Ww, _ = image.shape
    padded = np.zeros((Hh + 4, Ww + 4, image.shape[2]))
    padded[2:-2, 2:-2] = image
    inside = (u >= -1) & (u < Ww) & (v >= -1) & (v < Hh)
    u0 = np.clip(np.floor(u), -2, Ww).astype(int)
    v0 = np.clip(np.floor(v), -2, Hh).astype(int)
    a, b = (u - u0)[..., None], (v - v0)[..., None]
    c00, c01 = padded[v0 + 2, u0 + 2], padded[v0 + 2, u0 + 3]
    c10, c11 = padded[v0 + 3, u0 + 2], padded[v0 + 3, u0 + 3]
    g_u = ((1 - b) * (c01 - c00) + b * (c11 - c10)) * ct
    g_v = ((1 - a) * (c10 - c00) + a * (c11 - c01)) * ct
    return np.where(inside, g_u.sum(-1), 0.0), np.where(inside, g_v.sum(-1), 0.0)


def np_image_grad(shape, u, v, ct):
    """Float64 d/d image of sum(bilinear(image, u, v) * ct): the transposed sampler."""
    Hh, Ww, C = shape
    u0, v0 = np.floor(u), np.floor(v)
    grad = np.zeros((Hh * Ww, C))
    for cv, wv in ((v0, 1 - (v - v0)), (v0 + 1, v - v0)):
        for cu, wu in ((u0, 1 - (u - u0)), (u0 + 1, u - u0)):
            inside = (cu >= 0) & (cu <= Ww - 1) & (cv >= 0) & (cv <= Hh - 1)
            flat = (cv * Ww + cu)[inside].astype(int)
            for ch in range(C):
                grad[:, ch] += np.bincount(flat, (wu * wv)[inside] * ct[inside][:, ch], Hh * Ww)
    return grad.reshape(shape)


def test_bilinear_sample_near_integers_matches_float64():
    """2M coordinates within 4 ulps of integers and half-integers from -2 to W + 1 (the borders
    -1, 0, W-1, W included), computed inside the jitted function: the values, and the coordinate
    gradient (within rounding of an integer either one-sided derivative is right)."""
    rng = np.random.default_rng(0)
    Hh, Ww, n = 24, 40, 1 << 21
    image = np.stack([checkerboard(rng, (Hh, Ww)), 1 - checkerboard(rng, (Hh, Ww))], -1)
    u_goal, v_goal = near_grid(rng, n, -2, Ww + 1), near_grid(rng, n, -2, Hh + 1)
    # coordinate = p * s + q * t, two products that XLA is free to contract either way
    s, t = np.float32(1.37), np.float32(0.29)
    p = rng.uniform(0.5, 2.0, (2, n)).astype(np.float32)
    q = ((np.stack([u_goal, v_goal]) - p * np.float64(s)) / t).astype(np.float32)
    uv = p.astype(np.float64) * np.float64(s) + q.astype(np.float64) * np.float64(t)
    assert np.mean(np.abs(uv - np.round(2 * uv) / 2) < 1e-5) > 0.7
    ct = rng.uniform(0.5, 1.0, (n, 2)).astype(np.float32)

    def sample(image, p, q, s, t, ct):
        coords = jnp.stack([p[0] * s + q[0] * t, p[1] * s + q[1] * t], -1)
        out, vjp = jax.vjp(lambda c: bilinear_sample(image, c, implementation="xla"), coords)
        return out, vjp(ct)[0]

    with xla_optimizations():
        out, g_coords = jax.jit(sample)(image.astype(np.float32), p, q, s, t, ct)
    # |u32 - u64| is an ulp or two of |u| < 64 (< 1e-5 px); neighbours differ by at most 1.
    u, v = uv
    np.testing.assert_allclose(out, np_bilinear(image, u, v), rtol=0, atol=2e-5)
    for axis, (du, dv) in enumerate(((1e-3, 0.0), (0.0, 1e-3))):
        below = np_coordinate_grads(image, u - du, v - dv, ct)[axis]
        above = np_coordinate_grads(image, u + du, v + dv, ct)[axis]
        err = np.minimum(np.abs(g_coords[:, axis] - below), np.abs(g_coords[:, axis] - above))
        assert err.max() < 5e-3, (axis, err.max())


# ----------------------------------------------------------------------------- a street scene


H, W, B = 128, 416, 2
K = np.array([[0.58 * W, 0.0, 0.5 * W - 0.5], [0.0, 1.92 * H, 0.5 * H - 0.5], [0.0, 0.0, 1.0]])


def street_depth(rng):
    """KITTI-like depth: the road below the horizon, a wall on either side, capped at 80."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    road = np.where(v > K[1, 2] + 0.5, 1.65 * K[1, 1] / np.maximum(v - K[1, 2], 1e-3), 80.0)
    x = (u - K[0, 2]) / K[0, 0]
    left, right = rng.uniform(4, 8, 2)
    walls = np.where(x < 0, left / np.maximum(-x, 1e-6), right / np.maximum(x, 1e-6))
    depth = np.minimum(np.minimum(road, walls), 80.0)
    depth *= 1 + 0.05 * np.sin(u / 7.0 + rng.uniform(0, 6)) * np.cos(v / 5.0)
    return np.clip(depth, 1.0, 80.0)


def street_poses(rng):
    """(B, 6) pose vectors: 1-3 degrees about a random axis, 0.1-0.5 m in a random direction."""
    axis = rng.normal(size=(B, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    t = rng.normal(size=(B, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    angle = np.deg2rad(rng.uniform(1, 3, (B, 1)))
    return np.concatenate([axis * angle, t * rng.uniform(0.1, 0.5, (B, 1))], 1).astype(np.float32)


def depth_onto_grid(depth, T, K, offset):
    """``depth`` changed, by less than a pixel of parallax, so that the float64 projection of every
    pixel lands exactly on an integer + ``offset``: the column on one colour of a checkerboard, the
    row on the other."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays, t = rays @ T[:3, :3].T, T[:3, 3]
    out = depth.copy()
    for axis, pixels in ((0, (u + v) % 2 == 0), (1, (u + v) % 2 == 1)):
        f, c = K[axis, axis], K[axis, 2]
        x = rays * depth[..., None] + t
        goal = np.floor(f * x[..., axis] / x[..., 2] + c - offset + 0.5) + offset - c
        # f (r_i d + t_i) = goal (r_z d + t_z), solved for d
        d = (goal * t[2] - f * t[axis]) / (f * rays[..., axis] - goal * rays[..., 2])
        ok = pixels & np.isfinite(d) & (np.abs(d - depth) < 0.2 * depth)
        out[ok] = d[ok]
    return out


def street_scene(seed, offset):
    """B examples: float32 inputs and the float64 pose matrices the reference uses."""
    rng = np.random.default_rng(seed)
    image = np.stack([checkerboard(rng, (H, W)) for _ in range(3 * B)], -1)
    image = image.reshape(H, W, B, 3).transpose(2, 0, 1, 3)
    # A textured street: neighbouring depths differ by 10% or more.
    ref_depth = np.stack([street_depth(rng) * (0.8 + 0.4 * checkerboard(rng, (H, W))) for _ in range(B)])
    pose_vec = street_poses(rng)
    # The float32 matrices (the jitted warps build their own, equal to an ulp or so).
    T = np.asarray(pose_vec_to_mat(pose_vec), np.float64)
    K32 = K.astype(np.float32).astype(np.float64)
    depth = np.stack([depth_onto_grid(street_depth(rng), T[b], K32, offset) for b in range(B)])
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return f32(image), f32(depth), pose_vec, f32(ref_depth), T, K32


def window_range(image, u, v, slack=1e-3):
    """Largest difference between the (zero-padded) neighbours of each coordinate, over the
    windows of all coordinates within ``slack`` of it."""
    Hh, Ww, C = image.shape
    padded = np.zeros((Hh + 4, Ww + 4, C))
    padded[2:-2, 2:-2] = image
    corners = []
    for du in (-slack, slack):
        for dv in (-slack, slack):
            u0 = np.clip(np.floor(u + du), -2, Ww).astype(int) + 2
            v0 = np.clip(np.floor(v + dv), -2, Hh).astype(int) + 2
            corners += [padded[v0 + i, u0 + j] for i in (0, 1) for j in (0, 1)]
    corners = np.stack(corners)
    return (corners.max(0) - corners.min(0)).max(-1)


def test_inverse_warp_near_integer_projections_matches_float64():
    """2 x 128 x 416 warps of a street scene (pose built in the program, as in training) whose
    projections lie within rounding of integer columns or rows: the warped image, the sampled
    reference depth and their gradients with respect to the reference image and depth, against
    float64. A value may differ by the coordinate's float32 rounding (< 5e-4 px) times the
    differences in its window."""
    image, depth, pose_vec, ref_depth, T, K64 = street_scene(seed=1, offset=0.0)
    rng = np.random.default_rng(2)
    ct_image = rng.uniform(0.5, 1.0, image.shape).astype(np.float32)
    ct_depth = rng.uniform(0.5, 1.0, depth.shape).astype(np.float32)
    Ks = np.broadcast_to(K.astype(np.float32), (B, 3, 3))

    def warp(image, depth, pose_vec, K, ref_depth):
        T = pose_vec_to_mat(pose_vec)
        return inverse_warp(image, depth, T, K, ref_depth, implementation="xla")

    def loss(image, ref_depth, depth, pose_vec, K, ct_image, ct_depth):
        warped, _, _, sampled = warp(image, depth, pose_vec, K, ref_depth)
        return jnp.sum(warped * ct_image) + jnp.sum(sampled * ct_depth)

    with xla_optimizations():
        warped, valid, _, sampled = jax.jit(jax.vmap(warp))(image, depth, pose_vec, Ks, ref_depth)
        grads = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1))))(
            image, ref_depth, depth, pose_vec, Ks, ct_image, ct_depth
        )
    near = 0
    for b in range(B):
        f64 = [x[b].astype(np.float64) for x in (image, depth, ref_depth)]
        e_img, _, e_z, e_sampled, (u, v) = np_inverse_warp(f64[0], f64[1], T[b], K64, f64[2])
        near += np.mean(np.minimum(np.abs(u - np.round(u)), np.abs(v - np.round(v))) < 1e-4)
        tol = 1e-6 + 5e-4 * window_range(image[b], u, v)
        assert np.all(np.abs(warped[b] - e_img).max(-1) <= tol), np.abs(warped[b] - e_img).max()
        tol = 1e-5 + 5e-4 * window_range(ref_depth[b][..., None], u, v)
        assert np.all(np.abs(sampled[b] - e_sampled) <= tol), np.abs(sampled[b] - e_sampled).max()
        slack = 1e-3  # BORDER_TOLERANCE
        e_valid = (e_z > MIN_DEPTH) & (u >= -slack) & (u <= W - 1 + slack)
        np.testing.assert_array_equal(valid[b], e_valid & (v >= -slack) & (v <= H - 1 + slack))
        # Each pixel collects a few weights of cotangents <= 1; a slip moves a weight of ~1.
        g_image = np_image_grad(image[b].shape, u, v, ct_image[b])
        np.testing.assert_allclose(grads[0][b], g_image, rtol=0, atol=1e-2)
        g_depth = np_image_grad(ref_depth[b][..., None].shape, u, v, ct_depth[b][..., None])[..., 0]
        np.testing.assert_allclose(grads[1][b], g_depth, rtol=0, atol=1e-2)
    assert near / B > 0.75


# ----------------------------------------------------------------------------- splat


def test_forward_warp_near_half_pixels_rounds_each_point_once():
    """Street scenes whose points project within rounding of half-pixel boundaries (the splat
    rounds to the nearest pixel): every point lands on one of the pixels it rounds to, the
    z-buffer keeps the nearest point there, and every pixel's winner is a point that rounds to it,
    with its depth."""
    band = 1e-3  # px: float32 projection against float64
    n = H * W
    index_image = np.broadcast_to(np.arange(n, dtype=np.float32).reshape(H, W, 1), (B, H, W, 1))
    splat = jax.jit(jax.vmap(
        lambda i, d, p, k: forward_warp(i, d, pose_vec_to_mat(p), k, implementation="xla")))
    ambiguous = 0
    for seed in (3, 4):
        _, depth, pose_vec, _, T, K64 = street_scene(seed, offset=0.5)
        with xla_optimizations():
            out, out_depth, hit = (np.asarray(x) for x in splat(
                index_image, depth, pose_vec, np.broadcast_to(K.astype(np.float32), (B, 3, 3))))
        for b in range(B):
            v, u = np.mgrid[0:H, 0:W].astype(np.float64)
            d = depth[b].astype(np.float64)
            x = np.stack([(u - K64[0, 2]) / K64[0, 0] * d, (v - K64[1, 2]) / K64[1, 1] * d, d], -1)
            x = (x @ T[b][:3, :3].T + T[b][:3, 3]).reshape(n, 3)
            z = x[:, 2]
            pu = K64[0, 0] * x[:, 0] / z + K64[0, 2]
            pv = K64[1, 1] * x[:, 1] / z + K64[1, 2]
            ambiguous += np.sum(np.abs(np.abs(pu - np.round(pu)) - 0.5) < band)
            ambiguous += np.sum(np.abs(np.abs(pv - np.round(pv)) - 0.5) < band)
            hit_b, depth_b = hit[b].reshape(n) > 0, out_depth[b].reshape(n)
            # The winner of each pixel rounds to it and gives it its depth.
            pixels = np.flatnonzero(hit_b)
            winner = out[b].reshape(n)[pixels].astype(int)
            assert np.all(np.abs(pu[winner] - pixels % W) <= 0.5 + band)
            assert np.all(np.abs(pv[winner] - pixels // W) <= 0.5 + band)
            np.testing.assert_allclose(depth_b[pixels], z[winner], rtol=1e-5)
            # Every point in front whose candidate pixels are all inside lands on one of them,
            # or loses there to a point at most as far.
            lo_u, hi_u = np.round(pu - band), np.round(pu + band)
            lo_v, hi_v = np.round(pv - band), np.round(pv + band)
            inside = (z > MIN_DEPTH) & (lo_u >= 0) & (hi_u <= W - 1) & (lo_v >= 0) & (hi_v <= H - 1)
            accounted = np.zeros(n, bool)
            for cu in (lo_u, hi_u):
                for cv in (lo_v, hi_v):
                    pixel = np.where(inside, cv * W + cu, 0).astype(int)
                    accounted |= hit_b[pixel] & (depth_b[pixel] <= z * (1 + 1e-5))
            assert np.all(accounted[inside]), np.flatnonzero(inside & ~accounted)[:10]
    assert ambiguous > 0.6 * 2 * B * n

"""Forward warp (z-buffer splat): closed forms, known collisions and a loop reference.

Every test takes the ``implementation`` fixture (conftest.py): it runs with the pure-JAX splat
that GPUs and TPUs run and with the C++ kernel of the CPU."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.geometry import MIN_DEPTH, forward_warp, pose_vec_to_mat


H, W = 11, 16
F = 14.0
K = np.array([[F, 0.0, 8.0], [0.0, F, 5.0], [0.0, 0.0, 1.0]], np.float32)


def translation(tx=0.0, ty=0.0, tz=0.0):
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = [tx, ty, tz]
    return T


def loop_reference(image, depth, T, K, band=1e-4):
    """Float64 per-pixel z-buffer in row-major order: a strictly smaller depth replaces, so ties
    keep the smallest source index. Also counts sources whose rounding is ambiguous (a coordinate
    within ``band`` of a half pixel), which float32 could round the other way."""
    Hh, Ww, C = image.shape
    out = np.zeros_like(image, dtype=np.float64)
    zbuf = np.full((Hh, Ww), np.inf)
    ambiguous = 0
    Kinv = np.linalg.inv(K.astype(np.float64))
    for r in range(Hh):
        for c in range(Ww):
            X = depth[r, c] * (Kinv @ [c, r, 1.0])
            Xn = T[:3, :3].astype(np.float64) @ X + T[:3, 3]
            if Xn[2] <= MIN_DEPTH:
                continue
            u, v = (K[:2, :2].astype(np.float64) @ (Xn[:2] / Xn[2])) + K[:2, 2]
            if min(abs(u - np.floor(u) - 0.5), abs(v - np.floor(v) - 0.5)) < band:
                ambiguous += 1
            cu, cv = int(np.round(u)), int(np.round(v))
            if 0 <= cu < Ww and 0 <= cv < Hh and Xn[2] < zbuf[cv, cu]:
                zbuf[cv, cu] = Xn[2]
                out[cv, cu] = image[r, c]
    hit = np.isfinite(zbuf)
    return out, np.where(hit, zbuf, 0.0), hit.astype(np.float64), ambiguous


@pytest.fixture(params=["jit", "eager"])
def splat(request, implementation):
    """forward_warp with the implementation under test, jitted or not."""
    warp = functools.partial(forward_warp, implementation=implementation)
    return jax.jit(warp) if request.param == "jit" else warp


def test_identity(splat):
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    depth = rng.uniform(1, 9, (H, W)).astype(np.float32)
    out, out_depth, hit = splat(image, depth, np.eye(4, dtype=np.float32), K)
    chex.assert_shape((out, out_depth, hit), ((H, W, 3), (H, W), (H, W)))
    np.testing.assert_array_equal(out, image)
    np.testing.assert_allclose(out_depth, depth, rtol=1e-6)
    np.testing.assert_array_equal(hit, 1.0)

def test_sideways_shift_drops_points_outside(splat):
    """A fronto-parallel plane at z moved by t sideways shifts by f t / z = 3 pixels; the three
    columns pushed past the border are dropped, not clamped onto the last column."""
    z = 4.0
    image = np.random.default_rng(1).uniform(0, 1, (H, W, 3)).astype(np.float32)
    depth = np.full((H, W), z, np.float32)
    out, out_depth, hit = splat(image, depth, translation(tx=3 * z / F), K)
    np.testing.assert_array_equal(out[:, 3:], image[:, :-3])
    np.testing.assert_array_equal(out[:, :3], 0.0)
    np.testing.assert_array_equal(hit[:, :3], 0.0)
    np.testing.assert_array_equal(hit[:, 3:], 1.0)
    np.testing.assert_array_equal(out_depth[:, :3], 0.0)
    np.testing.assert_allclose(out_depth[:, 3:], z)

def test_nearest_point_wins_a_collision(splat):
    """Left columns at z = 2 move 4 px, right columns at z = 4 move 2 px: where both land the
    near point wins, whatever the scatter order."""
    image = np.random.default_rng(2).uniform(0, 1, (H, W, 3)).astype(np.float32)
    depth = np.where(np.arange(W) < 8, 2.0, 4.0)[None].repeat(H, 0).astype(np.float32)
    out, out_depth, hit = splat(image, depth, translation(tx=8.0 / F), K)
    # Target columns 10, 11 receive near columns 6, 7 and far columns 8, 9.
    np.testing.assert_array_equal(out[:, 10:12], image[:, 6:8])
    np.testing.assert_allclose(out_depth[:, 10:12], 2.0)
    # Columns 12.. only see far points (near ones from 8.. do not exist); 4..9 only near ones.
    np.testing.assert_array_equal(out[:, 12:], image[:, 10:14])
    np.testing.assert_array_equal(out[:, 4:10], image[:, 0:6])
    np.testing.assert_array_equal(hit[:, :4], 0.0)

def test_ties_go_to_the_smallest_source_index(splat):
    """Moving back by twice the plane's depth shrinks the image by 3: three sources of equal
    depth per axis round to each target pixel near the centre; the first in row-major order wins."""
    z = 3.0
    n = H * W
    index_image = np.arange(n, dtype=np.float32).reshape(H, W, 1)  # exact in float32
    depth = np.full((H, W), z, np.float32)
    out, out_depth, hit = splat(index_image, depth, translation(tz=2 * z), K)
    cx, cy = int(K[0, 2]), int(K[1, 2])
    for k_v in (-1, 0, 1):
        for k_u in (-2, -1, 0, 1, 2):
            sources = [(cy + 3 * k_v + dv) * W + cx + 3 * k_u + du for dv in (-1, 0, 1) for du in (-1, 0, 1)]
            sources = [s for s in sources if 0 <= s // W < H and 0 <= s % W < W and abs(s % W - cx - 3 * k_u) <= 1]
            assert out[cy + k_v, cx + k_u, 0] == min(sources)
    np.testing.assert_allclose(out_depth[hit > 0], 3 * z)


def test_points_behind_the_camera_are_dropped(implementation):
    warp = functools.partial(forward_warp, implementation=implementation)
    image = np.ones((H, W, 3), np.float32)
    depth = np.full((H, W), 2.0, np.float32)
    out, out_depth, hit = warp(image, depth, translation(tz=-2.0 - MIN_DEPTH / 2), K)
    np.testing.assert_array_equal(hit, 0.0)
    np.testing.assert_array_equal(out, 0.0)
    np.testing.assert_array_equal(out_depth, 0.0)
    # Half the plane behind, half in front: only the front half lands.
    depth = np.where(np.arange(W) < 8, 1.0, 5.0)[None].repeat(H, 0).astype(np.float32)
    out, out_depth, hit = warp(image, depth, translation(tz=-2.0), K)
    assert hit.sum() > 0 and np.all(np.asarray(out_depth)[hit > 0] == 3.0)


@pytest.mark.parametrize("seed", [3, 4])
def test_random_scene_matches_loop_reference(seed, implementation):
    warp = functools.partial(forward_warp, implementation=implementation)
    rng = np.random.default_rng(seed)
    image = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    depth = rng.uniform(1.0, 6.0, (H, W)).astype(np.float32)
    vec = np.concatenate([rng.normal(0, 0.08, 3), rng.normal(0, 0.5, 3)]).astype(np.float32)
    T = np.asarray(pose_vec_to_mat(vec))
    out, out_depth, hit = jax.jit(warp)(image, depth, T, K)
    e_out, e_depth, e_hit, ambiguous = loop_reference(image, depth, T, K)
    assert ambiguous == 0  # no source whose rounding float32 could flip: exact comparison is fair
    assert 0.2 < e_hit.mean() < 1.0  # collisions and holes both happen
    np.testing.assert_array_equal(hit, e_hit)
    np.testing.assert_array_equal(out, e_out.astype(np.float32))
    np.testing.assert_allclose(out_depth, e_depth, rtol=1e-5)


def test_vmap_uses_flat_batch_and_matches_per_example(implementation):
    warp = functools.partial(forward_warp, implementation=implementation)
    rng = np.random.default_rng(5)
    B = 3
    images = rng.uniform(0, 1, (B, H, W, 3)).astype(np.float32)
    depths = rng.uniform(1.0, 6.0, (B, H, W)).astype(np.float32)
    vecs = np.concatenate([rng.normal(0, 0.08, (B, 3)), rng.normal(0, 0.5, (B, 3))], 1).astype(np.float32)
    T = pose_vec_to_mat(vecs)
    Ks = np.stack([K, K * [[1.1], [0.9], [1.0]], K]).astype(np.float32)
    batched = jax.jit(jax.vmap(warp))(images, depths, T, Ks)
    # A shared K (not batched) broadcasts, and nested vmap works.
    shared = jax.jit(jax.vmap(warp, in_axes=(0, 0, 0, None)))(images, depths, T, K)
    nested = jax.jit(jax.vmap(jax.vmap(warp)))(images[None], depths[None], T[None], Ks[None])
    per_example = jax.jit(warp)
    for b in range(B):
        single = per_example(images[b], depths[b], T[b], Ks[b])
        for x, y, z in zip(batched, single, nested):
            np.testing.assert_array_equal(x[b], y)
            np.testing.assert_array_equal(z[0, b], y)
    single0 = per_example(images[0], depths[0], T[0], K)
    for x, y in zip(shared, single0):
        np.testing.assert_array_equal(x[0], y)


def test_gradient_flows_to_the_image_only(implementation):
    warp = functools.partial(forward_warp, implementation=implementation)
    """The output image is a selection of input pixels, so d out / d image routes each target's
    cotangent to its winning source; depth and pose get no gradient (piecewise constant)."""
    rng = np.random.default_rng(6)
    image = rng.uniform(0, 1, (H, W, 2)).astype(np.float32)
    depth = rng.uniform(1.0, 6.0, (H, W)).astype(np.float32)
    T = np.asarray(pose_vec_to_mat(np.array([0.02, -0.05, 0.01, 0.3, -0.1, 0.2], np.float32)))
    ct = rng.normal(size=(H, W, 2)).astype(np.float32)
    g_image, g_depth = jax.jit(
        jax.grad(lambda i, d: jnp.sum(warp(i, d, T, K)[0] * ct), argnums=(0, 1))
    )(image, depth)
    index_image = np.arange(H * W, dtype=np.float32).reshape(H, W, 1)
    source, _, hit = warp(index_image, depth, T, K)
    expected = np.zeros((H * W, 2), np.float32)
    src = np.asarray(source[..., 0]).astype(int)[np.asarray(hit) > 0]
    np.add.at(expected, src, ct[np.asarray(hit) > 0])
    np.testing.assert_allclose(g_image, expected.reshape(H, W, 2), rtol=1e-6)
    np.testing.assert_array_equal(g_depth, 0.0)

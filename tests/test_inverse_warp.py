"""Inverse warp: float64 NumPy reference, closed forms, the custom VJP and gradient checks.

Every test that calls the warp takes the ``implementation`` fixture (conftest.py): it runs once
with the pure-JAX warp that GPUs and TPUs run and once with the C++ kernels of the CPU."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from _references import np_inverse_warp
from hrjax.geometry import MIN_DEPTH, bilinear_sample, inverse_warp, pose_vec_to_mat

H, W = 12, 17
K = np.array([[14.0, 0.0, 8.3], [0.0, 13.0, 5.7], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- references


def jnp_plain_warp(ref_image, tgt_depth, pose_vec, K, ref_depth):
    """Plain autodiff reference in JAX (gather-based, no custom VJP), written independently."""
    T = pose_vec_to_mat(pose_vec)
    Hh, Ww, C = ref_image.shape
    v, u = jnp.meshgrid(jnp.arange(Hh, dtype=tgt_depth.dtype), jnp.arange(Ww, dtype=tgt_depth.dtype), indexing="ij")
    rays = jnp.stack([u, v, jnp.ones_like(u)], -1) @ jnp.linalg.inv(K).T
    pts = (rays * tgt_depth[..., None]) @ T[:3, :3].T + T[:3, 3]
    z = pts[..., 2]
    uv = (pts[..., :2] / jnp.maximum(z, MIN_DEPTH)[..., None]) @ K[:2, :2].T + K[:2, 2]
    both = jnp.concatenate([ref_image, ref_depth[..., None]], -1)
    pu, pv = uv[..., 0], uv[..., 1]
    u0, v0 = jnp.floor(pu), jnp.floor(pv)
    out = 0.0
    for cv, wv in ((v0, 1 - (pv - v0)), (v0 + 1, pv - v0)):
        for cu, wu in ((u0, 1 - (pu - u0)), (u0 + 1, pu - u0)):
            inside = (cu >= 0) & (cu <= Ww - 1) & (cv >= 0) & (cv <= Hh - 1)
            vals = both[jnp.clip(cv, 0, Hh - 1).astype(jnp.int32), jnp.clip(cu, 0, Ww - 1).astype(jnp.int32)]
            out = out + jnp.where(inside, wu * wv, 0.0)[..., None] * vals
    return out[..., :C], z, out[..., C]


def random_scene(seed, pose_scale=1.0):
    rng = np.random.default_rng(seed)
    image = rng.uniform(0, 1, (H, W, 3))
    depth = rng.uniform(2.0, 6.0, (H, W))
    ref_depth = rng.uniform(2.0, 6.0, (H, W))
    pose_vec = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 3)]) * pose_scale
    return image, depth, ref_depth, pose_vec


@pytest.fixture(params=["jit", "eager"])
def transform(request):
    return jax.jit if request.param == "jit" else (lambda f: f)


# ----------------------------------------------------------------------------- values


TOLERANCES = {np.float32: {"warped": 5e-5, "projected": 1e-5, "sampled": 2e-4},
              np.float64: {"warped": 1e-11, "projected": 1e-12, "sampled": 1e-10}}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_float64_numpy(implementation, transform, dtype):
    image, depth, ref_depth, pose_vec = random_scene(0)
    T = np.asarray(pose_vec_to_mat(pose_vec), np.float64)
    tol = TOLERANCES[dtype]
    with jax.enable_x64(dtype == np.float64):
        warp = transform(functools.partial(inverse_warp, implementation=implementation))
        warped, valid, proj, sampled = warp(*(np.asarray(x, dtype) for x in (image, depth, T, K)),
                                            ref_depth=np.asarray(ref_depth, dtype))
        assert warped.dtype == dtype and sampled.dtype == dtype
    e_img, e_valid, e_proj, e_sampled, _ = np_inverse_warp(image, depth, T, K, ref_depth)
    assert 0.3 < e_valid.mean() < 0.95  # the scene exercises both sides of the border
    chex.assert_shape((warped, valid, proj, sampled), ((H, W, 3), (H, W), (H, W), (H, W)))
    np.testing.assert_allclose(warped, e_img, atol=tol["warped"])
    np.testing.assert_array_equal(valid, e_valid)
    np.testing.assert_allclose(proj, e_proj, rtol=tol["projected"])
    np.testing.assert_allclose(sampled, e_sampled, atol=tol["sampled"])


def test_identity_pose_is_identity_warp(implementation, transform):
    image, depth, ref_depth, _ = random_scene(1)
    warp = transform(functools.partial(inverse_warp, implementation=implementation))
    warped, valid, proj, sampled = warp(
        image.astype(np.float32), depth.astype(np.float32), np.eye(4, dtype=np.float32),
        K.astype(np.float32), ref_depth=ref_depth.astype(np.float32),
    )
    np.testing.assert_allclose(warped, image, atol=1e-5)
    np.testing.assert_array_equal(valid, np.ones((H, W)))
    np.testing.assert_allclose(proj, depth, rtol=1e-6)
    np.testing.assert_allclose(sampled, ref_depth, rtol=1e-5)


def test_without_ref_depth(implementation, transform):
    image, depth, ref_depth, pose_vec = random_scene(2)
    T = pose_vec_to_mat(pose_vec.astype(np.float32))
    warp = functools.partial(inverse_warp, implementation=implementation)
    out = transform(warp)(image.astype(np.float32), depth.astype(np.float32), T, K.astype(np.float32))
    assert out[3] is None
    full = warp(image.astype(np.float32), depth.astype(np.float32), T, K.astype(np.float32), ref_depth)
    for a, b in zip(out[:3], full[:3]):
        np.testing.assert_allclose(a, b, atol=1e-6)


# ----------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("shift", [2.0, -3.0, 0.5, -0.25])
def test_sideways_translation_of_a_fronto_parallel_plane(shift, implementation):
    """Depth z everywhere, T = translation (t, 0, 0): the target pixel u samples the reference at
    u + f t / z. Integer shifts copy columns; fractional ones mix two columns; beyond the border the
    image fades through the zero padding and the mask is 0."""
    z, f = 4.0, K[0, 0]
    t = shift * z / f
    rng = np.random.default_rng(3)
    image = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    T = np.eye(4, dtype=np.float32)
    T[0, 3] = t
    warped, valid, proj, _ = inverse_warp(image, np.full((H, W), z, np.float32), T, K.astype(np.float32),
                                          implementation=implementation)
    padded = np.zeros((H, W + 8, 3))
    padded[:, 4 : 4 + W] = image
    lo = int(np.floor(shift))
    frac = shift - lo
    cols = np.arange(W)
    expected = (1 - frac) * padded[:, cols + lo + 4] + frac * padded[:, cols + lo + 5]
    np.testing.assert_allclose(warped, expected, atol=2e-5)
    np.testing.assert_allclose(proj, z, rtol=1e-6)
    src = cols + shift
    np.testing.assert_array_equal(valid, np.broadcast_to((src >= 0) & (src <= W - 1), (H, W)))


def test_border_pixels_are_valid_and_points_behind_are_not(implementation):
    warp = functools.partial(inverse_warp, implementation=implementation)
    image = np.random.default_rng(4).uniform(0, 1, (H, W, 3)).astype(np.float32)
    depth = np.full((H, W), 3.0, np.float32)
    _, valid, _, _ = warp(image, depth, np.eye(4, dtype=np.float32), K.astype(np.float32))
    assert valid[0, 0] == 1 and valid[-1, -1] == 1  # u = W-1 and v = H-1 are inside
    T = np.eye(4, dtype=np.float32)
    T[2, 3] = -3.5  # every point ends up behind the reference camera
    _, valid, proj, _ = warp(image, depth, T, K.astype(np.float32))
    np.testing.assert_array_equal(valid, 0.0)
    np.testing.assert_allclose(proj, -0.5)


def test_vmap_matches_per_example(implementation):
    warp = functools.partial(inverse_warp, implementation=implementation)
    scenes = [random_scene(s) for s in range(3)]
    stack = lambda i: np.stack([s[i] for s in scenes]).astype(np.float32)  # noqa: E731
    images, depths, ref_depths, pose_vecs = (stack(i) for i in range(4))
    T = pose_vec_to_mat(pose_vecs)
    Ks = np.broadcast_to(K, (3, 3, 3)).astype(np.float32)
    batched = jax.jit(jax.vmap(warp))(images, depths, T, Ks, ref_depths)
    for b in range(3):
        single = warp(images[b], depths[b], T[b], Ks[b], ref_depths[b])
        for x, y in zip(batched, single):
            np.testing.assert_allclose(x[b], y, atol=1e-6)


# ----------------------------------------------------------------------------- gradients


def test_custom_vjp_matches_autodiff_of_plain_reference(implementation):
    """Gradients of every output with respect to every input (intrinsics included) equal those of
    plain autodiff of an independent gather-based float64 implementation."""
    with jax.enable_x64(True):
        for seed, scale in ((5, 1.0),):
            image, depth, ref_depth, pose_vec = (jnp.asarray(x) for x in random_scene(seed, scale))
            Kj = jnp.asarray(K)
            rng = np.random.default_rng(seed)
            ct_img, ct_proj, ct_samp = (jnp.asarray(rng.normal(size=s)) for s in ((H, W, 3), (H, W), (H, W)))

            def loss_ours(image, depth, pose_vec, ref_depth, Kj):
                warped, _, proj, sampled = inverse_warp(image, depth, pose_vec_to_mat(pose_vec), Kj, ref_depth,
                                                        implementation=implementation)
                return jnp.sum(warped * ct_img) + jnp.sum(proj * ct_proj) + jnp.sum(sampled * ct_samp)

            def loss_plain(image, depth, pose_vec, ref_depth, Kj):
                warped, proj, sampled = jnp_plain_warp(image, depth, pose_vec, Kj, ref_depth)
                return jnp.sum(warped * ct_img) + jnp.sum(proj * ct_proj) + jnp.sum(sampled * ct_samp)

            args = (image, depth, pose_vec, ref_depth, Kj)
            ours = jax.jit(jax.grad(loss_ours, argnums=(0, 1, 2, 3, 4)))(*args)
            plain = jax.jit(jax.grad(loss_plain, argnums=(0, 1, 2, 3, 4)))(*args)
            np.testing.assert_allclose(jax.jit(loss_ours)(*args), jax.jit(loss_plain)(*args), rtol=1e-12)
            # hrjax reads only fx, s, cx, fy, cy of K (a pinhole matrix); the reference's full
            # inverse also differentiates the entries that are structurally 0 or 1.
            pinhole = np.array([[1, 1, 1], [0, 1, 1], [0, 0, 0]], bool)
            ours = ours[:4] + (ours[4][pinhole],)
            plain = plain[:4] + (plain[4][pinhole],)
            for a, b in zip(ours, plain):
                assert np.all(np.isfinite(a))
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def test_check_grads_float64_away_from_integer_coordinates(implementation):
    """Finite differences of image, depth and pose vector, at pixels whose projections are at
    least 0.1 px from an integer (bilinear sampling is only piecewise smooth)."""
    with jax.enable_x64(True):
        image, depth, ref_depth, pose_vec = (jnp.asarray(x) for x in random_scene(7))
        Kj = jnp.asarray(K)
        _, _, _, _, (pu, pv) = np_inverse_warp(*(np.asarray(x) for x in (image, depth)), np.asarray(pose_vec_to_mat(pose_vec)), K)
        dist = lambda x: np.abs(x - np.round(x))  # noqa: E731
        smooth = jnp.asarray((dist(pu) > 0.1) & (dist(pv) > 0.1), jnp.float64)
        assert 0.3 < float(smooth.mean()) < 0.9

        @jax.jit
        def warp(image, depth, pose_vec, ref_depth):
            warped, valid, proj, sampled = inverse_warp(image, depth, pose_vec_to_mat(pose_vec), Kj, ref_depth,
                                                        implementation=implementation)
            return warped * smooth[..., None], proj, sampled * smooth

        check_grads(warp, (image, depth, pose_vec, ref_depth), order=1, modes=("rev",), eps=1e-5)


def test_float32_gradients_close_to_float64(implementation):
    image, depth, ref_depth, pose_vec = random_scene(8)

    def loss(depth, pose_vec, ref_depth, image):
        warped, valid, proj, sampled = inverse_warp(image, depth, pose_vec_to_mat(pose_vec), jnp.asarray(K, depth.dtype),
                                                    ref_depth, implementation=implementation)
        return jnp.sum(warped * valid[..., None]) + jnp.sum(jnp.abs(proj - sampled) / (proj + sampled))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    g32 = grad(*(jnp.asarray(x, jnp.float32) for x in (depth, pose_vec, ref_depth, image)))
    with jax.enable_x64(True):
        g64 = grad(*(jnp.asarray(x, jnp.float64) for x in (depth, pose_vec, ref_depth, image)))
    for a, b in zip(g32, g64):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3 * float(np.abs(b).max()))


def test_bilinear_sample_zero_padding_and_gradient(implementation):
    sample = functools.partial(bilinear_sample, implementation=implementation)
    image = jnp.arange(12.0).reshape(3, 4, 1) + 1.0
    coords = jnp.array([[0.0, 0.0], [3.0, 2.0], [-0.5, 1.0], [3.5, 1.0], [1.5, -0.5], [-1.0, 1.0], [4.0, 1.0], [1.25, 0.5]])
    got = sample(image, coords)[:, 0]
    flat = np.asarray(image)[..., 0]
    expected = [flat[0, 0], flat[2, 3], 0.5 * flat[1, 0], 0.5 * flat[1, 3], 0.25 * (flat[0, 1] + flat[0, 2]), 0.0, 0.0,
                0.5 * (0.75 * flat[0, 1] + 0.25 * flat[0, 2]) + 0.5 * (0.75 * flat[1, 1] + 0.25 * flat[1, 2])]
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # d/du at an interior point is the difference of the neighbours (the image rises by 1 per column).
    g = jax.grad(lambda c: sample(image, c)[0, 0])(jnp.array([[1.25, 0.5]]))
    np.testing.assert_allclose(g, [[1.0, 4.0]], rtol=1e-6)


def test_bilinear_sample_gradients_match_plain_autodiff_at_integer_coordinates(implementation):
    sample = functools.partial(bilinear_sample, implementation=implementation)
    """At exact integer coordinates (and on the border) the custom VJP gives the same one-sided
    derivatives as autodiff of the plain four-gather sampler."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(9)
        image = jnp.asarray(rng.normal(size=(4, 5, 2)))
        grid = np.stack(np.meshgrid(np.arange(-1.0, 6.0, 0.5), np.arange(-1.0, 5.0, 0.5)), -1)
        coords = jnp.asarray(np.concatenate([grid.reshape(-1, 2), rng.uniform(-1.5, 5.5, (20, 2))]))
        ct = jnp.asarray(rng.normal(size=(coords.shape[0], 2)))

        def plain(image, coords):
            Hh, Ww, _ = image.shape
            u, v = coords[:, 0], coords[:, 1]
            u0, v0 = jnp.floor(u), jnp.floor(v)
            out = 0.0
            for cv, wv in ((v0, 1 - (v - v0)), (v0 + 1, v - v0)):
                for cu, wu in ((u0, 1 - (u - u0)), (u0 + 1, u - u0)):
                    inside = (cu >= 0) & (cu <= Ww - 1) & (cv >= 0) & (cv <= Hh - 1)
                    vals = image[jnp.clip(cv, 0, Hh - 1).astype(jnp.int32), jnp.clip(cu, 0, Ww - 1).astype(jnp.int32)]
                    out = out + jnp.where(inside, wu * wv, 0.0)[:, None] * vals
            return out

        ours = jax.jit(jax.grad(lambda i, c: jnp.sum(sample(i, c) * ct), argnums=(0, 1)))(image, coords)
        want = jax.jit(jax.grad(lambda i, c: jnp.sum(plain(i, c) * ct), argnums=(0, 1)))(image, coords)
        np.testing.assert_allclose(sample(image, coords), jax.jit(plain)(image, coords), atol=1e-14)
        for a, b in zip(ours, want):
            np.testing.assert_allclose(a, b, atol=1e-12)

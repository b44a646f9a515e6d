"""Pinhole camera: back-projection, projection and intrinsics for resized images."""

from __future__ import annotations

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.geometry import (
    MIN_DEPTH,
    backproject,
    pixel_grid,
    project,
    reproject,
    scale_intrinsics,
    transform_points,
)


K_SKEW = np.array([[50.0, 0.7, 20.3], [0.0, 45.0, 11.6], [0.0, 0.0, 1.0]])


def np_backproject(depth, K):
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return rays * depth[..., None]


class CameraVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_backproject_matches_numpy(self):
        depth = np.random.default_rng(0).uniform(1, 10, (6, 9))
        got = self.variant(backproject)(depth.astype(np.float32), K_SKEW.astype(np.float32))
        chex.assert_shape(got, (6, 9, 3))
        np.testing.assert_allclose(got, np_backproject(depth, K_SKEW), rtol=2e-6, atol=2e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_project_matches_numpy(self):
        pts = np.random.default_rng(1).normal(size=(5, 7, 3)) + [0, 0, 6]
        coords, z = self.variant(project)(pts.astype(np.float32), K_SKEW.astype(np.float32))
        hom = pts @ K_SKEW.T
        np.testing.assert_allclose(coords, hom[..., :2] / hom[..., 2:], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(z, pts[..., 2], rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_round_trip_gives_pixel_grid(self):
        depth = np.random.default_rng(2).uniform(0.5, 80, (4, 5)).astype(np.float32)
        coords, z = self.variant(lambda d, k: project(backproject(d, k), k))(depth, K_SKEW.astype(np.float32))
        u, v = pixel_grid(4, 5)
        np.testing.assert_allclose(coords[..., 0], u, atol=1e-4)
        np.testing.assert_allclose(coords[..., 1], v, atol=1e-4)
        np.testing.assert_allclose(z, depth, rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_transform_points(self):
        rng = np.random.default_rng(3)
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.normal(size=3)
        pts = rng.normal(size=(4, 3, 3))
        got = self.variant(transform_points)(T.astype(np.float32), pts.astype(np.float32))
        np.testing.assert_allclose(got, pts @ T[:3, :3].T + T[:3, 3], atol=1e-5)


def test_vmap_over_depth_and_intrinsics():
    rng = np.random.default_rng(4)
    depth = rng.uniform(1, 5, (3, 4, 6)).astype(np.float32)
    Ks = np.stack([K_SKEW, 2 * K_SKEW, 0.5 * K_SKEW]).astype(np.float32)
    Ks[:, 2, 2] = 1.0
    got = jax.jit(jax.vmap(backproject))(depth, Ks)
    for b in range(3):
        np.testing.assert_allclose(got[b], np_backproject(depth[b].astype(np.float64), Ks[b].astype(np.float64)), rtol=1e-5, atol=1e-5)


def test_project_behind_camera_is_finite():
    pts = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, -3.0], [0.0, 0.0, MIN_DEPTH / 10]], np.float32)
    coords, z = project(pts, K_SKEW.astype(np.float32))
    assert np.all(np.isfinite(coords))
    np.testing.assert_array_equal(z, pts[:, 2])
    grad = jax.grad(lambda p: jnp.sum(project(p, K_SKEW.astype(np.float32))[0]))(pts)
    assert np.all(np.isfinite(grad))


# ----------------------------------------------------------------------------- intrinsics scaling


def test_scale_intrinsics_closed_form():
    K = np.array([[700.0, 0.0, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]])
    got = scale_intrinsics(K, 0.5, 0.25)
    expected = np.array([[350.0, 0.0, 600.5 * 0.5 - 0.5], [0.0, 177.5, 180.5 * 0.25 - 0.5], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(got, expected)
    assert isinstance(got, np.ndarray)
    # Scaling by s then by 1/s is the identity; batches of K work; JAX arrays stay JAX arrays.
    np.testing.assert_allclose(scale_intrinsics(scale_intrinsics(K, 0.3, 3.0), 1 / 0.3, 1 / 3.0), K, atol=1e-9)
    batched = scale_intrinsics(jnp.asarray(np.stack([K, 2 * K]), jnp.float32), 0.5, 0.5)
    assert isinstance(batched, jax.Array)
    np.testing.assert_allclose(batched[1], scale_intrinsics(2 * K, 0.5, 0.5), rtol=1e-6)


def render_blob(height, width, u, v, sigma):
    """A Gaussian blob centred at pixel coordinates (u, v), sampled at the pixel centres."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))


def centroid(image):
    yy, xx = np.mgrid[0 : image.shape[0], 0 : image.shape[1]].astype(np.float64)
    total = image.sum()
    return (xx * image).sum() / total, (yy * image).sum() / total


@pytest.mark.parametrize(
    "size, new_size, interpolation, tol",
    [
        ((96, 160), (24, 40), cv2.INTER_AREA, 1e-4),  # box average: exact up to OpenCV float32 sums
        ((96, 160), (48, 20), cv2.INTER_AREA, 1e-4),  # anisotropic (sx = 1/8, sy = 1/2)
        ((40, 60), (100, 150), cv2.INTER_LINEAR, 2e-3),  # upsampling by 2.5
    ],
)
def test_scale_intrinsics_matches_cv2_resize(size, new_size, interpolation, tol):
    """Project a 3D point with K, render a blob there, resize it with OpenCV: the blob's centroid
    lands where the scaled intrinsics project the same point."""
    (H, W), (H2, W2) = size, new_size
    K = np.array([[0.9 * W, 0.0, 0.47 * W], [0.0, 0.8 * H, 0.53 * H], [0.0, 0.0, 1.0]])
    point = np.array([0.13, -0.07, 1.0])
    u, v = (K @ point)[:2]
    image = render_blob(H, W, u, v, sigma=0.06 * min(H, W))
    resized = cv2.resize(image, (W2, H2), interpolation=interpolation)
    K2 = scale_intrinsics(K, W2 / W, H2 / H)
    u2, v2 = (K2 @ point)[:2]
    cu, cv = centroid(resized)
    np.testing.assert_allclose([cu, cv], [u2, v2], atol=tol)
    # Monodepth2's c' = c * s would be off by (s - 1) / 2 pixels.
    naive_u = K[0, 0] * W2 / W * point[0] + K[0, 2] * W2 / W
    assert abs(naive_u - cu) > abs(u2 - cu) + 0.05


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_reproject_matches_numpy(implementation, dtype):
    """u, v, z of every pixel seen from a moved camera, against float64 NumPy."""
    rng = np.random.default_rng(5)
    depth = rng.uniform(1, 10, (6, 9))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.05, -0.1, 0.02]))[0]
    T[:3, 3] = [0.3, -0.2, 0.5]
    with jax.enable_x64(dtype == np.float64):
        u, v, z = jax.jit(lambda d, t, k: reproject(d, t, k, implementation=implementation))(
            *(x.astype(dtype) for x in (depth, T, K_SKEW))
        )
        assert u.dtype == v.dtype == z.dtype == dtype
    points = np_backproject(depth, K_SKEW) @ T[:3, :3].T + T[:3, 3]
    hom = points @ K_SKEW.T
    rtol, atol = (1e-5, 1e-4) if dtype == np.float32 else (1e-12, 1e-11)
    np.testing.assert_allclose(u, hom[..., 0] / hom[..., 2], rtol=rtol, atol=atol)
    np.testing.assert_allclose(v, hom[..., 1] / hom[..., 2], rtol=rtol, atol=atol)
    np.testing.assert_allclose(z, points[..., 2], rtol=rtol)


def test_reproject_names_the_expected_shapes():
    with pytest.raises(ValueError, match=r"depth \(H, W\), T_b_from_a \(4, 4\) and K \(3, 3\)"):
        reproject(np.ones((2, 4, 5)), np.eye(4), np.eye(3))

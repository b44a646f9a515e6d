"""augment_view: forward warp + hole filling, against OpenCV and against the synthetic world."""

from __future__ import annotations

import functools

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.augment import augment_view, augment_view_timed, params_to_pose
from hrjax.data import synthetic
from hrjax.geometry import forward_warp, inverse_warp, invert

H, W = 64, 208


def textured_plane(height: int, width: int, depth: float = 8.0):
    v = np.arange(height)[:, None, None]
    u = np.arange(width)[None, :, None]
    image = 0.5 + 0.3 * np.sin(0.21 * u + 0.13 * v + np.array([0.0, 1.0, 2.0])) * np.cos(0.17 * v)
    depths = np.full((height, width), depth, np.float32)
    K = np.array([[0.58 * width, 0, width / 2 - 0.5], [0, 0.58 * width, height / 2 - 0.5], [0, 0, 1]])
    return image.astype(np.float32), depths, K.astype(np.float32)


def test_matches_numpy_opencv_pipeline():
    """Independent recipe: cv2.dilate for H2, Telea with every hole masked, hits kept as floats."""
    image, depth, K = textured_plane(48, 96)
    rng = np.random.default_rng(0)
    depth = depth * rng.uniform(0.7, 1.3, depth.shape).astype(np.float32)  # ragged: many holes
    T_aug = np.asarray(params_to_pose(jnp.array([0.8, 4.0, -0.9, 0.1, -0.05, 0.5])))
    splat, splat_depth, hit = (np.asarray(x) for x in forward_warp(image, depth, T_aug, K))
    H2 = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8))
    H3 = H2 - hit.astype(np.uint8)
    assert H3.sum() > 100 and (H2 == 0).sum() > 100  # both kinds of holes occur
    quantised = np.round(splat * 255).astype(np.uint8)
    painted = cv2.inpaint(quantised, (hit == 0).astype(np.uint8), 3, cv2.INPAINT_TELEA) / 255.0
    expected = np.where(hit[..., None] > 0, splat, np.where(H3[..., None] > 0, painted, 0.0))

    out, out_depth, out_hit, out_H2, out_H3 = (
        np.asarray(x) for x in jax.jit(augment_view)(image, depth, T_aug, K)[:5]
    )
    np.testing.assert_array_equal(out_hit, hit)
    np.testing.assert_array_equal(out_H2, H2)
    np.testing.assert_array_equal(out_H3, H3)
    np.testing.assert_allclose(out_depth, splat_depth, rtol=1e-6)  # jit vs eager: ulps
    np.testing.assert_array_equal(out[hit > 0], splat[hit > 0])
    np.testing.assert_allclose(out, expected.astype(np.float32), atol=1e-7)


class FillerVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_both_fillers_keep_hits_and_zero_large_holes(self):
        image, depth, K = textured_plane(32, 64)
        depth = depth * np.random.default_rng(1).uniform(0.8, 1.2, depth.shape).astype(np.float32)
        T_aug = params_to_pose(jnp.array([0.0, 4.5, 0.0, 0.1, 0.0, 0.4]))
        for filler in ("telea", "diffuse"):
            fn = self.variant(functools.partial(augment_view, filler=filler, dilation=3, radius=3))
            out, _, hit, H2, H3 = (np.asarray(x) for x in fn(image, depth, T_aug, K)[:5])
            splat = np.asarray(forward_warp(image, depth, T_aug, K)[0])
            np.testing.assert_array_equal(out[hit > 0], splat[hit > 0])
            np.testing.assert_array_equal(out[H2 == 0], 0.0)
            assert np.all(out[H3 > 0].max(-1) > 0.05)  # every H3 pixel got a colour


def test_vmapped_timed_view_reports_host_time():
    image, depth, K = textured_plane(32, 64)
    B = 3
    images = np.repeat(image[None], B, 0)
    depths = np.repeat(depth[None], B, 0) * np.linspace(0.8, 1.2, B)[:, None, None].astype(np.float32)
    Ks = np.repeat(K[None], B, 0)
    T = jnp.stack([params_to_pose(jnp.array([0.0, y, 0.0, 0.05, 0.0, 0.3])) for y in (-3.0, 1.0, 4.0)])
    views, ms = jax.jit(jax.vmap(augment_view_timed))(images, depths, T, Ks)
    assert ms.shape == (B,) and np.all(np.asarray(ms) > 0)
    for b in range(B):
        single = augment_view(images[b], depths[b], T[b], Ks[b])
        for got, want in zip(views, single):
            np.testing.assert_allclose(got[b], want, atol=1e-6)
    _, ms = jax.vmap(functools.partial(augment_view_timed, filler="diffuse"))(images, depths, T, Ks)
    np.testing.assert_array_equal(ms, 0.0)


def test_direction_inverse_warp_of_the_augmented_view_gives_back_the_frame():
    """T_aug = T_new_from_old is the chain's T_ref_from_tgt for (target X^t, reference X^t_aug):
    inverse_warp(X^t_aug, D^t, T_aug) is X^t again. A sideways move of exactly 3 pixels on a
    fronto-parallel plane keeps every splat on pixel centres, so this holds to float rounding."""
    n = 64
    image, depth, K = textured_plane(32, n, depth=8.0)
    shift = 3
    T_aug = np.eye(4, dtype=np.float32)
    T_aug[0, 3] = -shift * 8.0 / K[0, 0]  # camera moves right: content shifts left by 3 pixels
    augmented, _, hit, _, _ = (np.asarray(x) for x in augment_view(image, depth, T_aug, K)[:5])
    np.testing.assert_array_equal(hit[:, : n - shift], 1.0)
    np.testing.assert_array_equal(augmented[:, : n - shift], image[:, shift:])
    back, valid, _, _ = (np.asarray(x) for x in inverse_warp(augmented, depth, T_aug, K))
    landed = (valid > 0) & (np.arange(n)[None, :] >= shift)  # rays that land on hits
    assert landed[1:-1].all(axis=0)[shift:].all()  # all but border rows (float rounding at v = 0)
    np.testing.assert_allclose(back[landed], image[landed], atol=1e-6)
    # The other direction shifts the wrong way and is far off.
    wrong, valid_wrong, _, _ = (np.asarray(x) for x in inverse_warp(augmented, depth, invert(T_aug), K))
    inside = (valid_wrong > 0) & (np.arange(n)[None, :] < n - 2 * shift)
    assert np.abs(wrong[inside] - image[inside]).mean() > 0.05


# --- the synthetic world -----------------------------------------------------------------------


@functools.cache
def _world():
    scene = synthetic.make_scene(0)
    poses = synthetic.make_trajectory(12, 0)
    K = synthetic.kitti_like_intrinsics(H, W).astype(np.float32)
    return scene, poses, K


def _moved_rendering(frame: int, T_aug: np.ndarray):
    """Frame X^t with its exact depth, and the true view from the camera moved by T_aug."""
    scene, poses, K = _world()
    image, depth = synthetic.render(scene, poses[frame], K, H, W)
    # T_aug = T_new_from_old, so T_world_from_new = T_world_from_old @ inv(T_aug).
    T_world_from_new = poses[frame] @ np.linalg.inv(np.asarray(T_aug, np.float64))
    moved, moved_depth = synthetic.render(scene, T_world_from_new, K, H, W)
    return image, depth, K, moved, moved_depth


AUG_PARAMS = [  # (pitch, yaw, roll) deg, (tx, ty, tz): near the clip of each axis
    (0.9, -4.5, 0.0, 0.0, 0.0, 0.5),
    (-0.9, 3.0, 0.9, 0.1, -0.075, 0.4),
    (0.4, 2.0, -0.6, -0.1, 0.05, -0.5),
]


def test_direction_on_the_synthetic_world():
    """The same with a general 6-DoF T_aug on the synthetic street (bilinear, so up to texture)."""
    T_aug = np.asarray(params_to_pose(jnp.asarray(AUG_PARAMS[1], jnp.float32)))
    image, depth, K, _, _ = _moved_rendering(6, T_aug)
    augmented, _, hit, _, _ = (np.asarray(x) for x in jax.jit(augment_view)(image, depth, T_aug, K)[:5])
    errors = {}
    for name, T in (("T_aug", T_aug), ("inv(T_aug)", np.asarray(invert(T_aug)))):
        back, valid, _, _ = (np.asarray(x) for x in inverse_warp(augmented, depth, T, K))
        errors[name] = np.abs(back - image).max(-1)[valid > 0]
    assert np.median(errors["T_aug"]) < 0.02
    assert errors["inv(T_aug)"].mean() > 3 * errors["T_aug"].mean()


@pytest.mark.parametrize("frame,params", [(2, AUG_PARAMS[0]), (6, AUG_PARAMS[1]), (9, AUG_PARAMS[2])])
def test_augmented_view_matches_rendering_from_the_moved_camera(frame, params):
    T_aug = np.asarray(params_to_pose(jnp.asarray(params, jnp.float32)))
    image, depth, K, moved, moved_depth = _moved_rendering(frame, T_aug)
    out, out_depth, hit, _, _ = (np.asarray(x) for x in jax.jit(augment_view)(image, depth, T_aug, K)[:5])
    hits = hit > 0
    assert hits.mean() > 0.8
    error = np.abs(out - moved).max(-1)[hits]
    # Each hit takes the colour of a point that landed within half a pixel of the pixel centre.
    assert np.median(error) < 0.01 and np.mean(error) < 0.03, (np.median(error), error.mean())
    rel_depth = np.abs(out_depth - moved_depth)[hits] / moved_depth[hits]
    assert np.median(rel_depth) < 0.005 and np.quantile(rel_depth, 0.9) < 0.02
    # Wrong conventions are far off: the un-moved frame, or the camera moved by inv(T_aug).
    scene, poses, _ = _world()
    wrong, _ = synthetic.render(scene, poses[frame] @ np.asarray(T_aug, np.float64), K, H, W)
    for other in (image, wrong):
        assert np.mean(np.abs(other - moved).max(-1)[hits]) > 3 * np.mean(error)


def test_fillers_against_the_true_rendering():
    """Error on H3 pixels against the true view from the moved camera: Telea and diffuse both
    far better than leaving zeros (the numbers are printed; run with -s to see them)."""
    errors = {"telea": [], "diffuse": [], "zeros": []}
    for frame, params in [(2, AUG_PARAMS[0]), (6, AUG_PARAMS[1]), (9, AUG_PARAMS[2])]:
        T_aug = np.asarray(params_to_pose(jnp.asarray(params, jnp.float32)))
        image, depth, K, moved, _ = _moved_rendering(frame, T_aug)
        for filler in ("telea", "diffuse"):
            out, _, hit, _, H3 = (
                np.asarray(x) for x in jax.jit(functools.partial(augment_view, filler=filler))(image, depth, T_aug, K)[:5]
            )
            fill = H3 > 0
            assert fill.sum() > 50
            errors[filler].append(np.abs(out - moved)[fill])
        errors["zeros"].append(np.abs(moved)[fill])
    mean = {name: float(np.concatenate(e).mean()) for name, e in errors.items()}
    print(f"\nmean abs error on H3 pixels: {mean}")
    assert mean["telea"] < 0.25 * mean["zeros"]
    assert mean["diffuse"] < 0.25 * mean["zeros"]
    assert abs(mean["telea"] - mean["diffuse"]) < 0.5 * max(mean["telea"], mean["diffuse"])

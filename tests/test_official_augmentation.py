"""The official augmentation recipe (IRMVLab/HRANet: inverse_warp.py's sharp and img_aug2,
loss_functions.py's augmentation_loss and compute_aug_loss_inv, models/pose_pwc.py's
PoseNetPWC2) against hrjax's switches and config official_code.

``np_official_*`` are float64 NumPy transcriptions of the official functions, written from
reading the code; they call the same libraries (scipy's griddata, OpenCV's dilate). The splat
is not part of them: the official C z-buffer (mattpoggi/depthstillation's warping.c, which
HRANet ships compiled as libwarping.so) overwrites its depth buffer and clamps out-of-view
points onto the border, both departures hrjax keeps (docs/design.md). The transcription gets
the landing pixel of every point from hrjax's projection and runs warping.c's loop on the
points hrjax keeps, with the smallest depth winning ("a fixed z-buffer"); everything after
the splat is the official code's.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import ndimage
from scipy.interpolate import griddata

from hrjax import augment
from hrjax.config import (
    OFFICIAL_DEFAULT_SCHEDULE,
    OFFICIAL_README_AUGMENTATION,
    AugmentConfig,
    LossConfig,
    ModelConfig,
    apply_overrides,
    load_config,
)
from hrjax.geometry import MIN_DEPTH, compose, forward_warp, inverse_warp, invert, reproject
from hrjax.refinement import refine_poses

# ------------------------------------------------------------------------------------------
# The official functions, transcribed (float64 NumPy)

HSOBEL_WEIGHTS = np.array([[1, 2, 1], [0, 0, 0], [-1, -2, -1]]) / 4.0


def np_skimage_sobel(image):
    """skimage.filters.sobel of scikit-image <= 0.18 (Python 3.6): ndimage.convolve with the
    reflect border, the border pixels of each directional response set to 0."""

    def directional(weights):
        result = ndimage.convolve(image, weights)
        result[0, :] = result[-1, :] = result[:, 0] = result[:, -1] = 0
        return result

    out = np.sqrt(directional(HSOBEL_WEIGHTS) ** 2 + directional(HSOBEL_WEIGHTS.T) ** 2)
    return out / np.sqrt(2)


def np_official_sharp(depth):
    """sharp(depth) of one (H, W) example (use_filter=False): returns (depth, edges)."""
    disp = 1 / depth
    h, w = disp.shape
    i_range, j_range = np.mgrid[0:h, 0:w].astype(np.float64)
    dispr = disp / disp.max()
    dispr = dispr * 50
    edges = np_skimage_sobel(dispr) > 3
    dispr[edges] = 0
    mask = dispr > 0
    adisp = griddata(np.stack([i_range[mask].ravel(), j_range[mask].ravel()], 1), disp[mask].ravel(),
                     np.stack([i_range.ravel(), j_range.ravel()], 1), method="nearest").reshape(h, w)
    return 1 / adisp, edges


def np_fixed_splat(image, depth, T, K):
    """warping.c's loop over the points hrjax keeps, the smallest depth winning: the (H, W, 3)
    splat and the (H, W, 5)-style channels 3 (valid) and 4 (collision: 1 for the first
    point a pixel receives, 0 once another arrives), each (H, W, 1) uint8."""
    H, W = depth.shape
    u, v, z = (np.asarray(a) for a in reproject(depth, T, K, implementation="xla"))
    col, row = np.round(u), np.round(v)
    keep = (z > MIN_DEPTH) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    splat = np.zeros((H, W, 3))
    valid = np.zeros((H, W, 1), np.uint8)
    collision = np.zeros((H, W, 1), np.uint8)
    dlut = np.full((H, W), 1000.0)
    zbuf = np.full((H, W), np.inf)
    for i in range(H):
        for j in range(W):
            if not keep[i, j]:
                continue
            y, x = int(row[i, j]), int(col[i, j])
            if z[i, j] < zbuf[y, x]:
                zbuf[y, x] = z[i, j]
                splat[y, x] = image[i, j]
            valid[y, x] = 1
            collision[y, x] = 0 if dlut[y, x] != 1000 else 1
            dlut[y, x] = z[i, j]
    return splat, valid, collision


def np_official_masks(valid, collision):
    """img_aug2's masks, verbatim (uint8, the official shapes): H', H2 = mask_dilated, MASK."""
    masks = {"H": valid, "M": collision}
    masks["M"] = 1 - (masks["M"] == masks["H"]).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    masks["M'"] = cv2.dilate(masks["M"], kernel, iterations=1)
    masks["P"] = (np.expand_dims(masks["M'"], -1) == masks["M"]).astype(np.uint8)
    masks["H'"] = masks["H"] * masks["P"]
    kernel2 = np.ones((4, 4), np.uint8)
    mask_dilated = cv2.dilate(masks["H'"], kernel2, 4)
    MASK = np.expand_dims(mask_dilated, 2) - masks["H'"]
    return masks["H'"][..., 0], mask_dilated, MASK[..., 0]


def np_official_padding(noise, mask_dilated, im1, padding):
    """im1[mask_dilated == 0] = gauss (or 0); the uint8 image back to [0, 1] (im1 / 255)."""
    im1 = np.asarray(im1).copy()
    mask_dilated = np.stack((mask_dilated, mask_dilated, mask_dilated), axis=2)
    if padding == "gauss":
        gauss = (noise.clip(-1, 1) + 1) * 255 / 2
        im1[mask_dilated == 0] = gauss[mask_dilated == 0]
    else:
        im1[mask_dilated == 0] = 0
    return im1.astype(np.float32).astype(np.float64) / 255


def np_euler2mat(angles):
    x, y, z = angles
    Rz = np.array([[np.cos(z), -np.sin(z), 0], [np.sin(z), np.cos(z), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(x), -np.sin(x)], [0, np.sin(x), np.cos(x)]])
    return Rx @ Ry @ Rz


def np_mat2euler(M):
    """inverse_warp.py's mat2euler, seq='zyx' (cy > threshold): (x, y, z)."""
    r11, r12, r13, r21, r22, r23, r31, r32, r33 = M[:3, :3].reshape(9)
    cy = np.sqrt(r33 * r33 + r23 * r23)
    return np.array([np.arctan2(-r23, r33), np.arctan2(r13, cy), np.arctan2(-r12, r11)])


def np_euler2quat(rot):
    """loss_functions.py's euler2quat, (B, 3) -> (B, 4)."""
    cy, sy = np.cos(rot[:, 0] * 0.5), np.sin(rot[:, 0] * 0.5)
    cp, sp = np.cos(rot[:, 1] * 0.5), np.sin(rot[:, 1] * 0.5)
    cr, sr = np.cos(rot[:, 2] * 0.5), np.sin(rot[:, 2] * 0.5)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = sy * cp * sr + cy * sp * cr
    z = sy * cp * cr - cy * sp * sr
    return np.stack((w, x, y, z), axis=1)


def np_official_augmentation_loss(mode, aug_pose, poses, w_t, w_r):
    """augmentation_loss(args, aug_pose, poses, w_t, w_r); ``poses`` a list (one augmented
    image) of lists (levels) of (B, 6) vectors (t, Euler angles)."""
    aug_loss = 0.0
    for pose in poses:
        for i in range(len(pose)):
            diff_p = pose[i] - aug_pose
            loss_t = np.mean(np.sqrt(diff_p[:, 0:3] * diff_p[:, 0:3] + 1e-10))
            if mode == "euler":
                loss_r = np.mean(np.sqrt(np.sum(diff_p[:, 3:] * diff_p[:, 3:], axis=-1, keepdims=True) + 1e-10))
            elif mode == "quat":
                quat1 = np_euler2quat(pose[i][:, 3:])
                quat2 = np_euler2quat(aug_pose[:, 3:])
                loss_r = np.mean(np.sqrt(np.sum((quat1 - quat2) * (quat1 - quat2), axis=-1, keepdims=True) + 1e-10))
            aug_loss += loss_t * np.exp(-w_t) + w_t + loss_r * np.exp(-w_r) + w_r
    return aug_loss


def np_official_aug_loss_inv(mode, poses, poses_inv, T_aug, w_t, w_r):
    """compute_aug_loss_inv: the forward chain against T_aug, the inverse one against -T_aug."""
    return (np_official_augmentation_loss(mode, T_aug, poses, w_t, w_r)
            + np_official_augmentation_loss(mode, -T_aug, poses_inv, w_t, w_r))


def np_merge(pose_c, pose_d):
    """PoseNetPWC2.merge / inverse_warp.py's Merge on (B, 6) vectors."""
    mat_c = np.stack([np_euler2mat(a) for a in pose_c[:, 3:]])
    t = (mat_c @ pose_d[:, :3, None])[..., 0] + pose_c[:, :3]
    return np.concatenate([t, pose_c[:, 3:] + pose_d[:, 3:]], 1)


def to_vector(T):
    """(4, 4) -> the official (t, Euler angles) 6-vector."""
    return np.concatenate([T[:3, 3], np_mat2euler(T)])


# ------------------------------------------------------------------------------------------
# Inputs


def blurred_boxes(H, W, seed=0):
    """(H, W) float64 depth: a slanted background, foreground boxes, edges blurred 1-3 px."""
    rng = np.random.default_rng(seed)
    v = np.arange(H)[:, None]
    depth = 20.0 - 8.0 * v / H + 0.02 * np.arange(W)[None, :] + np.zeros((H, W))
    for _ in range(4):
        r, c = rng.integers(4, H - 16), rng.integers(4, W - 24)
        depth[r : r + rng.integers(8, 14), c : c + rng.integers(10, 20)] = rng.uniform(3.0, 6.0)
    disparity = ndimage.uniform_filter(1.0 / depth, size=3, mode="nearest")
    return 1.0 / disparity


def textured(H, W, phase=0.0):
    v = np.arange(H)[:, None, None]
    u = np.arange(W)[None, :, None]
    return 0.5 + 0.3 * np.sin(0.31 * u + 0.17 * v + np.array([0.0, 1.0, 2.0]) + phase) * np.cos(0.23 * v - 0.07 * u)


def intrinsics(H, W):
    return np.array([[0.58 * W, 0, W / 2 - 0.5], [0, 0.58 * W, H / 2 - 0.5], [0, 0, 1.0]])


T_PARAMS = np.array([0.8, 4.0, -0.9, 0.3, -0.1, 1.2])  # degrees, depth units


# ------------------------------------------------------------------------------------------
# 1. sharp


def _nearest_candidates(keep, i, j):
    rows, cols = np.nonzero(keep)
    d2 = (rows - i) ** 2 + (cols - j) ** 2
    nearest = d2 == d2.min()
    return rows[nearest], cols[nearest]


def test_sharpening_matches_official_sharp():
    with jax.enable_x64(True):
        depth = blurred_boxes(48, 96)
        want, want_edges = np_official_sharp(depth)
        edges = np.asarray(jax.jit(augment.disparity_edges)(1.0 / depth))
        got = np.asarray(jax.jit(augment.sharpen_depth)(depth))
    np.testing.assert_array_equal(edges, want_edges)
    assert 200 < edges.sum() < 0.3 * edges.size  # the blurred box edges, not the slant
    keep = ~edges
    np.testing.assert_array_equal(got[keep], want[keep])  # kept pixels: 1 / (1 / depth), exact
    unique = 0
    for i, j in zip(*np.nonzero(edges)):
        rows, cols = _nearest_candidates(keep, i, j)
        choices = 1.0 / (1.0 / depth[rows, cols])
        assert got[i, j] in choices and want[i, j] in choices
        if len(rows) == 1:  # griddata's k-d tree and hrjax agree wherever the nearest is unique
            unique += 1
            assert got[i, j] == want[i, j]
    assert unique > 0.5 * edges.sum()
    assert (got != depth)[edges].mean() > 0.5  # the edges did move


def test_nearest_fill_is_the_euclidean_nearest_within_the_radius():
    rng = np.random.default_rng(3)
    H, W = 24, 40
    keep = rng.uniform(size=(H, W)) < 0.08
    ids = np.arange(H * W, dtype=np.float32).reshape(H, W)
    filled = np.asarray(jax.jit(functools.partial(augment.nearest_fill, radius=W))(ids, keep))
    rows, cols = np.nonzero(keep)
    for i in range(H):
        for j in range(W):
            d2 = (rows - i) ** 2 + (cols - j) ** 2
            source = int(filled[i, j])
            assert (source // W - i) ** 2 + (source % W - j) ** 2 == d2.min()
    # A small radius: exact where the nearest kept pixel is within it, unchanged where no kept
    # pixel lies within `radius` columns.
    small = np.asarray(jax.jit(functools.partial(augment.nearest_fill, radius=1))(ids, keep))
    for i in range(H):
        for j in range(W):
            d2 = (rows - i) ** 2 + (cols - j) ** 2
            near = np.abs(cols - j) <= 1
            if d2.min() <= 1:
                source = int(small[i, j])
                assert (source // W - i) ** 2 + (source % W - j) ** 2 == d2.min()
            if not near.any():
                assert small[i, j] == ids[i, j]


def test_sobel_matches_skimage_transcription_under_jit():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        image = rng.uniform(size=(9, 13))
        np.testing.assert_allclose(np.asarray(jax.jit(augment.sobel_magnitude)(image)),
                                   np_skimage_sobel(image), rtol=1e-12, atol=1e-15)


# ------------------------------------------------------------------------------------------
# 2-4. collision mask, 4x4 dilation, padding


def _scene(H=48, W=96):
    depth = blurred_boxes(H, W, seed=1)
    image = textured(H, W)
    T = np.asarray(augment.params_to_pose(jnp.asarray(T_PARAMS)))
    return image, depth, T, intrinsics(H, W)


@pytest.mark.parametrize("padding", ["gauss", "zero"])
def test_augmented_view_matches_img_aug2(padding):
    with jax.enable_x64(True):
        image, depth, T, K = _scene()
        splat, valid, collision = np_fixed_splat(image, depth, T, K)
        H1, H2, H3 = np_official_masks(valid, collision)
        noise_key = jax.random.key(5)
        noise = np.asarray(jax.random.normal(noise_key, image.shape, jnp.float64))
        view = jax.jit(functools.partial(
            augment.augment_view, filler="diffuse", collision_mask=True, dilation=4,
            padding=padding, noise_key=noise_key))
        out, out_depth, hit, dilated, fill = (np.asarray(x) for x in view(image, depth, T, K)[:5])
        _, _, plain_hit = (np.asarray(x) for x in forward_warp(image, depth, T, K))
    np.testing.assert_array_equal(plain_hit, valid[..., 0])  # the same splat
    collided = (1 - (collision == valid))[..., 0]
    assert collided.sum() > 30 and (plain_hit - H1).sum() > collided.sum()  # the rings drop pixels
    np.testing.assert_array_equal(hit, H1)
    np.testing.assert_array_equal(dilated, H2)
    np.testing.assert_array_equal(fill, H3)
    assert (H2 == 0).sum() > 100 and H3.sum() > 100
    np.testing.assert_array_equal(out[H1 > 0], splat[H1 > 0])  # hit pixels: the splat, exact
    assert np.all(out_depth[H1 == 0] == 0)
    padded = np_official_padding(noise, H2, np.zeros(image.shape, np.uint8), padding)
    # The same uint8 levels (jit turns / 255 into * (1 / 255): an ulp).
    np.testing.assert_array_equal(np.round(out[H2 == 0] * 255), np.round(padded[H2 == 0] * 255))
    np.testing.assert_allclose(out[H2 == 0], padded[H2 == 0], rtol=1e-15, atol=1e-15)
    if padding == "gauss":
        assert 0.3 < out[H2 == 0].mean() < 0.7 and out[H2 == 0].std() > 0.2


def test_sharpened_view_matches_sharp_then_img_aug2():
    """sharp, then the splat and img_aug2's masks: the whole official view path at once. Where
    several kept pixels are equally near an edge pixel, griddata's k-d tree and hrjax may take
    different ones (test_sharpening_matches_official_sharp): the transcription takes hrjax's
    choice there."""
    with jax.enable_x64(True):
        image, depth, T, K = _scene()
        sharp_depth, edges = np_official_sharp(depth)
        hrjax_sharp = np.asarray(augment.sharpen_depth(depth))
        ties = sharp_depth != hrjax_sharp
        assert ties.sum() < 0.2 * edges.sum()
        sharp_depth[ties] = hrjax_sharp[ties]
        splat, valid, collision = np_fixed_splat(image, sharp_depth, T, K)
        H1, H2, H3 = np_official_masks(valid, collision)
        view = jax.jit(functools.partial(augment.augment_view, filler="diffuse", sharpen=True,
                                         collision_mask=True, dilation=4))
        out, _, hit, dilated, fill = (np.asarray(x) for x in view(image, depth, T, K)[:5])
        _, _, unsharpened = (np.asarray(x) for x in forward_warp(image, depth, T, K))
    assert (unsharpened != valid[..., 0]).sum() > 20  # sharpening moves the splat
    np.testing.assert_array_equal(hit, H1)
    np.testing.assert_array_equal(dilated, H2)
    np.testing.assert_array_equal(fill, H3)
    np.testing.assert_array_equal(out[H1 > 0], splat[H1 > 0])
    assert np.all(out[H2 == 0] == 0)


def test_four_by_four_dilation_is_cv2s_anchor():
    mask = np.zeros((9, 11), np.float32)
    mask[4, 5] = 1
    mask[0, 10] = 1
    want = cv2.dilate(mask.astype(np.uint8), np.ones((4, 4), np.uint8), 4)
    got = np.asarray(jax.jit(functools.partial(augment.dilate, size=4))(mask))
    np.testing.assert_array_equal(got, want)
    rows, cols = np.nonzero(got[:, :9])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (3, 6, 4, 7)  # 1 up/left, 2 down/right


def test_collision_free_hits_and_landing_counts_under_jit():
    with jax.enable_x64(True):
        image, depth, T, K = _scene()
        counts = np.asarray(jax.jit(augment_landing_counts)(depth, T, K))
        _, valid, collision = np_fixed_splat(image, depth, T, K)
        np.testing.assert_array_equal(counts >= 1, valid[..., 0] > 0)
        np.testing.assert_array_equal(counts >= 2, (1 - (collision == valid))[..., 0] > 0)
        H1 = np.asarray(jax.jit(augment.collision_free_hits)(valid[..., 0], counts))
    np.testing.assert_array_equal(H1, np_official_masks(valid, collision)[0])


def augment_landing_counts(depth, T, K):
    from hrjax.geometry import landing_counts

    return landing_counts(depth, T, K)


def test_gauss_padding_values():
    noise = np.array([-3.0, -1.0, -0.5, 0.0, 0.3, 1.0, 2.5])
    got = np.asarray(jax.jit(augment.gauss_padding)(noise))
    want = np.floor((noise.clip(-1, 1) + 1) * 255 / 2).astype(np.uint8) / 255
    np.testing.assert_allclose(got, want, rtol=1e-7)
    assert got.min() == 0.0 and got.max() == 1.0


# ------------------------------------------------------------------------------------------
# 5-7. the loss: distances, both chains, the negated label


def _random_poses(rng, B, levels, scale=0.05):
    """``levels`` lists of (B, 4, 4) float64 poses and their official 6-vectors."""
    mats, vecs = [], []
    for _ in range(levels):
        angles = rng.normal(scale=scale, size=(B, 3))
        t = rng.normal(scale=scale, size=(B, 3))
        T = np.stack([np.asarray(augment.params_to_pose(np.concatenate([np.rad2deg(a), b])))
                      for a, b in zip(angles, t)])
        mats.append(T)
        vecs.append(np.stack([to_vector(x) for x in T]))
    return mats, vecs


@pytest.mark.parametrize("mode", ["euler", "quat"])
def test_loss_matches_compute_aug_loss_inv(mode):
    rng = np.random.default_rng(1)
    B, w_t, w_r = 3, 0.3, -2.5
    with jax.enable_x64(True):
        poses, vecs = _random_poses(rng, B, 2)
        poses_inv, vecs_inv = _random_poses(rng, B, 2)
        params = np.concatenate([rng.normal(scale=1.0, size=(B, 3)), rng.normal(scale=0.1, size=(B, 3))], 1)
        T_aug = np.asarray(augment.params_to_pose(jnp.asarray(params)))
        aug_vec = np.concatenate([params[:, 3:], np.deg2rad(params[:, :3])], 1)
        want = np_official_aug_loss_inv(mode, [vecs], [vecs_inv], aug_vec, w_t, w_r)

        @jax.jit
        def hrjax_loss(poses, poses_inv, T_aug):
            options = dict(translation_distance="component_mean", rotation_distance=mode)
            forward, _ = augment.supervised_pose_loss(poses, T_aug, w_t, w_r, **options)
            label = augment.inverse_label(T_aug, "negated")
            inverse, _ = augment.supervised_pose_loss(poses_inv, label, w_t, w_r, **options)
            return forward + inverse

        got = float(hrjax_loss(poses, poses_inv, T_aug))
        np.testing.assert_allclose(got, want, rtol=1e-10)
        got32 = float(hrjax_loss(*jax.tree.map(lambda x: np.float32(x), (poses, poses_inv, T_aug))))
    np.testing.assert_allclose(got32, want, rtol=1e-6)


def test_distance_modes_differ_and_default_is_unchanged():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        (T,), _ = _random_poses(rng, 4, 1, scale=0.3)
        (T_true,), _ = _random_poses(rng, 4, 1, scale=0.3)
        default = augment.pose_distances(T, T_true)
        explicit = augment.pose_distances(T, T_true, "norm", "quaternion")
        for a, b in zip(default, explicit):
            np.testing.assert_array_equal(a, b)
        t_mean, euler = jax.jit(augment.pose_distances, static_argnums=(2, 3))(T, T_true, "component_mean", "euler")
        _, quat = augment.pose_distances(T, T_true, "norm", "quat")
        dt = T[:, :3, 3] - T_true[:, :3, 3]
        np.testing.assert_allclose(t_mean, np.sqrt(dt**2 + 1e-10).mean(-1), rtol=1e-12)
        de = np.stack([np_mat2euler(a) - np_mat2euler(b) for a, b in zip(T, T_true)])
        np.testing.assert_allclose(euler, np.sqrt((de**2).sum(-1) + 1e-10), rtol=1e-12)
        # "quat" is not the quaternion distance: euler2quat reads the angles as (yaw, pitch, roll).
        assert np.abs(np.asarray(quat) - np.asarray(default[1])).max() > 1e-4
        # Gradients: finite at a perfect pose, and correct elsewhere.
        for mode in ("euler", "quat"):
            grad = jax.grad(lambda x: sum(jnp.sum(d) for d in augment.pose_distances(x, T, "component_mean", mode)))(T)
            assert np.isfinite(np.asarray(grad)).all()
            f = lambda x: jnp.sum(augment.pose_distances(x, T_true, "component_mean", mode)[1])
            check_grads(f, (jnp.asarray(T),), order=1, modes=["rev"], atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="rotation distance"):
        augment.pose_distances(T, T_true, "norm", "rodrigues")


def test_matrix_to_euler_and_negated_pose():
    rng = np.random.default_rng(4)
    with jax.enable_x64(True):
        angles = rng.uniform(-0.5, 0.5, size=(6, 3))
        R = np.asarray(augment.euler_to_matrix(angles))
        np.testing.assert_allclose(np.asarray(jax.jit(augment.matrix_to_euler)(R)), angles, atol=1e-12)
        params = np.concatenate([np.rad2deg(angles), rng.normal(size=(6, 3))], 1)
        T = np.asarray(augment.params_to_pose(params))
        negated = np.asarray(jax.jit(augment.negated_pose)(T))
        want = np.asarray(augment.params_to_pose(-params))
        np.testing.assert_allclose(negated, want, atol=1e-12)
        exact = np.asarray(augment.inverse_label(T, "exact"))
        np.testing.assert_allclose(exact, np.asarray(invert(T)), atol=1e-15)
        assert np.abs(negated - exact).max() > 1e-2  # -T is not the inverse


def test_official_merge_is_the_se3_product_up_to_euler_addition():
    """PoseNetPWC2.merge and Merge: translation R_c t_d + t_c, as T_c @ T_d; the rotation adds
    Euler angles, which agrees with the product to second order in the angles."""
    rng = np.random.default_rng(5)
    (T_c,), (v_c,) = _random_poses(rng, 3, 1, scale=0.02)
    (T_d,), (v_d,) = _random_poses(rng, 3, 1, scale=0.02)
    merged = np_merge(v_c, v_d)
    product = T_c @ T_d
    np.testing.assert_allclose(merged[:, :3], product[:, :3, 3], atol=1e-12)
    product_euler = np.stack([np_mat2euler(x) for x in product])
    assert 0 < np.abs(merged[:, 3:] - product_euler).max() < 1e-3


# ------------------------------------------------------------------------------------------
# The chain on (X^t_aug, X^t), with stand-in PoseNets


def _recording_net(seen, index, bias):
    def net(target, reference):
        seen.append((index, np.asarray(target), np.asarray(reference)))
        return jnp.broadcast_to(jnp.asarray(bias, target.dtype), (target.shape[0], 6))

    return net


def test_inverse_chain_warps_through_T_m_times_T_aug():
    with jax.enable_x64(True):
        image, depth, T_aug, K = _scene(32, 64)
        aug = textured(32, 64, phase=0.5)
        seen = []
        nets = [_recording_net(seen, 0, [0.01, -0.02, 0.005, 0.03, 0.0, -0.01]),
                _recording_net(seen, 1, [0.0, 0.01, 0.0, 0.0, 0.02, 0.0])]
        poses = refine_poses(nets, aug[None], image[None], depth[None], K[None], warp_pose=T_aug[None])
        T_1 = np.asarray(poses[0][0])
        want = np.asarray(inverse_warp(image, depth, compose(T_1, T_aug), K)[0])
        np.testing.assert_allclose(seen[1][2][0], want, rtol=1e-12)
        np.testing.assert_array_equal(seen[1][1][0], aug)
        plain = refine_poses(nets, aug[None], image[None], depth[None], K[None])
        np.testing.assert_array_equal(np.asarray(plain[1]), np.asarray(poses[1]))  # bias nets


def test_augmentation_loss_inverse_chain_sums_both_chains():
    from _augment_fixtures import bind, init_pose_net, synthetic_batch

    image, depth, K = synthetic_batch(2, 32, 48)
    nets = bind([init_pose_net(0), init_pose_net(1)])
    config = dataclasses.replace(AugmentConfig(), filler="diffuse", inverse_chain=True,
                                 inverse_label="negated", padding="gauss", translation=False)
    key = jax.random.key(3)
    options = dict(translation_distance="component_mean", rotation_distance="euler")
    loss, terms = jax.jit(lambda *a: augment.augmentation_loss(nets, 0.0, -2.5, *a, key, config, **options))(
        image, depth, K)
    T_aug = augment.augmentation_poses(key, depth, config)
    aug = augment.augmented_views(image, depth, T_aug, K, config, augment.padding_keys(key, 2)).image
    forward, _ = augment.supervised_pose_loss(
        refine_poses(nets, image, aug, depth, K), T_aug, 0.0, -2.5, **options)
    inverse, _ = augment.supervised_pose_loss(
        refine_poses(nets, aug, image, depth, K, warp_pose=T_aug), augment.negated_pose(T_aug), 0.0, -2.5,
        **options)
    np.testing.assert_allclose(float(loss), float(forward + inverse), rtol=1e-5)
    np.testing.assert_allclose(float(terms["aug/inv/total"]), float(inverse), rtol=1e-5)
    assert {"aug/inv/m1/trans", "aug/inv/m2/rot", "aug/m2/rot"} <= set(terms)


# ------------------------------------------------------------------------------------------
# The configs


def test_official_code_sets_every_piece():
    config = load_config("official_code")
    a, loss, model = config.augment, config.loss, config.model
    assert (a.sharpen_depth, a.collision_mask, a.dilation_4x4, a.padding) == (True, True, True, "gauss")
    assert (a.inverse_chain, a.inverse_label, a.translation) == (True, "negated", False)
    assert (loss.augment_translation_distance, loss.augment_rotation_distance) == ("component_mean", "euler")
    assert (model.w_t_init, model.w_q_init, loss.augment_weight) == (0.0, -2.5, 1.0)
    assert augment.view_options(a)["dilation"] == 4
    readme = apply_overrides(config, OFFICIAL_README_AUGMENTATION + OFFICIAL_DEFAULT_SCHEDULE)
    assert (readme.augment.padding, readme.loss.augment_rotation_distance) == ("zero", "quat")
    assert (readme.augment.probability, readme.augment.start_fraction) == (0.5, 0.0)


def test_defaults_keep_hrjax_behaviour():
    a, loss, model = AugmentConfig(), LossConfig(), ModelConfig()
    assert (a.sharpen_depth, a.collision_mask, a.dilation_4x4, a.dilation, a.padding) == (
        False, False, False, 3, "zero")
    assert (a.inverse_chain, a.inverse_label) == (False, "exact")
    assert (loss.augment_translation_distance, loss.augment_rotation_distance) == ("norm", "quaternion")
    assert (model.w_t_init, model.w_q_init) == (0.0, -3.0)
    image, depth, T, K = (np.asarray(x, np.float32) for x in _scene(32, 64))
    before = augment.augment_view(image, depth, T, K, filler="diffuse")
    now = augment.augment_view(image, depth, T, K, **{**augment.view_options(a), "filler": "diffuse"})
    for x, y in zip(before, now):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(Exception, match="augment.padding"):
        apply_overrides(load_config("cpu_tiny"), ["augment.padding=noise"])
    with pytest.raises(Exception, match="loss.augment_rotation_distance"):
        apply_overrides(load_config("cpu_tiny"), ["loss.augment_rotation_distance=axis"])


# ------------------------------------------------------------------------------------------
# The objective with config official_code (stand-in networks)


def test_total_loss_with_the_official_recipe_through_the_gate():
    """official_code's augmentation (diffuse filler so the test stays on the device) through
    total_loss's lax.cond gate: the inverse chain's terms, alpha_4 = 1, finite gradients that
    reach w_t and w_q."""
    from flax import nnx

    from _augment_fixtures import synthetic_batch
    from _stand_ins import StandInModel

    from hrjax import objective

    # One scale: the augmentation's plumbing does not depend on the photometric terms' scales.
    config = load_config("official_code", ["augment.filler=diffuse", "train.num_steps=10",
                                           "loss.min_mask_elements=0", "loss.num_scales=1"])
    image, _, K = synthetic_batch(2, 32, 64)
    batch = {"target": jnp.asarray(image[::-1]), "reference": jnp.asarray(image), "K": jnp.asarray(K)}
    model = StandInModel(nnx.Rngs(0), config.model.w_t_init, config.model.w_q_init)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    @jax.jit
    def loss_and_grads(params, step):
        def loss(params):
            merged = nnx.merge(graphdef, params, rest, copy=True)
            return objective.total_loss(merged, batch, config, jax.random.key(2), step)

        return jax.value_and_grad(loss, has_aux=True)(params)

    (loss, terms), grads = loss_and_grads(params, jnp.asarray(5))  # start_fraction 0.5 of 10
    (_, off_terms), off_grads = loss_and_grads(params, jnp.asarray(4))
    assert float(terms["augment/active"]) == 1.0 and float(off_terms["augment/active"]) == 0.0
    assert {"aug/inv/m1/trans", "aug/inv/m2/rot", "aug/inv/total"} <= set(terms)
    np.testing.assert_allclose(float(terms["aug/total"]),
                               float(terms["aug/inv/total"]) + sum(
                                   float(terms[f"aug/m{m}/{d}"]) * np.exp(-w) + w
                                   for m in (1, 2) for d, w in (("trans", 0.0), ("rot", -2.5))),
                               rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(terms["unsupervised"]) + 1.0 * float(terms["augment"]),
                               rtol=1e-6)
    assert float(grads["w_q"][...]) != 0.0 and float(off_grads["w_q"][...]) == 0.0
    for leaf in jax.tree.leaves(grads):
        assert np.isfinite(np.asarray(leaf)).all()


def test_padding_keys_follow_the_example_keys():
    """With per-example keys (the train step's, from global example indices) each example's
    padding noise depends on its own key only, so N devices draw what one device draws; the
    noise is independent of the poses drawn from the same keys."""
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(4))
    whole = jax.jit(augment.padding_keys, static_argnums=1)(keys, 4)
    for i in range(4):
        part = augment.padding_keys(keys[i : i + 1], 1)
        np.testing.assert_array_equal(jax.random.key_data(part[0]), jax.random.key_data(whole[i]))
        assert not np.array_equal(jax.random.key_data(whole[i]), jax.random.key_data(keys[i]))
    assert augment.padding_keys(jax.random.key(1), 3).shape == (3,)

"""L_aug: the supervised pose loss on (X^t, X^t_aug), its direction, its gradients, its gate."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hrjax.augment import (
    augmentation_gate,
    augmentation_loss,
    augmentation_poses,
    augmented_views,
    pose_distances,
    safe_norm,
    sample_poses,
    supervised_pose_loss,
)
from _augment_fixtures import apply_pose_net, bind, init_pose_net, synthetic_batch
from hrjax.config import AugmentConfig
from hrjax.geometry import inverse_warp, invert, mat_to_pose_vec, pose_vec_to_mat

B, H, W = 2, 24, 40


def batch(dtype=np.float32, seed=0):
    return synthetic_batch(B, H, W, dtype, seed)


CONFIG = AugmentConfig(filler="diffuse")
KEY = jax.random.key(42)


# --- the pose loss ------------------------------------------------------------------------------


def _quat_np(R):
    """Rotation matrix -> unit quaternion (w, x, y, z) with w > 0 (small rotations: trace > -1)."""
    w = np.sqrt(1.0 + np.trace(R)) / 2.0
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def test_supervised_pose_loss_matches_numpy_float64():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        T_aug = np.asarray(pose_vec_to_mat(jnp.asarray(rng.normal(0, 0.05, (B, 6)))))
        poses = [np.asarray(pose_vec_to_mat(jnp.asarray(rng.normal(0, 0.05, (B, 6))))) for _ in range(3)]
        w_t, w_q = 0.3, -2.0
        loss, terms = supervised_pose_loss(poses, T_aug, w_t, w_q)
        expected = 0.0
        for m, T in enumerate(poses, start=1):
            trans = np.mean([np.linalg.norm(T[b, :3, 3] - T_aug[b, :3, 3]) for b in range(B)])
            rot = np.mean([np.linalg.norm(_quat_np(T[b, :3, :3]) - _quat_np(T_aug[b, :3, :3])) for b in range(B)])
            np.testing.assert_allclose(terms[f"aug/m{m}/trans"], trans, rtol=1e-12)
            np.testing.assert_allclose(terms[f"aug/m{m}/rot"], rot, rtol=1e-10)
            expected += trans * np.exp(-w_t) + w_t + rot * np.exp(-w_q) + w_q
        np.testing.assert_allclose(loss, expected, rtol=1e-12)
        assert terms["aug/total"] is loss
        assert float(terms["aug/w_t"]) == w_t and float(terms["aug/w_q"]) == w_q


def test_quaternion_sign_is_fixed():
    # A rotation by nearly 2 pi about an axis: its two quaternion signs differ by ~2, the fixed sign
    # (w >= 0) must map both matrices to the same quaternion.
    with jax.enable_x64(True):
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        T = pose_vec_to_mat(jnp.asarray(np.concatenate([0.2 * axis, [0.1, 0, 0]])))
        T_long_way = pose_vec_to_mat(jnp.asarray(np.concatenate([(0.2 - 2 * np.pi) * axis, [0.1, 0, 0]])))
        np.testing.assert_allclose(T, T_long_way, atol=1e-12)
        translation, rotation = pose_distances(T, T_long_way)
        assert float(translation) < 1e-12 and float(rotation) < 1e-7


def test_safe_norm_is_zero_with_zero_gradient_at_zero():
    assert float(safe_norm(jnp.zeros(3))) == 0.0
    np.testing.assert_array_equal(jax.grad(safe_norm)(jnp.zeros(3)), 0.0)
    np.testing.assert_allclose(jax.grad(safe_norm)(jnp.array([3.0, 4.0])), [0.6, 0.8])


# --- the oracle: direction convention --------------------------------------------------------


def oracle_pose_nets(image, depth, K, key, config, num_levels=2):
    """Nets that, from their two input images only, pick among candidate poses the one whose
    inverse warp of the reference best reproduces the target: T_aug, its inverse, identity. The
    first net returns its pick, the others (on the refined virtual views) the identity residual."""
    T_true = augmentation_poses(key, depth, config)  # candidates only
    candidates = [T_true, invert(T_true), jnp.broadcast_to(jnp.eye(4, dtype=image.dtype), T_true.shape)]
    warp = jax.vmap(lambda ref, d, T, k: inverse_warp(ref, d, T, k)[:2])

    def first(target, reference):
        errors = []
        for T in candidates:
            synthesised, valid = warp(reference, depth, T, K)
            diff = jnp.abs(synthesised - target).mean(-1) * valid
            errors.append(diff.sum((1, 2)) / valid.sum((1, 2)))
        best = jnp.argmin(jnp.stack(errors), axis=0)
        picked = jnp.stack(candidates)[best, jnp.arange(target.shape[0])]
        return mat_to_pose_vec(picked)

    def residual(target, reference):
        return jnp.zeros((target.shape[0], 6), target.dtype)

    return [first] + [residual] * (num_levels - 1)


@pytest.mark.parametrize("filler", ["telea", "diffuse"])
def test_oracle_network_makes_the_distances_zero(filler):
    config = dataclasses.replace(CONFIG, filler=filler)
    with jax.enable_x64(True):
        image, depth, K = batch(np.float64)
        nets = oracle_pose_nets(image, depth, K, KEY, config)
        loss, terms = jax.jit(lambda: augmentation_loss(nets, 0.5, -1.0, image, depth, K, KEY, config))()
        for m in (1, 2):
            assert float(terms[f"aug/m{m}/trans"]) < 1e-12
            assert float(terms[f"aug/m{m}/rot"]) < 1e-12
        np.testing.assert_allclose(loss, 2 * (0.5 - 1.0), atol=1e-12)
        # Had the label been inv(T_aug) (or the chain fed the other way), the oracle's pick would
        # be far from it: its distances are those between T_aug and inv(T_aug).
        T_aug = augmentation_poses(KEY, depth, config)
        trans, _ = pose_distances(T_aug, invert(T_aug))
        assert float(jnp.mean(trans)) > 0.05


# --- what the networks see ------------------------------------------------------------------


def test_networks_see_only_the_two_images_and_the_refined_virtual_view():
    image, depth, K = batch()
    params = [init_pose_net(s) for s in range(2)]
    seen = []

    def recording(p, target, reference):
        seen.append((target, reference))
        return apply_pose_net(p, target, reference)

    @jax.jit
    def run():
        nets = [functools.partial(recording, p) for p in params]
        augmentation_loss(nets, 0.0, -3.0, image, depth, K, KEY, CONFIG)
        return list(seen)  # the traced inputs come out as outputs of the same trace

    seen = [tuple(np.asarray(x) for x in pair) for pair in run()]
    assert len(seen) == 2
    T_aug = augmentation_poses(KEY, depth, CONFIG)
    augmented = augmented_views(image, depth, T_aug, K, CONFIG).image
    np.testing.assert_array_equal(seen[0][0], image)
    np.testing.assert_allclose(seen[0][1], augmented, atol=1e-6)
    np.testing.assert_array_equal(seen[1][0], image)
    # The second net sees X^t_aug warped by the first net's estimate with X^t's depth, not T_aug.
    T_1 = pose_vec_to_mat(apply_pose_net(params[0], image, augmented))
    warp = jax.vmap(lambda r, d, T, k: inverse_warp(r, d, T, k)[0])
    np.testing.assert_allclose(seen[1][1], warp(augmented, depth, T_1, K), atol=1e-5)
    assert np.abs(seen[1][1] - np.asarray(warp(augmented, depth, T_aug, K))).max() > 1e-2


# --- gradients --------------------------------------------------------------------------------


def _loss_fn(config, image, K, key):
    def loss(params_list, w_t, w_q, depth):
        return augmentation_loss(bind(params_list), w_t, w_q, image, depth, K, key, config)[0]

    return loss


@pytest.mark.parametrize("filler", ["telea", "diffuse"])
def test_gradients_reach_pose_nets_and_weights_only(filler):
    config = dataclasses.replace(CONFIG, filler=filler)
    image, depth, K = batch()
    params = [init_pose_net(s) for s in range(2)]
    w_t, w_q = jnp.float32(0.5), jnp.float32(-1.0)  # away from the optimum: no cancellation
    loss = _loss_fn(config, image, K, KEY)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(params, w_t, w_q, jnp.asarray(depth))
    g_params, g_wt, g_wq, g_depth = grads
    for g in g_params:
        for leaf in jax.tree.leaves(g):
            assert np.all(np.isfinite(leaf)) and np.abs(leaf).max() > 0
    np.testing.assert_array_equal(g_depth, 0.0)  # the depth is stop_gradient'ed
    # dL/dw_t = sum_m (1 - d_m e^-w_t), in closed form from the terms.
    _, terms = jax.jit(lambda: augmentation_loss(bind(params), w_t, w_q, image, depth, K, KEY, config))()
    trans = sum(float(terms[f"aug/m{m}/trans"]) for m in (1, 2))
    rot = sum(float(terms[f"aug/m{m}/rot"]) for m in (1, 2))
    np.testing.assert_allclose(g_wt, 2 - trans * np.exp(-w_t), rtol=1e-4)
    np.testing.assert_allclose(g_wq, 2 - rot * np.exp(-w_q), rtol=1e-4)


@pytest.mark.integration
def test_gradient_check_float64():
    config = dataclasses.replace(CONFIG, filler="telea")
    with jax.enable_x64(True):
        image, depth, K = batch(np.float64)
        params = [init_pose_net(s, np.float64) for s in range(2)]
        loss = _loss_fn(config, image, K, KEY)
        # Bilinear sampling in the virtual views is piecewise linear: small steps stay on one piece.
        check_grads(
            jax.jit(lambda p, wt, wq: loss(p, wt, wq, depth)),
            (params, jnp.float64(0.2), jnp.float64(-1.5)),
            order=1,
            modes=("rev",),
            eps=1e-6,
            atol=1e-6,
            rtol=1e-5,
        )


def test_terms_and_jit():
    image, depth, K = batch()
    params = [init_pose_net(s) for s in range(2)]
    telea = dataclasses.replace(CONFIG, filler="telea")

    @functools.partial(jax.jit, static_argnums=0)
    def run(config, params, key):
        return augmentation_loss(bind(params), 0.0, -3.0, image, depth, K, key, config)

    loss, terms = run(telea, params, KEY)
    expected_keys = {f"aug/m{m}/{k}" for m in (1, 2) for k in ("trans", "rot")}
    expected_keys |= {"aug/total", "aug/w_t", "aug/w_q", "aug/hit_fraction", "aug/fill_fraction", "aug/telea_ms"}
    assert set(terms) == expected_keys
    assert float(terms["aug/telea_ms"]) > 0
    assert 0.5 < float(terms["aug/hit_fraction"]) < 1.0 and 0 < float(terms["aug/fill_fraction"]) < 0.5
    _, diffuse_terms = run(CONFIG, params, KEY)
    assert "aug/telea_ms" not in diffuse_terms
    other, _ = run(telea, params, jax.random.key(1))
    assert abs(float(other) - float(loss)) > 1e-6  # the key draws the poses


# --- the gate ---------------------------------------------------------------------------------


def test_gate_follows_enabled_start_step_and_probability():
    key = jax.random.key(0)
    on = AugmentConfig(start_step=100)
    assert not bool(augmentation_gate(key, 99, on))
    assert bool(augmentation_gate(key, 100, on))
    assert not bool(augmentation_gate(key, 10**6, dataclasses.replace(on, enabled=False)))
    assert not bool(augmentation_gate(key, 10**6, dataclasses.replace(on, probability=0.0)))
    half = dataclasses.replace(on, probability=0.3)
    keys = jax.random.split(key, 4000)
    rate = float(jnp.mean(jax.jit(jax.vmap(lambda k: augmentation_gate(k, 200, half)))(keys)))
    assert abs(rate - 0.3) < 0.03


# --- with the real networks ---------------------------------------------------------------------


@pytest.mark.integration
def test_hr_model_gradients_reach_pose_nets_and_weights_not_the_depth_net():
    from flax import nnx

    from hrjax.models import HRModel

    model = HRModel(num_pose_nets=2, width=1 / 16, rngs=nnx.Rngs(0))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.uniform(0.1, 0.9, (2, 32, 64, 3)).astype(np.float32))
    K = jnp.asarray(np.repeat(np.array([[37.0, 0, 31.5], [0, 37.0, 15.5], [0, 0, 1]], np.float32)[None], 2, 0))
    config = AugmentConfig()  # Telea, 6-DoF

    def loss(params):
        merged = nnx.merge(graphdef, params, rest, copy=True)
        depth = 1.0 / merged.depth_net(image)[0]  # the DepthNet's prediction enters as the depth
        return augmentation_loss(
            merged.pose_nets, merged.w_t[...], merged.w_q[...], image, depth, K, KEY, config
        )

    (value, terms), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    assert np.isfinite(value) and float(terms["aug/telea_ms"]) > 0
    depth_leaves = jax.tree.leaves(grads["depth_net"])
    assert depth_leaves and all(np.all(np.asarray(g) == 0.0) for g in depth_leaves)
    for pose_net in grads["pose_nets"].values():
        leaves = jax.tree.leaves(pose_net)
        assert all(np.all(np.isfinite(g)) for g in leaves)
        assert sum(float(np.abs(g).sum()) for g in leaves) > 0
    assert float(grads["w_t"][...]) != 0.0 and float(grads["w_q"][...]) != 0.0


# --- translation units ------------------------------------------------------------------------


@pytest.mark.parametrize("filler", ["telea", "diffuse"])
def test_relative_translation_makes_the_view_independent_of_the_depth_scale(filler):
    """Relative units scale T_aug's translation with the median depth, so a depth map c times
    larger (the same scene in other monocular units) gives the same augmented view and hit mask;
    absolute units give a translation that ignores the depth and a view that changes with it."""
    image, depth, K = batch()
    c = 7.5
    relative = dataclasses.replace(CONFIG, filler=filler)
    absolute = dataclasses.replace(relative, translation_units="absolute")

    @jax.jit
    def views(depth, config_index):
        config = (relative, absolute)[config_index]
        T = augmentation_poses(KEY, depth, config)
        view, _, hit, _, _, _ = augmented_views(image, depth, T, K, config)
        return T, view, hit

    views = jax.jit(views.__wrapped__, static_argnums=1)
    T_1, view_1, hit_1 = views(jnp.asarray(depth), 0)
    T_c, view_c, hit_c = views(jnp.asarray(c * depth), 0)
    np.testing.assert_allclose(T_c[:, :3, :3], T_1[:, :3, :3], atol=1e-7)
    np.testing.assert_allclose(T_c[:, :3, 3], c * T_1[:, :3, 3], rtol=1e-5)
    median = np.median(depth.reshape(B, -1), axis=-1)
    T_unit = sample_poses(KEY, B, relative)
    np.testing.assert_allclose(T_1[:, :3, 3], median[:, None] * T_unit[:, :3, 3], rtol=1e-5)
    np.testing.assert_array_equal(hit_c, hit_1)
    np.testing.assert_allclose(view_c, view_1, atol=1e-5)

    A_1, view_a1, _ = views(jnp.asarray(depth), 1)
    A_c, view_ac, _ = views(jnp.asarray(c * depth), 1)
    np.testing.assert_allclose(A_c, A_1, atol=1e-7)
    np.testing.assert_allclose(A_1, sample_poses(KEY, B, absolute), atol=1e-7)
    assert np.abs(np.asarray(view_ac) - np.asarray(view_a1)).max() > 0.05


@pytest.mark.integration  # renders 12 synthetic frames
def test_default_ranges_keep_most_of_a_synthetic_view_and_the_official_ones_do_not():
    """On synthetic street frames with exact depth, the default (relative) ranges keep at least
    85 % of an augmented view's pixels hit on average; the official absolute ranges at the
    depth scale of an untrained DepthNet (about 0.2 everywhere) empty a third of it."""
    from hrjax.data import synthetic as S

    height, width = 48, 160
    K = S.kitti_like_intrinsics(height, width).astype(np.float32)
    poses = S.make_trajectory(12, 3)
    scene = S.make_scene(3)
    frames = [S.render(scene, pose, K, height, width) for pose in poses]
    image = np.stack([f[0] for f in frames]).astype(np.float32)
    depth = np.stack([f[1] for f in frames]).astype(np.float32)
    Ks = np.repeat(K[None], len(frames), 0)
    official = dataclasses.replace(
        CONFIG, translation_units="absolute", translation_sigma=(0.05, 0.025, 0.25),
        translation_clip=(0.1, 0.075, 0.5))

    def mean_hit(config, depth):
        fractions = []
        for seed in range(8):
            T = augmentation_poses(jax.random.key(seed), depth, config)
            hit = augmented_views(image, depth, T, Ks, config).hit
            fractions.append(float(jnp.mean(hit)))
        return float(np.mean(fractions))

    default_hit = mean_hit(CONFIG, jnp.asarray(depth))
    official_hit = mean_hit(official, jnp.full_like(jnp.asarray(depth), 0.2))
    assert default_hit >= 0.85, default_hit
    assert official_hit < 0.75, official_hit

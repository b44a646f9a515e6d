"""hrjax.losses against float64 NumPy loops and closed forms."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax import losses
from hrjax.errors import HrjaxError




C1, C2 = 0.01**2, 0.03**2


# ------------------------------------------------------------------------------------------
# Independent references (loops, float64)


def reflect_index(i: int, n: int) -> int:
    """ReflectionPad2d: -1 -> 1, n -> n - 2."""
    if i < 0:
        return -i
    if i > n - 1:
        return 2 * (n - 1) - i
    return i


def np_box_mean(x: np.ndarray) -> np.ndarray:
    """(H, W, C) 3x3 mean with reflected borders, by loops."""
    H, W, _ = x.shape
    out = np.zeros_like(x, dtype=np.float64)
    for v in range(H):
        for u in range(W):
            acc = 0.0
            for dv in (-1, 0, 1):
                for du in (-1, 0, 1):
                    acc = acc + x[reflect_index(v + dv, H), reflect_index(u + du, W)]
            out[v, u] = acc / 9.0
    return out


def np_ssim(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W, C) SSIM map from window statistics computed pixel by pixel (float64)."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    H, W, C = a.shape
    out = np.zeros_like(a)
    for v in range(H):
        for u in range(W):
            rows = [reflect_index(v + d, H) for d in (-1, 0, 1)]
            cols = [reflect_index(u + d, W) for d in (-1, 0, 1)]
            wa = a[np.ix_(rows, cols)].reshape(9, C)
            wb = b[np.ix_(rows, cols)].reshape(9, C)
            mu_a, mu_b = wa.mean(0), wb.mean(0)
            var_a = ((wa - mu_a) ** 2).mean(0)
            var_b = ((wb - mu_b) ** 2).mean(0)
            cov = ((wa - mu_a) * (wb - mu_b)).mean(0)
            out[v, u] = ((2 * mu_a * mu_b + C1) * (2 * cov + C2)) / (
                (mu_a**2 + mu_b**2 + C1) * (var_a + var_b + C2)
            )
    return out


def np_photometric(a: np.ndarray, b: np.ndarray, l1_weight: float = 0.15) -> np.ndarray:
    dissim = np.clip((1.0 - np_ssim(a, b)) / 2.0, 0.0, 1.0)
    return l1_weight * np.abs(a - b).mean(-1) + (1.0 - l1_weight) * dissim.mean(-1)


def random_images(seed: int, shape, dtype=np.float32):
    rng = np.random.default_rng(seed)
    return rng.uniform(size=shape).astype(dtype), rng.uniform(size=shape).astype(dtype)


# ------------------------------------------------------------------------------------------
# SSIM and the photometric error


def test_box_mean_matches_loops():
    x, _ = random_images(0, (5, 7, 2), np.float64)
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(losses.box_mean_3x3)(x))
    np.testing.assert_allclose(got, np_box_mean(x), rtol=0, atol=1e-12)


def test_ssim_matches_float64_reference():
    a, b = random_images(1, (6, 9, 3), np.float64)
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(losses.ssim)(a, b))
        assert got.dtype == np.float64
    np.testing.assert_allclose(got, np_ssim(a, b), rtol=0, atol=1e-12)


def test_ssim_float32_batched_and_symmetric():
    a, b = random_images(2, (2, 6, 8, 3))
    got = np.asarray(jax.jit(losses.ssim)(a, b))
    assert got.shape == (2, 6, 8, 3) and got.dtype == np.float32
    for i in range(2):
        np.testing.assert_allclose(got[i], np_ssim(a[i], b[i]), atol=2e-5)
    np.testing.assert_allclose(np.asarray(losses.ssim(b, a)), got, atol=1e-6)


def test_ssim_dissimilarity_is_clipped_half_complement():
    a, b = random_images(3, (6, 7, 3), np.float64)
    b = 1.0 - a  # anti-correlated windows: SSIM < 0
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(losses.ssim_dissimilarity)(a, b))
    np.testing.assert_allclose(got, np.clip((1 - np_ssim(a, b)) / 2, 0, 1), atol=1e-12)
    assert got.max() > 0.5 and got.min() >= 0.0 and got.max() <= 1.0


def test_photometric_error_matches_reference_and_identical_images_give_zero(implementation):
    a, b = random_images(4, (2, 6, 7, 3))
    fn = jax.jit(functools.partial(losses.photometric_error, implementation=implementation))
    got = np.asarray(fn(a, b))
    assert got.shape == (2, 6, 7)
    for i in range(2):
        np.testing.assert_allclose(got[i], np_photometric(a[i], b[i]), atol=2e-5)
    same = np.asarray(fn(a, a))
    assert np.abs(same).max() < 1e-6


def test_photometric_error_constant_offset_closed_form(implementation):
    # Constant images: no variance, so SSIM is the luminance term only.
    c, delta = 0.3, 0.2
    a = np.full((5, 6, 3), c, np.float64)
    b = a + delta
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(functools.partial(losses.photometric_error, implementation=implementation))(a, b))
    luminance = (2 * c * (c + delta) + C1) / (c**2 + (c + delta) ** 2 + C1)
    expected = 0.15 * delta + 0.85 * (1 - luminance) / 2
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_photometric_error_textured_offset_closed_form(implementation):
    # b = a + delta: var and cov unchanged, so SSIM = luminance term of the local means.
    a, _ = random_images(5, (6, 8, 3), np.float64)
    delta = 0.1
    with jax.enable_x64(True):
        error = functools.partial(losses.photometric_error, implementation=implementation)
        got = np.asarray(jax.jit(error, static_argnums=2)(a, a + delta, 0.4))
    mu = np_box_mean(a)
    luminance = (2 * mu * (mu + delta) + C1) / (mu**2 + (mu + delta) ** 2 + C1)
    expected = 0.4 * delta + 0.6 * ((1 - luminance) / 2).mean(-1)
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_photometric_error_l1_only(implementation):
    a, b = random_images(6, (4, 5, 3))
    got = np.asarray(losses.photometric_error(a, b, l1_weight=1.0, implementation=implementation))
    np.testing.assert_allclose(got, np.abs(a - b).mean(-1), atol=1e-7)


# ------------------------------------------------------------------------------------------
# Depth inconsistency, smoothness, masked means


def test_depth_inconsistency_values_and_guards():
    projected = jnp.array([2.0, 3.0, 0.0, -1.0, 5.0])
    sampled = jnp.array([1.0, 3.0, 0.0, 0.5, 0.0])
    got = np.asarray(jax.jit(losses.depth_inconsistency)(projected, sampled))
    # 1/3; equal -> 0; 0+0 -> 1 (guard); negative sum -> 1 (guard); 5 vs 0 -> 1.
    np.testing.assert_allclose(got, [1 / 3, 0.0, 1.0, 1.0, 1.0], atol=1e-7)
    grads = jax.grad(lambda p, s: jnp.sum(losses.depth_inconsistency(p, s)), argnums=(0, 1))(
        projected, sampled
    )
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)
    # d/dp |p - s| / (p + s) at p=2, s=1: (p+s - (p-s)) / (p+s)^2 = 2 s / 9.
    np.testing.assert_allclose(float(grads[0][0]), 2 / 9, rtol=1e-6)


@pytest.mark.parametrize("normalization", ["max", "min"])
def test_smoothness_zero_for_constant_depth(normalization):
    image, _ = random_images(7, (8, 9, 3))
    depth = np.full((8, 9), 4.0, np.float32)
    got = float(jax.jit(losses.smoothness_loss, static_argnums=2)(depth, image, normalization))
    assert got == 0.0


@pytest.mark.parametrize(
    "normalization, norm", [("max", lambda a, b, W: a + b * (W - 1)), ("min", lambda a, b, W: a)]
)
def test_smoothness_linear_ramp_closed_form(normalization, norm):
    H, W, a, b, c = 6, 10, 2.0, 0.5, 0.3
    u = np.arange(W, dtype=np.float64)
    depth = np.broadcast_to(a + b * u, (H, W))
    # Image ramp along x with slope c in every channel: the x weights are exp(-c).
    image_x = np.broadcast_to((c * u)[None, :, None], (H, W, 3))
    # Image ramp along y only: the x weights stay 1 (the y gradient of the depth is 0).
    image_y = np.broadcast_to((c * np.arange(H))[:, None, None], (H, W, 3))
    with jax.enable_x64(True):
        fn = jax.jit(losses.smoothness_loss, static_argnums=2)
        got_x = float(fn(depth, image_x, normalization))
        got_y = float(fn(depth, image_y, normalization))
    slope = b / norm(a, b, W)
    np.testing.assert_allclose(got_x, slope * np.exp(-c), rtol=1e-12)
    np.testing.assert_allclose(got_y, slope, rtol=1e-12)


def test_smoothness_batched_and_bad_normalization():
    depth = np.stack([np.full((4, 5), 3.0), np.tile(np.arange(1.0, 6.0), (4, 1))]).astype(
        np.float32
    )
    image = np.zeros((2, 4, 5, 3), np.float32)
    got = np.asarray(losses.smoothness_loss(depth, image, "min"))
    np.testing.assert_allclose(got, [0.0, 1.0], atol=1e-6)  # slope 1 over min 1
    with pytest.raises(HrjaxError, match="smoothness_normalization"):
        losses.smoothness_loss(depth, image, "mean")


def test_masked_mean_and_empty_mask():
    values = jnp.arange(6.0).reshape(2, 3)
    mask = jnp.array([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert float(losses.masked_mean(values, mask)) == pytest.approx((0 + 2 + 5) / 3)
    assert float(losses.masked_mean(values, jnp.zeros_like(mask))) == 0.0


# ------------------------------------------------------------------------------------------
# pair_losses: a fronto-parallel plane moved sideways by 2.5 pixels, computed independently


FX = 50.0
Z = 10.0
SHIFT = 2.5  # pixels: the reference point of target pixel u is at u + 2.5


def shifted_plane_setup(H=7, W=12, seed=8):
    rng = np.random.default_rng(seed)
    target = rng.uniform(size=(H, W, 3))
    reference = rng.uniform(size=(H, W, 3))
    tgt_depth = np.full((H, W), Z)
    ref_depth = Z + rng.uniform(-2.0, 2.0, size=(H, W))
    K = np.array([[FX, 0.0, W / 2], [0.0, FX, H / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[0, 3] = SHIFT * Z / FX  # x' = x + t moves the projection by fx t / z
    return target, reference, tgt_depth, ref_depth, T, K


def np_pair_reference(target, reference, ref_depth, auto_mask=True, weight_mask=True):
    """X^w, valid, D^warp by hand for the 2.5-pixel shift, then the losses of design.md 2.2."""
    H, W, _ = target.shape
    warped = np.zeros_like(target)
    sampled = np.zeros((H, W))
    valid = np.zeros((H, W))
    for u in range(W):
        if u + 3 <= W - 1:
            warped[:, u] = 0.5 * (reference[:, u + 2] + reference[:, u + 3])
            sampled[:, u] = 0.5 * (ref_depth[:, u + 2] + ref_depth[:, u + 3])
            valid[:, u] = 1.0
        elif u + 2 == W - 1:  # the right neighbour is outside: it contributes zero
            warped[:, u] = 0.5 * reference[:, u + 2]
            sampled[:, u] = 0.5 * ref_depth[:, u + 2]
    error = np_photometric(warped, target)
    identity = np_photometric(reference, target)
    diff = np.clip(np.abs(Z - sampled) / (Z + sampled), 0, 1)
    m_auto = (error < identity).astype(float) if auto_mask else np.ones((H, W))
    m_weight = 1 - diff if weight_mask else np.ones((H, W))
    photometric = (valid * m_weight * m_auto * error).sum() / valid.sum()
    geometry = (valid * m_auto * diff).sum() / valid.sum()
    return dict(
        photometric=photometric,
        geometry=geometry,
        valid=valid,
        auto_mask=m_auto,
        depth_inconsistency=diff,
        warped=warped,
    )


@pytest.mark.parametrize("auto_mask, weight_mask", [(True, True), (False, True), (True, False)])
def test_pair_losses_match_hand_computed_shift(auto_mask, weight_mask):
    target, reference, tgt_depth, ref_depth, T, K = shifted_plane_setup()
    expected = np_pair_reference(target, reference, ref_depth, auto_mask, weight_mask)
    with jax.enable_x64(True):
        fn = jax.jit(
            lambda *a: losses.pair_losses(*a, auto_mask=auto_mask, weight_mask=weight_mask)
        )
        out = fn(target, reference, tgt_depth, ref_depth, T, K)
        out = jax.tree.map(np.asarray, out)
    np.testing.assert_array_equal(out.valid, expected["valid"])
    np.testing.assert_allclose(out.warped, expected["warped"], atol=1e-9)
    np.testing.assert_allclose(
        out.depth_inconsistency[expected["valid"] > 0],
        expected["depth_inconsistency"][expected["valid"] > 0],
        atol=1e-9,
    )
    np.testing.assert_array_equal(out.auto_mask, expected["auto_mask"])
    if auto_mask:  # the random pair makes the auto-mask a real selection
        assert 0.2 < expected["auto_mask"].mean() < 0.8
    np.testing.assert_allclose(float(out.photometric), expected["photometric"], rtol=1e-9)
    np.testing.assert_allclose(float(out.geometry), expected["geometry"], rtol=1e-9)
    assert expected["geometry"] > 0.01


def test_pair_losses_identity_pose_same_image_is_zero():
    target, _, tgt_depth, _, _, K = shifted_plane_setup(seed=9)
    out = jax.jit(losses.pair_losses)(target, target, tgt_depth, tgt_depth, np.eye(4), K)
    assert float(out.valid.mean()) == 1.0
    assert abs(float(out.photometric)) < 1e-6 and abs(float(out.geometry)) < 1e-6


def test_pair_losses_without_valid_pixels_are_finite_with_finite_gradients():
    target, reference, tgt_depth, ref_depth, _, K = map(
        lambda x: jnp.asarray(x, jnp.float32), shifted_plane_setup(seed=10)
    )

    def loss(depth, T, target, reference, ref_depth, K):
        out = losses.pair_losses(target, reference, depth, ref_depth, T, K)
        return out.photometric + out.geometry, out.valid

    fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    for translation in ([1000.0, 0.0, 0.0], [0.0, 0.0, -20.0]):  # off the image; behind the camera
        T = jnp.eye(4).at[:3, 3].set(jnp.asarray(translation))
        (value, valid), grads = fn(tgt_depth, T, target, reference, ref_depth, K)
        assert float(valid.sum()) == 0.0
        assert float(value) == 0.0
        assert all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_pair_losses_auto_mask_has_no_gradient_and_weight_mask_has():
    target, reference, tgt_depth, ref_depth, T, K = map(
        lambda x: jnp.asarray(x, jnp.float32), shifted_plane_setup(seed=11)
    )

    def mask_sums(depth, target, reference, ref_depth, T, K):
        out = losses.pair_losses(target, reference, depth, ref_depth, T, K)
        return jnp.stack([jnp.sum(out.auto_mask), jnp.sum(out.weight_mask)])

    jacobian = jax.jit(jax.jacrev(mask_sums))(tgt_depth, target, reference, ref_depth, T, K)
    assert float(jnp.abs(jacobian[0]).max()) == 0.0
    assert float(jnp.abs(jacobian[1]).max()) > 0.0


# ------------------------------------------------------------------------------------------
# The official code's reductions (loss.auto_mask_error, masked_mean_over, min_mask_elements,
# loss_images; tests/test_official_reduction.py checks them against a transcription)


def test_photometric_error_clip_l1_on_normalised_images():
    a, b = random_images(12, (6, 7, 3), np.float64)
    a, b = (a - 0.45) / 0.225, (b - 0.45) / 0.225
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(lambda a, b: losses.photometric_error(a, b, clip_l1=True))(a, b))
        unclipped = np.asarray(losses.photometric_error(a, b))
        l1 = np.asarray(losses.l1_error(a, b, clip=True))
    dissim = np.clip((1.0 - np_ssim(a, b)) / 2.0, 0.0, 1.0)  # the same C1, C2
    clipped = np.clip(np.abs(a - b), 0.0, 1.0)
    np.testing.assert_allclose(got, 0.15 * clipped.mean(-1) + 0.85 * dissim.mean(-1), rtol=1e-10)
    np.testing.assert_allclose(l1, clipped.mean(-1), rtol=1e-12)
    assert np.abs(got - unclipped).max() > 1e-2  # normalised differences exceed 1
    # The CPU kernels (where they run) less the clipped excess, against the pure-JAX error:
    # values and gradients.
    cotangent = np.random.default_rng(15).normal(size=a.shape[:-1])
    with jax.enable_x64(True):
        outs = [jax.jit(jax.value_and_grad(
            lambda a, b, impl=impl: jnp.sum(cotangent * losses.photometric_error(
                a, b, clip_l1=True, implementation=impl)), argnums=(0, 1)))(a, b)
            for impl in (None, "xla")]
    for x, y in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-12)
    # On [0, 1] images the clip changes nothing.
    a, b = random_images(13, (6, 7, 3))
    np.testing.assert_allclose(
        np.asarray(losses.photometric_error(a, b, clip_l1=True)),
        np.asarray(losses.photometric_error(a, b)), atol=2e-6)


def test_normalize_image_and_mean_of_sums():
    np.testing.assert_allclose(np.asarray(losses.normalize_image(np.array([0.45, 0.675]))),
                               [0.0, 1.0], atol=1e-7)
    total, count = jnp.array([9.0, 9.0, 5.0, 0.0]), jnp.array([3.0, 4.0, 10.0, 0.0])
    np.testing.assert_allclose(np.asarray(losses.mean_of_sums(total, count)), [3, 2.25, 0.5, 0])
    # more than min_elements elements are needed, elements_per_pixel to a pixel: 9 <= 11 < 12
    got = losses.mean_of_sums(total, count, elements_per_pixel=3, min_elements=11)
    np.testing.assert_allclose(np.asarray(got), [0.0, 2.25, 0.5, 0.0])
    grad = jax.grad(lambda t: jnp.sum(losses.mean_of_sums(t, count, min_elements=3)))(total)
    np.testing.assert_allclose(np.asarray(grad), [0.0, 0.25, 0.1, 0.0])


@pytest.mark.parametrize("mean_over", ["valid", "valid_and_auto_mask"])
def test_pair_losses_sums_counts_and_l1_auto_mask(mean_over):
    target, reference, tgt_depth, ref_depth, T, K = shifted_plane_setup(seed=14)
    expected = np_pair_reference(target, reference, ref_depth)
    with jax.enable_x64(True):
        out = jax.tree.map(np.asarray, losses.pair_losses(
            target, reference, tgt_depth, ref_depth, T, K, auto_mask_error="l1",
            mean_over=mean_over))
    valid, warped = expected["valid"], expected["warped"]
    m_auto = (np.abs(warped - target).mean(-1) < np.abs(reference - target).mean(-1)).astype(float)
    np.testing.assert_array_equal(out.auto_mask, m_auto)
    diff = expected["depth_inconsistency"]
    error = np_photometric(warped, target)
    count = valid.sum() if mean_over == "valid" else (valid * m_auto).sum()
    np.testing.assert_allclose(float(out.count), count)
    np.testing.assert_allclose(float(out.photometric_sum), (valid * m_auto * (1 - diff) * error).sum(),
                               rtol=1e-9)
    np.testing.assert_allclose(float(out.geometry_sum), (valid * m_auto * diff).sum(), rtol=1e-9)
    np.testing.assert_allclose(float(out.photometric), float(out.photometric_sum) / count, rtol=1e-12)
    np.testing.assert_allclose(float(out.geometry), float(out.geometry_sum) / count, rtol=1e-12)

"""Mask algebra H', H2, H3 and the two hole fillers (Telea on the host, diffuse in JAX)."""

from __future__ import annotations

import functools

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.augment import holes
from hrjax.augment.holes import (
    compose_fill,
    diffuse_fill,
    dilate,
    hole_masks,
    telea_fill,
    telea_fill_timed,
    telea_inpaint_host,
    telea_mask,
)


def smooth_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """Smooth colours in (0.1, 0.9) that no uint8 level represents exactly."""
    rng = np.random.default_rng(seed)
    v = np.arange(height)[:, None, None] / height
    u = np.arange(width)[None, :, None] / width
    phase = rng.uniform(0, 2 * np.pi, (1, 1, 3))
    image = 0.5 + 0.35 * np.sin(5 * u + 3 * v + phase) * np.cos(4 * v - 2 * u + phase)
    return (image + 1e-4 * np.pi).astype(np.float32)


def random_hits(height: int, width: int, seed: int, hole_rate: float = 0.08) -> np.ndarray:
    """Scattered small holes plus a large hole block and a border band, as a forward warp leaves."""
    rng = np.random.default_rng(seed)
    hit = (rng.uniform(size=(height, width)) > hole_rate).astype(np.float32)
    hit[:, :5] = 0.0
    hit[height // 3 : height // 3 + 9, width // 2 : width // 2 + 12] = 0.0
    return hit


def ring(n: int, top: int, left: int, size: int) -> np.ndarray:
    out = np.zeros((n, n), bool)
    out[top : top + size, left : left + size] = True
    out[top + 1 : top + size - 1, left + 1 : left + size - 1] = False
    return out


# --- mask algebra -------------------------------------------------------------------------


class DilateTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_cv2_dilate(self):
        for size in (1, 3, 5):
            for seed in range(3):
                mask = (np.random.default_rng(seed).uniform(size=(13, 17)) > 0.85).astype(np.float32)
                expected = cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8))
                got = self.variant(functools.partial(dilate, size=size))(mask)
                np.testing.assert_array_equal(np.asarray(got), expected.astype(np.float32))

    @chex.variants(with_jit=True, without_jit=True)
    def test_hand_made_masks(self):
        n = 12
        hit = np.ones((n, n), np.float32)
        hit[2, 2] = 0.0  # a one-pixel hole
        hit[6:11, 5:10] = 0.0  # a 5x5 hole
        hit[0:3, 9:12] = 0.0  # a 3x3 hole in the corner
        H1, H2, H3 = self.variant(functools.partial(hole_masks, dilation=3))(hit)
        np.testing.assert_array_equal(H1, hit)
        expected_fill = np.zeros((n, n), bool)
        expected_fill[2, 2] = True
        expected_fill |= ring(n, 6, 5, 5)  # the 5x5 hole keeps a 3x3 interior
        expected_fill[0:3, 9:12] = True  # the corner hole: every pixel touches a hit ...
        expected_fill[0:2, 10:12] = False  # ... except those whose 3x3 window is all hole
        np.testing.assert_array_equal(np.asarray(H3) > 0, expected_fill)
        expected_dilated = (hit > 0) | expected_fill
        np.testing.assert_array_equal(np.asarray(H2) > 0, expected_dilated)
        np.testing.assert_array_equal(np.asarray(H2) - np.asarray(H1), np.asarray(H3))
        assert set(np.unique(np.asarray(H3))) <= {0.0, 1.0}


def test_dilation_5_reaches_two_pixels():
    hit = np.ones((11, 11), np.float32)
    hit[2:9, 2:9] = 0.0  # a 7x7 hole: rim of width 2 filled, 3x3 interior not
    _, _, H3 = hole_masks(hit, dilation=5)
    expected = np.zeros((11, 11), bool)
    expected[2:9, 2:9] = True
    expected[4:7, 4:7] = False
    np.testing.assert_array_equal(np.asarray(H3) > 0, expected)


# --- Telea ------------------------------------------------------------------------------------


@pytest.mark.parametrize("filler", ["telea", "diffuse"])
def test_small_holes_filled_large_interior_zero_hits_untouched(filler):
    fill_fn = (lambda *a: telea_fill(*a).image) if filler == "telea" else diffuse_fill
    n = 24
    image = smooth_image(4 * n, 4 * n)[:n, :n]  # about 0.02 per pixel at most
    hit = np.ones((n, n), np.float32)
    hit[4, 4] = hit[10, 15] = hit[11, 15] = 0.0  # small holes
    hit[12:20, 3:11] = 0.0  # a large hole
    splat = image * hit[..., None]  # what a forward warp leaves: 0 at holes
    H1, H2, H3 = (np.asarray(m) for m in hole_masks(hit, 3))
    out = np.asarray(jax.jit(fill_fn)(splat, H1, H3))
    hits = hit > 0
    np.testing.assert_array_equal(out[hits], image[hits])  # float colours, bit for bit
    np.testing.assert_array_equal(out[H2 == 0], 0.0)  # large hole interior
    assert (H2 == 0).sum() == 36
    small = np.zeros((n, n), bool)
    small[4, 4] = small[10, 15] = small[11, 15] = True
    # Small holes of a smooth image come back within a few uint8 levels of the truth.
    np.testing.assert_allclose(out[small], image[small], atol=4 / 255)
    # The rim of the large hole is filled from its hit side.
    rim = (H3 > 0) & ~small
    assert rim.sum() == 28
    np.testing.assert_allclose(out[rim], image[rim], atol=0.03)
    if filler == "telea":  # only H3 values are quantised: all of them are uint8 levels
        np.testing.assert_allclose(out[H3 > 0] * 255, np.round(out[H3 > 0] * 255), atol=1e-3)


def _flat_scene(n: int = 40, colour: float = 0.8):
    image = np.full((n, n, 3), colour, np.float32)
    hit = np.ones((n, n), np.float32)
    hit[10:30, 12:32] = 0.0  # a large hole
    hit[:, :4] = 0.0  # and a border band
    splat = image * hit[..., None]
    return splat, hit, *(np.asarray(m) for m in hole_masks(hit, 3))


def test_zeros_of_large_holes_do_not_bleed_into_the_fill():
    colour = 0.8
    splat, hit, H1, H2, H3 = _flat_scene(colour=colour)
    fill = H3 > 0
    ours = np.asarray(telea_fill(splat, H1, H3).image)
    # OpenCV's Telea is biased by up to 2 uint8 levels even on a constant image.
    np.testing.assert_allclose(ours[fill], colour, atol=3 / 255)
    # The official recipe: zero the large holes, inpaint with mask H3 only. Telea then takes the
    # zeros inside the large holes as known colours and darkens the rim.
    official_input = np.round(splat * H2[..., None] * 255).astype(np.uint8)
    official = cv2.inpaint(official_input, H3.astype(np.uint8), 3, cv2.INPAINT_TELEA) / 255.0
    assert official[fill].mean() < colour - 0.1
    assert official[fill].min() < 0.5 * colour
    diffused = np.asarray(diffuse_fill(splat, H1, H3))
    np.testing.assert_allclose(diffused[fill], colour, rtol=1e-6)


def test_telea_mask_gives_the_fill_of_the_all_holes_mask():
    # Restricting Telea's mask to the hole pixels within 2 * radius of H3 changes nothing on H3
    # compared with masking every hole (whose only sources are hits by construction).
    H, W = 48, 96
    image = smooth_image(H, W, seed=1)
    for seed in range(3):
        hit = random_hits(H, W, seed)
        hit[5:40, 30:70] = 0.0  # a hole much wider than Telea's reach
        hit[:, -20:] = 0.0
        _, _, H3 = (np.asarray(m) for m in hole_masks(hit, 3))
        quantised = np.round(image * hit[..., None] * 255).astype(np.uint8)
        all_holes = (hit == 0).astype(np.uint8)
        reference = cv2.inpaint(quantised, all_holes, 3, cv2.INPAINT_TELEA)
        mask = telea_mask(hit, H3, 3)
        assert mask.sum() < all_holes.sum()  # the restriction does save work here
        assert np.all(mask[H3 > 0] == 1)
        restricted = cv2.inpaint(quantised, mask, 3, cv2.INPAINT_TELEA)
        np.testing.assert_array_equal(restricted[H3 > 0], reference[H3 > 0])


def test_host_function_is_batch_aware():
    H, W = 16, 20
    images = np.stack([smooth_image(H, W, s) for s in range(6)]).reshape(2, 3, H, W, 3)
    hits = np.stack([random_hits(H, W, s) for s in range(6)]).reshape(2, 3, H, W)
    fills = np.asarray(jax.vmap(jax.vmap(lambda h: hole_masks(h, 3)[2]))(hits))
    painted, ms = telea_inpaint_host(images * hits[..., None], hits, fills, 3)
    assert painted.shape == images.shape and painted.dtype == np.float32
    assert ms.shape == (2, 3) and np.all(ms > 0)
    single, _ = telea_inpaint_host(images[1, 2] * hits[1, 2, ..., None], hits[1, 2], fills[1, 2], 3)
    np.testing.assert_array_equal(painted[1, 2], single)


def test_telea_callback_under_jit_and_vmap_calls_the_host_once(monkeypatch):
    calls = []
    original = holes.telea_inpaint_host

    def counting(image, hit, fill, radius):
        calls.append(image.shape)
        return original(image, hit, fill, radius)

    monkeypatch.setattr(holes, "telea_inpaint_host", counting)
    B, H, W = 4, 16, 24
    images = np.stack([smooth_image(H, W, s) for s in range(B)])
    hits = np.stack([random_hits(H, W, s) for s in range(B)])
    splats = images * hits[..., None]
    fills = np.asarray(jax.vmap(lambda h: hole_masks(h, 3)[2])(hits))
    out, ms = jax.block_until_ready(jax.jit(jax.vmap(telea_fill_timed))(splats, hits, fills))
    assert calls == [(B, H, W, 3)]  # the host runs asynchronously: count after the result is ready
    assert ms.shape == (B,) and np.all(np.asarray(ms) > 0)
    for b in range(B):
        np.testing.assert_array_equal(out[b], telea_fill(splats[b], hits[b], fills[b]).image)


def test_telea_has_no_gradient_path():
    H, W = 12, 12
    hit = random_hits(H, W, 0)
    fill = np.asarray(hole_masks(hit, 3)[2])
    image = jnp.asarray(smooth_image(H, W) * hit[..., None])

    def total(scale):
        filled, ms = telea_fill_timed(image * scale, hit, fill)
        return jnp.sum(filled) + ms

    grad = jax.grad(total)(jnp.float32(1.0))
    assert grad == 0.0  # stop_gradient'ed inputs: the callback is a constant to autodiff


# --- diffuse ----------------------------------------------------------------------------------


class DiffuseTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_a_numpy_loop(self):
        H, W = 14, 18
        image = smooth_image(H, W, seed=2)
        hit = random_hits(H, W, 3, hole_rate=0.2)
        fill = np.asarray(hole_masks(hit, 3)[2])
        got = np.asarray(self.variant(functools.partial(diffuse_fill, iterations=4))(image * hit[..., None], hit, fill))
        # Independent float64 loop over pixels.
        value = image.astype(np.float64) * hit[..., None]
        known = hit.copy()
        for _ in range(4):
            new_value, new_known = value.copy(), known.copy()
            for i in range(H):
                for j in range(W):
                    if fill[i, j] == 0:
                        continue
                    window = (slice(max(i - 1, 0), i + 2), slice(max(j - 1, 0), j + 2))
                    count = known[window].sum()
                    if count > 0:
                        new_value[i, j] = (value[window] * known[window][..., None]).sum((0, 1)) / count
                        new_known[i, j] = 1.0
            value, known = new_value, new_known
        expected = np.where(hit[..., None] > 0, image, np.where(fill[..., None] > 0, value, 0.0))
        np.testing.assert_allclose(got, expected, atol=1e-6)
        np.testing.assert_array_equal(got[hit > 0], image[hit > 0])

    @chex.variants(with_jit=True, without_jit=True)
    def test_vmaps(self):
        B, H, W = 3, 10, 12
        images = np.stack([smooth_image(H, W, s) for s in range(B)])
        hits = np.stack([random_hits(H, W, s, 0.3) for s in range(B)])
        fills = np.asarray(jax.vmap(lambda h: hole_masks(h, 3)[2])(hits))
        batched = self.variant(jax.vmap(diffuse_fill))(images * hits[..., None], hits, fills)
        for b in range(B):
            np.testing.assert_allclose(
                batched[b], diffuse_fill(images[b] * hits[b, ..., None], hits[b], fills[b]), atol=1e-7
            )


def test_diffuse_needs_dilation_over_two_iterations():
    n = 11
    image = np.full((n, n, 3), 0.6, np.float32)
    hit = np.ones((n, n), np.float32)
    hit[2:9, 2:9] = 0.0
    _, _, fill = hole_masks(hit, dilation=5)  # a rim two pixels wide
    fill = np.asarray(fill) > 0
    one = np.asarray(diffuse_fill(image * hit[..., None], hit, fill, iterations=1))
    two = np.asarray(diffuse_fill(image * hit[..., None], hit, fill, iterations=2))
    assert np.sum(one[fill][:, 0] == 0.0) == 16  # the inner ring is not reached yet
    np.testing.assert_allclose(two[fill], 0.6, rtol=1e-6)


def test_compose_fill_selects_by_mask():
    image = np.full((2, 2, 1), 0.3, np.float32)
    filled = np.full((2, 2, 1), 0.7, np.float32)
    hit = np.array([[1, 0], [0, 0]], np.float32)
    fill = np.array([[0, 1], [0, 0]], np.float32)
    out = np.asarray(compose_fill(image, hit, fill, filled))[..., 0]
    np.testing.assert_array_equal(out, np.array([[0.3, 0.7], [0.0, 0.0]], np.float32))


@pytest.mark.parametrize("channels", [1, 4])
def test_telea_other_channel_counts(channels):
    # cv2 paints 1- and 3-channel uint8; other counts go channel by channel. Telea weighs every
    # channel alike, so a grey image gets the same fill whatever the channel count.
    H, W = 20, 24
    grey = smooth_image(4 * H, 4 * W)[:H, :W, :1]
    hit = random_hits(H, W, 5)
    fill = np.asarray(hole_masks(hit, 3)[2])
    rgb = np.asarray(telea_fill(np.repeat(grey, 3, -1) * hit[..., None], hit, fill).image)
    out = np.asarray(telea_fill(np.repeat(grey, channels, -1) * hit[..., None], hit, fill).image)
    assert out.shape == (H, W, channels)
    np.testing.assert_array_equal(out, np.repeat(rgb[..., :1], channels, -1))
    np.testing.assert_allclose(out[fill > 0], np.repeat(grey, channels, -1)[fill > 0], atol=0.05)

"""A batch of smooth images with depth, and a small stand-in PoseNet, for the augmentation tests
(tests/test_augment_loss.py, and the two-device worker of tests/test_augment_shard.py)."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


def synthetic_batch(B, H, W, dtype=np.float32, seed=0):
    """(B, H, W, 3) images, (B, H, W) depths, (B, 3, 3) K."""
    rng = np.random.default_rng(seed)
    v = np.arange(H)[:, None, None]
    u = np.arange(W)[None, :, None]
    phases = rng.uniform(0, 6, (B, 1, 1, 1, 3))
    image = 0.5 + 0.3 * np.sin(0.35 * u + 0.2 * v + phases) * np.cos(0.25 * v - 0.1 * u + phases)
    image = image[:, 0]
    depth = 4.0 + 6.0 * rng.uniform(size=(B, 1, W)) + 2.0 * (v[..., 0] / H)[None]
    K = np.array([[0.58 * W, 0, W / 2 - 0.5], [0, 0.58 * W, H / 2 - 0.5], [0, 0, 1]])
    return image.astype(dtype), depth.astype(dtype), np.repeat(K[None], B, 0).astype(dtype)


def init_pose_net(seed, dtype=np.float32):
    rng = np.random.default_rng(seed)
    return {"A": (0.3 * rng.normal(size=(6, 12))).astype(dtype), "b": (0.01 * rng.normal(size=6)).astype(dtype)}


def apply_pose_net(params, target, reference):
    """A small stand-in PoseNet: image statistics of the pair -> (B, 6)."""
    features = jnp.concatenate(
        [
            jnp.mean(target, axis=(1, 2)),
            jnp.mean(reference, axis=(1, 2)),
            jnp.mean(target * reference, axis=(1, 2)),
            jnp.mean(jnp.abs(target - reference), axis=(1, 2)),
        ],
        axis=-1,
    )
    return 0.05 * jnp.tanh(features @ params["A"].T + params["b"])


def bind(params_list):
    return [functools.partial(apply_pose_net, p) for p in params_list]

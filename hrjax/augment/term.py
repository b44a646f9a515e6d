"""L_aug as a term of the objective: when it is on (the gate), and how it runs on the model.

``augmentation_term`` takes the model whole: it splits out the PoseNets, runs
``augmentation_loss`` on a copy under ``jax.lax.cond`` (skipped when the gate is off), applies
the PoseNets' BatchNorm policy (``augment.posenet_batchnorm``) and writes their statistics back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from hrjax.augment.loss import augmentation_loss
from hrjax.config import AugmentConfig, Config


def augment_start_step(config: Config) -> int:
    """The first step with augmentation: the later of ``augment.start_step`` and
    ``augment.start_fraction * train.num_steps`` (rounded up)."""
    fraction_step = math.ceil(config.augment.start_fraction * config.train.num_steps)
    return max(int(config.augment.start_step), int(fraction_step))


def augmentation_gate(
    key: jax.Array, step: ArrayLike, augment_config: AugmentConfig, start_step: int | None = None
) -> jax.Array:
    """Boolean scalar: is L_aug on for this batch? ``enabled``, ``step >= start_step`` (default
    ``augment_config.start_step``; ``augment_start_step`` resolves the fraction) and a coin with
    ``probability``. Use the same key on every device so the whole global batch agrees."""
    if not augment_config.enabled:
        return jnp.zeros((), bool)
    start_step = augment_config.start_step if start_step is None else start_step
    coin = jax.random.uniform(key, ()) < augment_config.probability
    return (jnp.asarray(step) >= start_step) & coin


def example_keys(key: jax.Array, batch: Mapping) -> jax.Array:
    """(b,) keys, one per example of this shard: ``fold_in(key, global example index)``, the index
    being ``batch["example_index"]`` (added by the train step).

    The same example gets the same key on 1 or N devices (unlike ``split(key, b)`` per shard).
    ``key``: a typed key or raw key data.
    """
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(batch["example_index"])


def _with_batch_dependence(tree, image):
    # Adds a zero computed from the batch: under shard_map, lax.cond needs both branches'
    # outputs to vary across devices alike, and host-callback metrics or constant zeros
    # would otherwise be device-invariant.
    anchor = 0.0 * jnp.sum(image)
    return jax.tree.map(lambda v: v + anchor.astype(v.dtype), tree)


def augmentation_term(model, batch: Mapping, ref_depth: jax.Array, config: Config, key: jax.Array, step):
    """(L_aug without alpha_4, active (0.0 or 1.0), {"aug/...": terms}) of one batch.

    ``model``: an ``HRModel``; its PoseNets' BatchNorm statistics are updated unless
    ``augment.posenet_batchnorm`` is "batch_no_update". ``batch``: ``reference`` (B, H, W, 3) is
    X^t, ``K`` (B, 3, 3), and ``example_index`` when the train step adds it (per-example keys);
    ``ref_depth`` (B, H, W): X^t's finest predicted depth. ``step`` may be traced.
    """
    augment_config = config.augment
    order = config.loss.compose_order
    gate_key, aug_key = jax.random.split(key)  # the gate's coin and the poses are independent
    if "example_index" in batch:
        # One key per example from its global index (added by the train step), so N devices
        # draw the poses one device would; the gate's coin stays shared by the whole batch.
        aug_key = example_keys(aug_key, batch)
    graphdef, pose_state = nnx.split(model.pose_nets)
    w_t, w_q = model.w_t[...], model.w_q[...]
    if not config.loss.learn_augment_weights:
        w_t, w_q = jax.lax.stop_gradient(w_t), jax.lax.stop_gradient(w_q)
    args = (
        pose_state,
        w_t,
        w_q,
        jnp.asarray(batch["reference"]),
        jax.lax.stop_gradient(ref_depth),
        jnp.asarray(batch["K"], ref_depth.dtype),
        aug_key,
    )

    def run(pose_state, w_t, w_q, image, depth, K, key):
        # A copy: the model's own Variables change only through the nnx.update below.
        pose_nets = nnx.merge(graphdef, pose_state, copy=True)
        if augment_config.posenet_batchnorm == "running":
            pose_nets.eval()  # the real pairs' statistics; the augmented ones leave them alone
        loss, terms = augmentation_loss(
            pose_nets, w_t, w_q, image, depth, K, key, augment_config, order=order,
            translation_distance=config.loss.augment_translation_distance,
            rotation_distance=config.loss.augment_rotation_distance,
        )
        return _with_batch_dependence((loss, dict(terms)), image), nnx.state(pose_nets)

    start_step = augment_start_step(config)
    always_on = augment_config.probability >= 1.0 and (
        start_step <= 0 or (isinstance(step, int) and step >= start_step)
    )
    if always_on:
        (loss, terms), new_state = run(*args)
        active = jnp.ones((), loss.dtype)
    else:
        out_shape = jax.eval_shape(run, *args)[0]

        def skip(pose_state, w_t, w_q, image, *_):
            zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)
            return _with_batch_dependence(zeros, image), pose_state

        active = augmentation_gate(gate_key, step, augment_config, start_step)
        (loss, terms), new_state = jax.lax.cond(active, run, skip, *args)
        active = active.astype(loss.dtype)
    if augment_config.posenet_batchnorm != "batch_no_update":
        nnx.update(model.pose_nets, new_state)  # the running statistics (parameters are unchanged)
    named = {k if k.startswith("aug/") else f"aug/{k}": v for k, v in terms.items()}
    return loss, active, named

"""The pure per-shard train step and its two data-parallel wrappers (shard_map and pmap).

``make_train_step`` returns ``train_step(state, batch, key, lr_scale=None) -> (state, metrics)``:
the body that runs on one shard of the global batch (``lr_scale``: the learning-rate schedule's
multiplier, replicated). Its only collectives are ``lax.pmean(..., "data")`` of the
gradients and metrics and, through ``nnx.BatchNorm(axis_name="data")``, of the BatchNorm
statistics, so it runs unchanged under ``jax.jit(jax.shard_map(...))`` on a mesh of any size and
under ``jax.pmap(..., axis_name="data")``, and N devices reproduce one device on the same global
batch (per-example losses averaged with equal shard sizes).

Randomness: ``key`` is the same on every shard, so per-batch decisions (whether to augment)
agree across devices. Per-example randomness that must not depend on the number of devices
should come from ``example_keys(key, batch)``: ``fold_in(key, global example index)``, the index
being ``batch["example_index"]`` (added by the step). Randomness drawn with
``jax.random.split(key, local_batch)`` instead repeats across shards and differs from a
one-device run; the device-equivalence tests therefore run the objective without augmentation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax import lax
from jax.typing import ArrayLike
from jax.sharding import Mesh, PartitionSpec as P

from hrjax.config import Config
from hrjax.objective import example_keys, total_loss  # example_keys: part of this module's interface
from hrjax.train.state import DATA_AXIS, LrScale, TrainState, make_optimizer, make_schedule
from hrjax.xla_options import jit as _jit

# loss_fn(model, batch, key, step) -> (scalar loss, dict of named scalar terms)
LossFn = Callable[[nnx.Module, Mapping[str, jax.Array], jax.Array, jax.Array], tuple[jax.Array, dict]]
Batch = Mapping[str, jax.Array]


def objective_loss_fn(config: Config, axis_name: str | None = DATA_AXIS) -> LossFn:
    """The production loss: ``hrjax.objective.total_loss`` with the run's config; ``axis_name``
    makes a pooled batch reduction (``loss.batch_reduction="pooled"``) pool across devices."""
    def loss_fn(model, batch, key, step):
        return total_loss(model, batch, config, key, step, axis_name=axis_name)

    return loss_fn


def _global_example_index(batch: Batch, axis_name: str) -> jax.Array:
    local = jax.tree.leaves(batch)[0].shape[0]
    return lax.axis_index(axis_name) * local + jnp.arange(local, dtype=jnp.int32)


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.stack(leaves).all() if leaves else jnp.asarray(True)


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def make_train_step(
    config: Config,
    graphdef: nnx.GraphDef,
    *,
    loss_fn: LossFn | None = None,
    optimizer: optax.GradientTransformation | None = None,
    axis_name: str = DATA_AXIS,
) -> Callable[..., tuple[TrainState, dict[str, jax.Array]]]:
    """The per-shard step ``(state, batch, key, lr_scale=None) -> (state, metrics)``.

    Args:
      config: the run's config (optimiser and BatchNorm settings; the default loss).
      graphdef: the model structure (``split_model``), static.
      loss_fn: ``(model, batch, key, step) -> (loss, terms)`` on this shard's examples, a mean
        over them; default ``hrjax.objective.total_loss``.
      optimizer: default ``make_optimizer(config.optim)`` (it must match the state's opt_state).

    The batch is this shard's part of the global batch (dict of (b, ...) arrays). The update is
    applied only when the averaged loss and every averaged gradient are finite; otherwise
    params, BatchNorm statistics and optimiser state stay as they were and ``skipped`` grows.
    ``lr_scale``, a () float32 replicated like the state, multiplies the optimiser's updates:
    Adam's update is linear in its rate, so this is the rate times ``lr_scale``
    (``make_lr_scale``); None multiplies nothing.
    Metrics (averaged over the axis): ``loss``, every term, ``grad_norm``, ``skipped`` (total so
    far), ``nonfinite`` (1.0 when this step was skipped) and ``train/learning_rate`` (the rate
    of ``make_schedule(config.optim)`` at this update times ``lr_scale``).
    """
    loss_fn = objective_loss_fn(config, axis_name) if loss_fn is None else loss_fn
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer
    schedule = make_schedule(config.optim)
    stats_synced = config.model.sync_batchnorm

    def train_step(state: TrainState, batch: Batch, key: jax.Array, lr_scale: jax.Array | None = None):
        batch = dict(batch)
        batch.setdefault("example_index", _global_example_index(batch, axis_name))
        if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.wrap_key_data(key)

        def loss_of(params):
            model = nnx.merge(graphdef, params, state.batch_stats, copy=True)
            model.train()
            loss, terms = loss_fn(model, batch, key, state.step)
            return loss, (terms, nnx.state(model, nnx.BatchStat))

        # Replicated parameters are cast to device-varying so that each shard's gradient is its
        # own; without the cast shard_map's gradient would already be the sum over shards.
        params = lax.pcast(state.params, axis_name, to="varying")
        (loss, (terms, batch_stats)), grads = jax.value_and_grad(loss_of, has_aux=True)(params)
        grads = lax.pmean(grads, axis_name)
        terms = {name: jnp.asarray(value, jnp.float32) for name, value in terms.items()}
        loss, terms = lax.pmean((loss, terms), axis_name)
        if not stats_synced:  # per-device statistics: keep their average
            batch_stats = lax.pmean(batch_stats, axis_name)

        # A non-finite loss or gradient discards the whole update.
        ok = jnp.isfinite(loss) & _all_finite(grads)

        def update(params, opt_state, grads, batch_stats):
            updates, opt_state = optimizer.update(grads, opt_state, params)
            if lr_scale is not None:
                updates = jax.tree.map(lambda u: u * jnp.asarray(lr_scale, u.dtype), updates)
            return optax.apply_updates(params, updates), opt_state, batch_stats

        def keep(params, opt_state, grads, batch_stats):
            return params, opt_state, state.batch_stats

        # A cond, not a select of new and old: with the old values still read after the
        # donated buffers are updated in place, XLA copied the whole optimiser state at the
        # start of the step and held it through the peak.
        params, opt_state, batch_stats = lax.cond(
            ok, update, keep, state.params, state.opt_state, grads, batch_stats)
        skipped = state.skipped + jnp.where(ok, 0, 1).astype(state.skipped.dtype)
        # optax's counter of applied updates, which the schedule reads
        learning_rate = schedule(state.step - state.skipped)
        if lr_scale is not None:
            learning_rate = learning_rate * lr_scale
        new_state = state.replace(
            step=state.step + 1,
            params=params,
            batch_stats=batch_stats,
            opt_state=opt_state,
            skipped=skipped,
        )
        metrics = {
            "loss": loss,
            **terms,
            "grad_norm": _global_norm(grads),
            "skipped": skipped,
            "nonfinite": jnp.where(ok, 0.0, 1.0),
            "train/learning_rate": jnp.asarray(learning_rate, jnp.float32),
        }
        return new_state, metrics

    return train_step


def _shard_map(train_step, mesh: Mesh, axis_name: str, *, scaled: bool):
    return jax.shard_map(
        train_step,
        mesh=mesh,
        # state, batch, key and (scaled) lr_scale
        in_specs=(P(), P(axis_name), P(), *((P(),) if scaled else ())),
        out_specs=(P(), P()),  # state, metrics
        check_vma=True,
    )


def _platform(mesh: Mesh) -> str:
    return mesh.devices.flat[0].platform


def shard_train_step(train_step, mesh: Mesh, *, axis_name: str = DATA_AXIS, donate: bool = False):
    """``jax.jit(jax.shard_map(train_step))`` over ``mesh``: ``(state, batch, key, lr_scale=None)``,
    state, key and lr_scale replicated, the batch's leading axis split over ``axis_name``; takes
    and returns global arrays."""
    plain, scaled = (_shard_map(train_step, mesh, axis_name, scaled=s) for s in (False, True))

    def step(state: TrainState, batch: Batch, key: jax.Array, lr_scale: jax.Array | None = None):
        if lr_scale is None:
            return plain(state, batch, key)
        return scaled(state, batch, key, lr_scale)

    return _jit(step, platform=_platform(mesh), donate_argnums=(0,) if donate else ())


def pmap_train_step(train_step, *, axis_name: str = DATA_AXIS):
    """The same body under ``jax.pmap``: state and key broadcast, batch (N, b, ...) per device.

    Returns state and metrics with a leading device axis (identical rows).
    """
    return jax.pmap(train_step, axis_name=axis_name, in_axes=(None, 0, None))


def step_key(state: TrainState) -> jax.Array:
    """The key of the step ``state.step``: ``fold_in(base key, step)`` (restart-safe)."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)


def make_global_step(train_step, mesh: Mesh, *, lr_scale: LrScale | None = None, axis_name: str = DATA_AXIS,
                     donate: bool = False):
    """The loop's step: ``(state, global batch, time_fraction=0.0) -> (state, metrics)``, one
    jit, the key drawn from the state (``step_key``) so a resumed run sees the same keys as a
    straight one.

    ``lr_scale`` (``make_lr_scale``): ``lr_scale(state, time_fraction)`` is computed in the jit
    and passed to ``train_step`` as its fourth argument; ``time_fraction`` (a () float32: the
    seconds of a time budget spent / the budget) is read by nothing else. Without it
    ``train_step`` gets three arguments. ``donate`` lets XLA reuse the old state's buffers;
    leave it off while an asynchronous checkpoint may still be reading them.
    """
    sharded = _shard_map(train_step, mesh, axis_name, scaled=lr_scale is not None)

    @functools.partial(_jit, platform=_platform(mesh), donate_argnums=(0,) if donate else ())
    def global_step(state: TrainState, batch: Batch, time_fraction: ArrayLike = 0.0
                    ) -> tuple[TrainState, dict[str, Any]]:
        key = jax.random.key_data(step_key(state))
        if lr_scale is None:
            return sharded(state, batch, key)
        return sharded(state, batch, key, lr_scale(state, time_fraction))

    return global_step

"""The training state: a pytree of parameters, BatchNorm statistics, optimiser state and counters.

The model's structure (the NNX graphdef) is static and lives outside the state, in the closure of
the train step; the state holds only arrays, so it can be jitted, sharded and checkpointed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct
from jax.typing import ArrayLike

from hrjax.choices import LR_SCHEDULES
from hrjax.config import Config, ModelConfig, OptimConfig
from hrjax.errors import HrjaxError
from hrjax.model_factory import DATA_AXIS, build_model, pretrained_path, without_pretrained  # noqa: F401 -- old paths
from hrjax.models import load_pretrained_encoders


@struct.dataclass
class TrainState:
    """Everything a run needs to continue exactly where it stopped.

    step:        () int32, number of completed train steps (applied or skipped).
    params:      nnx.State of the model's nnx.Param variables.
    batch_stats: nnx.State of the model's nnx.BatchStat variables (BatchNorm running statistics).
    opt_state:   the optax state of ``params``.
    rng:         (2,) uint32 raw key data of the run's base key; step s uses fold_in(rng, s).
    skipped:     () int32, updates skipped because the loss or a gradient was not finite.
    """

    step: jax.Array
    params: nnx.State
    batch_stats: nnx.State
    opt_state: Any
    rng: jax.Array
    skipped: jax.Array


def make_schedule(optim_config: OptimConfig) -> optax.Schedule:
    """Constant learning rate, or step decay by ``decay_factor`` every ``decay_steps`` updates;
    with ``warmup_steps``, a linear ramp from 0 over the first updates before either."""
    if optim_config.decay_steps > 0:
        schedule = optax.exponential_decay(
            init_value=optim_config.learning_rate,
            transition_steps=optim_config.decay_steps,
            decay_rate=optim_config.decay_factor,
            staircase=True,
        )
    else:
        schedule = optax.constant_schedule(optim_config.learning_rate)
    if optim_config.warmup_steps > 0:
        ramp = optax.linear_schedule(0.0, optim_config.learning_rate, optim_config.warmup_steps)
        schedule = optax.join_schedules([ramp, schedule], [optim_config.warmup_steps])
    return schedule


def budget_fraction(updates: ArrayLike, num_steps: int, time_fraction: ArrayLike = 0.0) -> jax.Array:
    """p, the elapsed fraction of the run's budget: the larger of ``updates / num_steps`` and
    ``time_fraction`` (training seconds / the time budget; 0 without one), clipped to [0, 1]."""
    by_steps = jnp.asarray(updates, jnp.float32) / jnp.float32(max(num_steps, 1))
    return jnp.clip(jnp.maximum(by_steps, jnp.asarray(time_fraction, jnp.float32)), 0.0, 1.0)


def schedule_scale(optim_config: OptimConfig, fraction: ArrayLike) -> jax.Array:
    """The multiplier of ``learning_rate`` at budget fraction p (clipped to [0, 1]) under
    ``optim_config.schedule``: 1 for "constant"; "cosine" and "linear" go from 1 at p =
    ``decay_start`` (1 before it) to ``final_fraction`` at p = 1."""
    if optim_config.schedule not in LR_SCHEDULES:
        raise ValueError(f"schedule {optim_config.schedule!r} is not one of {LR_SCHEDULES}")
    start = optim_config.decay_start
    p = jnp.clip(jnp.asarray(fraction, jnp.float32), 0.0, 1.0)
    if start > 0.0:
        p = jnp.clip((p - jnp.float32(start)) / jnp.float32(1.0 - start), 0.0, 1.0)
    final = jnp.float32(optim_config.final_fraction)
    if optim_config.schedule == "cosine":
        return final + (1.0 - final) * 0.5 * (1.0 + jnp.cos(jnp.pi * p))
    if optim_config.schedule == "linear":
        return 1.0 - (1.0 - final) * p
    return jnp.ones_like(p)


# lr_scale(state, time_fraction) -> () float32: the multiplier of the update of state's step
LrScale = Callable[["TrainState", ArrayLike], jax.Array]


def make_lr_scale(config: Config) -> LrScale | None:
    """``lr_scale(state, time_fraction)``: ``schedule_scale`` for the update that the step of
    ``state`` applies; None for the constant schedule (the step then multiplies nothing).

    The step part of p counts the updates applied before this one (``state.step -
    state.skipped``, which is optax's own counter), not wall time: a step-budgeted run is
    deterministic and resumes bit for bit. Only ``time_fraction`` comes from the host.
    """
    if config.optim.schedule == "constant":
        return None

    def lr_scale(state: TrainState, time_fraction: ArrayLike) -> jax.Array:
        p = budget_fraction(state.step - state.skipped, config.train.num_steps, time_fraction)
        return schedule_scale(config.optim, p)

    return lr_scale


def make_optimizer(optim_config: OptimConfig) -> optax.GradientTransformation:
    """Adam (paper: lr 1e-4, betas 0.9 / 0.999) with the schedule of ``make_schedule``, after
    clipping the global gradient norm to ``clip_grad_norm`` when that is positive.

    The schedule counts applied updates (optax's own counter), so skipped steps do not advance it.
    ``optim.schedule`` is not part of it: the train step multiplies the updates by
    ``make_lr_scale``'s multiplier, which also sees the time budget.
    """
    adam = optax.adam(make_schedule(optim_config), b1=optim_config.b1, b2=optim_config.b2)
    if optim_config.clip_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(optim_config.clip_grad_norm), adam)
    return adam


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """(graphdef, params, batch_stats); any other variable type is an error (it would be lost)."""
    graphdef, params, batch_stats, rest = nnx.split(model, nnx.Param, nnx.BatchStat, ...)
    if jax.tree.leaves(rest):
        raise HrjaxError(
            "train state: the model holds variables that are neither nnx.Param nor nnx.BatchStat: "
            f"{sorted(str(k) for k, _ in nnx.to_flat_state(rest))[:5]}"
        )
    return graphdef, params, batch_stats


def merge_model(graphdef: nnx.GraphDef, state: TrainState) -> nnx.Module:
    """The model with the state's parameters and statistics (a fresh copy; eval mode is up to you)."""
    return nnx.merge(graphdef, state.params, state.batch_stats, copy=True)


# Compiler options of the one-off initialisation programs on CPU: unoptimised code compiles in
# a third of the time, and the program runs once.
_INIT_COMPILER_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}


def _run_once(fun, *args):
    """``fun(*args)`` as one jitted program that is compiled, run and dropped (not cached)."""
    options = _INIT_COMPILER_OPTIONS if jax.default_backend() == "cpu" else {}
    return jax.jit(fun).lower(*args).compile(options)(*args)


def _init_model_state(model_config: ModelConfig, seed: int):
    """(graphdef, params, batch_stats) of ``build_model(model_config, seed=seed)``.

    Eagerly, every initialiser is compiled and run on its own, and JAX keeps those executables
    for the rest of the process; as one program it is faster and nothing stays
    (docs/performance.md). The values agree with eager initialisation to float rounding.
    Pretrained encoder weights are read afterwards.
    """
    fresh = without_pretrained(model_config)
    graphdefs = []  # the static half, kept from the one trace (an eval_shape would build it again)

    def init():
        graphdef, params, batch_stats = split_model(build_model(fresh, seed=seed))
        graphdefs.append(graphdef)
        return params, batch_stats

    params, batch_stats = _run_once(init)
    (graphdef,) = graphdefs
    if pretrained_path(model_config):
        model = nnx.merge(graphdef, params, batch_stats)
        load_pretrained_encoders(model, model_config.pretrained_encoder)
        graphdef, params, batch_stats = split_model(model)
    return graphdef, params, batch_stats


def create_train_state(
    config: Config, optimizer: optax.GradientTransformation | None = None, *, model=None
) -> tuple[nnx.GraphDef, TrainState]:
    """A fresh state from ``config.train.seed`` (model init and the run's base PRNG key).

    ``model`` replaces the HRModel built from ``config.model`` (tests use tiny stand-ins).
    """
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer
    if model is None:
        graphdef, params, batch_stats = _init_model_state(config.model, config.train.seed)
    else:
        graphdef, params, batch_stats = split_model(model)
    rng = jax.random.key_data(jax.random.fold_in(jax.random.key(config.train.seed), 1))
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=batch_stats,
        opt_state=_run_once(optimizer.init, params),
        rng=rng,
        skipped=jnp.zeros((), jnp.int32),
    )
    return graphdef, state


def abstract_train_state(
    config: Config, optimizer: optax.GradientTransformation | None = None, *, model_fn=None
) -> tuple[nnx.GraphDef, TrainState]:
    """(graphdef, state of jax.ShapeDtypeStruct): the shapes of ``create_train_state`` without
    computing any array (used as the restore target of a checkpoint)."""
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer
    # Pretrained weights do not change shapes: skip reading them here.
    model_config = without_pretrained(config.model)
    model_fn = model_fn or (lambda: build_model(model_config, seed=config.train.seed))
    abstract_model = nnx.eval_shape(model_fn)
    graphdef, params, batch_stats = split_model(abstract_model)
    opt_state = jax.eval_shape(optimizer.init, params)
    key_data = jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0)))
    scalar = jax.ShapeDtypeStruct((), jnp.int32)
    state = TrainState(scalar, params, batch_stats, opt_state, key_data, scalar)
    return graphdef, state

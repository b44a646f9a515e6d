"""The training state: a pytree of parameters, BatchNorm statistics, optimiser state and counters.

The model's structure (the NNX graphdef) is static and lives outside the state, in the closure of
the train step; the state holds only arrays, so it can be jitted, sharded and checkpointed.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct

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


def make_optimizer(optim_config: OptimConfig) -> optax.GradientTransformation:
    """Adam (paper: lr 1e-4, betas 0.9 / 0.999) with the schedule of ``make_schedule``, after
    clipping the global gradient norm to ``clip_grad_norm`` when that is positive.

    The schedule counts applied updates (optax's own counter), so skipped steps do not advance it.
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

"""Training: the state pytree, the pure per-shard step, Orbax checkpoints and the loop.

``hrjax.train.checkpoint`` (Orbax), ``hrjax.train.loop`` (``train``) and
``hrjax.train.distributed`` (mesh, devices, multi-host) are imported on demand.
"""

from hrjax.train.state import (
    DATA_AXIS,
    TrainState,
    abstract_train_state,
    budget_fraction,
    build_model,
    create_train_state,
    make_lr_scale,
    make_optimizer,
    make_schedule,
    merge_model,
    schedule_scale,
    split_model,
)
from hrjax.train.step import (
    example_keys,
    make_global_step,
    make_train_step,
    pmap_train_step,
    shard_train_step,
    step_key,
)

__all__ = [
    "DATA_AXIS",
    "TrainState",
    "abstract_train_state",
    "budget_fraction",
    "build_model",
    "create_train_state",
    "example_keys",
    "make_global_step",
    "make_lr_scale",
    "make_optimizer",
    "make_schedule",
    "make_train_step",
    "merge_model",
    "pmap_train_step",
    "schedule_scale",
    "shard_train_step",
    "split_model",
    "step_key",
]

"""The two train steps that ``benchmarks.bench_train_step`` compares, each importing only its
framework.

``HrjaxStep`` loads JAX and hrjax, ``TorchStep`` loads torch and ``benchmarks.torch_reference``,
both when constructed: the peak-memory worker (``benchmarks.peak_memory_worker``) measures a
process that holds one framework, as a training process would.
"""

from __future__ import annotations

import json
import os

import numpy as np

BATCH = 4
CONFIG = "paper_table3b_augmentation"  # the paper's networks; M and augmentation set per row
EXTRA_OVERRIDES_ENV = "HRJAX_BENCH_SET"


def make_batch(batch: int, height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    K = np.array([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1]], np.float32)
    return {
        "target": rng.uniform(0, 1, (batch, height, width, 3)).astype(np.float32),
        "reference": rng.uniform(0, 1, (batch, height, width, 3)).astype(np.float32),
        "K": np.broadcast_to(K, (batch, 3, 3)).copy(),
    }


def make_config(num_pose_nets: int, augment: bool, height: int, width: int, config: str = CONFIG):
    from hrjax.config import load_config

    overrides = [
        f"model.num_pose_nets={num_pose_nets}",
        f"augment.enabled={str(augment).lower()}",
        f"data.height={height}",
        f"data.width={width}",
        f"train.batch_size={BATCH}",
    ]
    # --set KEY=VALUE of the command line, through the environment so that the memory workers see it.
    overrides += json.loads(os.environ.get(EXTRA_OVERRIDES_ENV, "[]"))
    return load_config(config, overrides)


class HrjaxStep:
    """The production step on one device, state donated; ``__call__`` runs one step."""

    def __init__(self, num_pose_nets: int, augment: bool, height: int, width: int, *, donate: bool = True,
                 config: str = CONFIG):
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        from hrjax.train.distributed import replicate
        from hrjax.train.state import DATA_AXIS, create_train_state
        from hrjax.train.step import make_global_step, make_train_step

        config = make_config(num_pose_nets, augment, height, width, config)
        graphdef, state = create_train_state(config)
        mesh = jax.make_mesh((1,), (DATA_AXIS,), devices=jax.devices()[:1])
        # Placed as the train loop places it; a state on the default device would compile the
        # step a second time on the second call, when the returned (replicated) state comes in.
        self.state = replicate(jax.device_get(state), mesh)
        self.step = make_global_step(make_train_step(config, graphdef), mesh, donate=donate)
        placement = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
        self.batch = jax.device_put(make_batch(BATCH, height, width), placement)
        self.num_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(self.state.params))

    def __call__(self):
        self.state, metrics = self.step(self.state, self.batch)
        return metrics["loss"]


class TorchStep:
    """``torch_reference.TrainStep`` on the same batch; ``__call__`` runs one step."""

    def __init__(self, num_pose_nets: int, height: int, width: int):
        import torch

        from benchmarks import torch_reference

        self.step = torch_reference.TrainStep(num_pose_nets)
        batch = make_batch(BATCH, height, width)
        self.inputs = (
            torch.from_numpy(batch["target"].transpose(0, 3, 1, 2).copy()),
            torch.from_numpy(batch["reference"].transpose(0, 3, 1, 2).copy()),
            torch.from_numpy(batch["K"]),
        )
        self.num_params = self.step.num_params

    def __call__(self):
        return self.step(*self.inputs)

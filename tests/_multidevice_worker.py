"""Runs the per-shard train step on 1, 2 and 4 fake CPU devices; writes the results to an .npz.

Run by tests/test_multidevice.py in a subprocess, because the number of fake CPU devices must be
fixed before JAX initialises:

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/_multidevice_worker.py OUT.npz MODE

Every run starts from the same model, takes the same global batches (global batch 4) and
records losses, parameters, BatchNorm statistics and optimiser state after NUM_STEPS steps.
MODE "tiny": conv + BatchNorm stand-in with ``tiny_loss`` (random per-example weights from
``example_keys``); runs
  "sm{1,2,4}_sgd"   jax.jit(jax.shard_map(step)) on 1, 2, 4 devices, optax.sgd;
  "sm{1,4}_adam"    the same with the production Adam;
  "pmap4_sgd"       jax.pmap of the same per-shard body on 4 devices;
  "sm4_sgd_nosync"  4 devices, per-device BatchNorm statistics (a control that must differ);
  "traces"          how often the per-shard body was traced for NUM_STEPS steps on 4 devices.
MODE "objective": the HRModel (width 1/16, 2 PoseNets, 32x64, 2 scales) with
hrjax.objective.total_loss, augmentation off (its poses are drawn per shard), "sm{1,2}_sgd", in
float64: in float32 the two runs differ by reduction order alone by up to the float32
comparison's tolerance.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax

jax.config.update("jax_disable_most_optimizations", True)  # compile time dominates here

import numpy as np  # noqa: E402
import optax  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _train_fixtures import TinyNet, tiny_loss  # noqa: E402

from hrjax.config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig  # noqa: E402
from hrjax.train.state import build_model, create_train_state, make_optimizer  # noqa: E402
from hrjax.train.step import make_train_step, pmap_train_step, shard_train_step  # noqa: E402

NUM_STEPS = 2
BATCH = 4


def make_batches(height: int, width: int, seed: int = 0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    K = np.array([[0.6 * width, 0, width / 2], [0, 0.6 * width, height / 2], [0, 0, 1]], dtype)
    for _ in range(NUM_STEPS):
        yield {
            "target": rng.uniform(0, 1, (BATCH, height, width, 3)).astype(dtype),
            "reference": rng.uniform(0, 1, (BATCH, height, width, 3)).astype(dtype),
            "K": np.broadcast_to(K, (BATCH, 3, 3)).copy(),
        }


def flat(tree) -> np.ndarray:
    leaves = [np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(tree)]
    return np.concatenate(leaves) if leaves else np.zeros(0)


@dataclasses.dataclass
class Setup:
    config: Config
    loss_fn: object
    model_fn: object
    height: int
    width: int
    dtype: type = np.float32  # of the parameters, statistics, optimiser state and images


def cast_state(state, dtype):
    def cast(x):
        return x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x

    return jax.tree.map(cast, state)


def run_shard_map(setup: Setup, optimizer, num_devices, record, name, counter=None):
    mesh = Mesh(np.array(jax.devices()[:num_devices]), ("data",))
    graphdef, state = create_train_state(setup.config, optimizer, model=setup.model_fn(setup.config))
    state = cast_state(state, setup.dtype)
    body = make_train_step(setup.config, graphdef, loss_fn=setup.loss_fn, optimizer=optimizer)
    if counter is not None:
        inner = body

        def body(state, batch, key):
            counter.append(1)  # Python runs here once per trace, never when executing
            return inner(state, batch, key)

    step = shard_train_step(body, mesh)
    state = jax.device_put(state, NamedSharding(mesh, P()))
    key = jax.device_put(jax.random.key_data(jax.random.key(7)), NamedSharding(mesh, P()))
    losses = []
    for batch in make_batches(setup.height, setup.width, dtype=setup.dtype):
        state, metrics = step(state, jax.device_put(batch, NamedSharding(mesh, P("data"))), key)
        losses.append(float(metrics["loss"]))
    record[f"{name}_loss"] = np.array(losses)
    record[f"{name}_params"] = flat(state.params)
    record[f"{name}_stats"] = flat(state.batch_stats)
    record[f"{name}_opt"] = flat(state.opt_state)
    record[f"{name}_param_dtype"] = np.array(str(jax.tree.leaves(state.params)[0].dtype))


def run_pmap(setup: Setup, optimizer, num_devices, record, name):
    graphdef, state = create_train_state(setup.config, optimizer, model=setup.model_fn(setup.config))
    step = pmap_train_step(make_train_step(setup.config, graphdef, loss_fn=setup.loss_fn, optimizer=optimizer))
    key = jax.random.key_data(jax.random.key(7))
    losses, spread = [], 0.0
    for batch in make_batches(setup.height, setup.width):
        local = jax.tree.map(lambda x: x.reshape(num_devices, -1, *x.shape[1:]), batch)
        stacked, metrics = step(state, local, key)
        spread = max([spread] + [float(np.ptp(np.asarray(x), axis=0).max(initial=0.0))
                                 for x in jax.tree.leaves(stacked)])
        state = jax.tree.map(lambda x: x[0], stacked)
        losses.append(float(metrics["loss"][0]))
    record[f"{name}_device_spread"] = np.array(spread)  # rows of the device axis must agree
    record[f"{name}_loss"] = np.array(losses)
    record[f"{name}_params"] = flat(state.params)
    record[f"{name}_stats"] = flat(state.batch_stats)
    record[f"{name}_opt"] = flat(state.opt_state)


def with_model(config: Config, **fields) -> Config:
    return dataclasses.replace(config, model=dataclasses.replace(config.model, **fields))


def main(out_path: str, mode: str) -> None:
    assert len(jax.devices()) >= 4, f"expected 4 fake devices, got {jax.devices()}"
    record: dict[str, np.ndarray] = {}
    sgd = optax.sgd(0.05)
    if mode == "tiny":
        config = Config(train=TrainConfig(batch_size=BATCH))
        setup = Setup(config, tiny_loss,
                      lambda c: TinyNet(axis_name="data" if c.model.sync_batchnorm else None), 8, 8)
        for n in (1, 2, 4):
            run_shard_map(setup, sgd, n, record, f"sm{n}_sgd")
        adam = make_optimizer(config.optim)
        for n in (1, 4):
            run_shard_map(setup, adam, n, record, f"sm{n}_adam")
        run_pmap(setup, sgd, 4, record, "pmap4_sgd")
        nosync = dataclasses.replace(setup, config=with_model(config, sync_batchnorm=False))
        run_shard_map(nosync, sgd, 4, record, "sm4_sgd_nosync")
        counter: list[int] = []
        run_shard_map(setup, sgd, 4, {}, "traced", counter=counter)
        record["traces"] = np.array(len(counter))
    else:
        config = Config(
            model=ModelConfig(width=1 / 16, num_pose_nets=2),
            # Two scales take the coarse-scale upsampling path at half the compile of four.
            loss=LossConfig(num_scales=2),
            data=DataConfig(height=32, width=64),
            train=TrainConfig(batch_size=BATCH),
        )
        assert mode == "objective", mode
        from hrjax.objective import total_loss

        config = dataclasses.replace(config, augment=dataclasses.replace(config.augment, enabled=False))

        def loss_fn(model, batch, key, step):
            return total_loss(model, batch, config, key, step)

        jax.config.update("jax_enable_x64", True)
        setup = Setup(config, loss_fn, lambda c: build_model(c.model), 32, 64, np.float64)
        for n in (1, 2):
            run_shard_map(setup, sgd, n, record, f"sm{n}_sgd")
    np.savez(out_path, **record)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

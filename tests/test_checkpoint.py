"""Orbax checkpoints: round trip, keep K, structure mismatch, bit-identical resume, save at exit."""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np
import pytest
from flax import nnx

from _train_fixtures import RandomPairs, TinyNet, tiny_loss
from hrjax.config import Config, DataConfig, ModelConfig, TrainConfig
from hrjax.errors import HrjaxError
from hrjax.train.checkpoint import Checkpointer, flatten_state, unflatten_state
from hrjax.train.loop import train
from hrjax.train.state import abstract_train_state, create_train_state


BATCH = 4


def tiny_config(num_steps: int, **train_fields) -> Config:
    fields = dict(batch_size=BATCH, num_steps=num_steps, log_every=1, checkpoint_every=1000, keep_checkpoints=3)
    fields.update(train_fields)
    return Config(train=TrainConfig(**fields))


def synthetic_config(num_steps: int) -> Config:
    """The real data path: a 1-sequence synthetic world (5 pairs, so batches straddle epochs)."""
    data = DataConfig(dataset="synthetic", height=32, width=64, synthetic_sequences=1, synthetic_frames=6)
    return dataclasses.replace(tiny_config(num_steps), data=data)


def run(config, workdir, source=None, **kwargs):
    return train(config, workdir, loss_fn=tiny_loss, model_fn=TinyNet, source=source, progress=False, **kwargs)


def leaves(state) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in flatten_state(jax.device_get(state)).items()}


def assert_bit_identical(a, b):
    la, lb = leaves(a), leaves(b)
    assert la.keys() == lb.keys()
    different = [k for k in la if not np.array_equal(la[k], lb[k])]
    assert not different, f"{len(different)} arrays differ, e.g. {different[:3]}"


def perturbed_state(seed: int):
    """A state whose every leaf (params, statistics, Adam moments, counters) is non-trivial."""
    graphdef, state = create_train_state(tiny_config(1), model=TinyNet())
    rng = np.random.default_rng(seed)
    state = jax.tree.map(lambda x: x + rng.integers(1, 5, np.shape(x)).astype(x.dtype), state)
    return graphdef, state


def test_flatten_names_and_inverse():
    _, state = perturbed_state(0)
    flat = flatten_state(state)
    assert "params.conv.kernel.value" in flat and "batch_stats.bn.mean.value" in flat
    assert any(k.startswith("opt_state.0.mu.") for k in flat)
    assert {"step", "rng", "skipped"} <= set(flat)
    assert_bit_identical(unflatten_state(state, flat), state)


def test_round_trip_is_bit_identical(tmp_path):
    config = tiny_config(1)
    _, state = perturbed_state(1)
    with Checkpointer(tmp_path, keep=2) as checkpointer:
        assert checkpointer.latest_step() is None
        assert checkpointer.save(state, data_position=17, config=config)
        assert not checkpointer.save(state, data_position=17, config=config)  # same step: no-op
    step = int(state.step)
    assert (tmp_path / "checkpoints" / str(step)).is_dir()
    _, template = abstract_train_state(config, model_fn=TinyNet)
    with Checkpointer(tmp_path, keep=2) as checkpointer:
        restored, meta = checkpointer.restore(template, config)
    assert meta["data_position"] == 17 and meta["step"] == step
    assert meta["config"]["train"]["batch_size"] == BATCH
    assert_bit_identical(restored, state)


def test_keeps_the_newest_k(tmp_path):
    config = tiny_config(1)
    _, state = perturbed_state(2)
    with Checkpointer(tmp_path, keep=2) as checkpointer:
        for step in (1, 2, 3, 4, 5):
            checkpointer.save(state.replace(step=np.asarray(step, np.int32)), data_position=step, config=config)
        checkpointer.wait()
        assert checkpointer.all_steps() == [4, 5]
        assert checkpointer.latest_step() == 5
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["4", "5"]


@pytest.mark.integration  # builds HRModels eagerly
def test_mismatched_model_is_a_clear_error(tmp_path):
    from hrjax.train.state import build_model

    small = Config(model=ModelConfig(width=1 / 32, num_pose_nets=2))
    bigger = dataclasses.replace(small, model=dataclasses.replace(small.model, num_pose_nets=3))
    _, state = create_train_state(small, model=build_model(small.model))
    with Checkpointer(tmp_path, keep=1) as checkpointer:
        checkpointer.save(state, data_position=0, config=small)
    _, template = abstract_train_state(bigger)
    with Checkpointer(tmp_path, keep=1) as checkpointer:
        with pytest.raises(HrjaxError) as info:
            checkpointer.restore(template, bigger)
    message = str(info.value)
    assert str(tmp_path) in message
    assert "model.num_pose_nets is 2 in the checkpoint, 3 in the config" in message
    assert "arrays missing (e.g. " in message and "pose_nets.2." in message
    assert "\n" not in message

    # The same checkpoint as a model for prediction: the stored config, the stored weights.
    from hrjax.models import HRModel
    from hrjax.train.checkpoint import load_model

    model, config, step = load_model(tmp_path)
    assert isinstance(model, HRModel) and config == small and step == 0
    assert len(model.pose_nets) == 2
    restored = jax.tree.leaves(nnx.state(model, nnx.Param))
    assert all(np.array_equal(a, b) for a, b in zip(restored, jax.tree.leaves(state.params), strict=True))
    disparities = model.depth_net(np.zeros((1, 64, 64, 3), np.float32))  # eval mode, no mesh needed
    assert disparities[0].shape == (1, 64, 64)
    with pytest.raises(HrjaxError, match="no checkpoints"):
        load_model(tmp_path / "elsewhere")


def test_foreign_checkpoint_is_a_clear_error(tmp_path):
    import orbax.checkpoint as ocp

    manager = ocp.CheckpointManager(tmp_path / "checkpoints")
    manager.save(3, args=ocp.args.Composite(meta=ocp.args.JsonSave({"something": "else"})))
    manager.wait_until_finished()
    manager.close()
    _, template = abstract_train_state(tiny_config(1), model_fn=TinyNet)
    with Checkpointer(tmp_path, keep=1) as checkpointer:
        with pytest.raises(HrjaxError, match="checkpoint 3 is not an hrjax checkpoint"):
            checkpointer.restore(template, tiny_config(1))


def test_train_resume_is_bit_identical(tmp_path):
    """2k steps straight == k steps, a fresh start from the checkpoint, k more steps; through
    the real data path (synthetic world rendered into the work directory, BatchIterator)."""
    k = 3
    straight = run(synthetic_config(2 * k), tmp_path / "straight")
    assert (tmp_path / "straight" / "synthetic" / "sequences" / "00").is_dir()
    first = run(synthetic_config(k), tmp_path / "resumed")
    assert first.resumed_from is None and first.step == k
    second = run(synthetic_config(2 * k), tmp_path / "resumed")
    assert second.resumed_from == k and second.step == 2 * k
    assert_bit_identical(second.state, straight.state)
    # metrics.jsonl: one line per step, continued (not restarted) by the resumed run
    lines = [json.loads(line) for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == list(range(1, 2 * k + 1))
    straight_lines = (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(s)["loss"] for s in straight_lines] == [line["loss"] for line in lines]
    assert {"step", "loss", "mse", "grad_norm", "steps_per_sec", "skipped", "data/wait_ms"} <= set(lines[-1])
    assert all(line["data/wait_ms"] >= 0.0 for line in lines)


class SlowPairs(RandomPairs):
    """A loader that cannot keep up: every example takes at least 0.2 s."""

    def load(self, index: int, flip: bool = False):
        time.sleep(0.2)
        return super().load(index, flip)


def test_a_slow_loader_shows_as_data_wait(tmp_path):
    """With one thread, a batch of 4 takes at least 0.8 s to load, far more than the tiny step:
    the loop waits for the loader, and metrics.jsonl says so."""
    config = tiny_config(8)
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, num_threads=1))
    run(config, tmp_path, SlowPairs())
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    # The two batches prefetched during compilation may be ready; from step 4 on every step
    # waits for a batch that the single thread is still loading. Step 8 fetches none.
    waits = [line["data/wait_ms"] for line in lines[3:7]]
    assert min(waits) > 300.0, waits


def test_checkpoints_every_n_and_at_exit(tmp_path):
    result = run(tiny_config(7, checkpoint_every=3, keep_checkpoints=5), tmp_path, RandomPairs())
    assert result.step == 7
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir()) == [3, 6, 7]
    assert json.loads((tmp_path / "config.json").read_text())["train"]["num_steps"] == 7


@pytest.mark.parametrize("exception", [KeyboardInterrupt, RuntimeError])
def test_nothing_lost_on_interrupt_or_crash(tmp_path, exception):
    """The data fails while batch 4 is loaded: steps 1-4 are done and saved at exit; a resume
    then finishes with the parameters of an uninterrupted run."""
    from hrjax.data.pipeline import BatchIterator

    crash_position = 4
    config = tiny_config(8, checkpoint_every=1000)
    poisoned = {index for index, _ in BatchIterator(RandomPairs(), BATCH, seed=0).examples(crash_position)}
    with pytest.raises(exception, match="poisoned"):
        run(config, tmp_path / "run", source=RandomPairs(poison=poisoned, exception=exception))
    with Checkpointer(tmp_path / "run", keep=1) as checkpointer:
        assert checkpointer.all_steps() == [crash_position]
        assert checkpointer.read_meta()["data_position"] == crash_position
    resumed = run(config, tmp_path / "run", RandomPairs())
    assert resumed.resumed_from == crash_position
    straight = run(config, tmp_path / "straight", RandomPairs())
    assert_bit_identical(resumed.state, straight.state)


def test_a_run_that_completes_no_step_leaves_no_checkpoint(tmp_path):
    """A failure before the first step (here: the first batch) must not pin the work directory
    to this model: the start state is reproducible from the seed."""
    from hrjax.data.pipeline import BatchIterator

    poisoned = {index for index, _ in BatchIterator(RandomPairs(), BATCH, seed=0).examples(0)}
    with pytest.raises(RuntimeError, match="poisoned"):
        run(tiny_config(3), tmp_path, RandomPairs(poison=poisoned))
    with Checkpointer(tmp_path, keep=1) as checkpointer:
        assert checkpointer.all_steps() == []

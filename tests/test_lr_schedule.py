"""The learning-rate schedule over the run's budget (optim.schedule): its values against the
closed form, the budget fraction of steps and time, the step's lr_scale (1.0 is today's step bit
for bit), the logged rate, the time budget driving it, and a bit-identical resume."""

from __future__ import annotations

import dataclasses
import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec as P

from _train_fixtures import RandomPairs, TinyNet, compiled_programs, tiny_loss
from hrjax.config import Config, OptimConfig, TrainConfig
from hrjax.train.checkpoint import flatten_state
from hrjax.train.loop import TrainClock, budget_time_fraction, train
from hrjax.train.state import budget_fraction, create_train_state, make_lr_scale, schedule_scale
from hrjax.train.step import make_global_step, make_train_step, shard_train_step

BATCH = 4
KEY = jax.random.key_data(jax.random.key(3))
PS = np.array([-0.5, 0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0, 1.5], np.float32)


def reference_scale(schedule: str, final: float, p: np.ndarray) -> np.ndarray:
    p = np.clip(p.astype(np.float64), 0.0, 1.0)
    if schedule == "cosine":
        return final + (1 - final) * 0.5 * (1 + np.cos(np.pi * p))
    if schedule == "linear":
        return 1 - (1 - final) * p
    return np.ones_like(p)


@pytest.mark.parametrize("schedule", ["constant", "cosine", "linear"])
@pytest.mark.parametrize("final", [0.0, 0.1])
def test_schedule_scale_is_the_closed_form_clipped(schedule, final):
    optim = OptimConfig(schedule=schedule, final_fraction=final)
    got = jax.jit(lambda p: schedule_scale(optim, p))(PS)
    assert got.dtype == jnp.float32 and got.shape == PS.shape
    np.testing.assert_allclose(np.asarray(got), reference_scale(schedule, final, PS), rtol=1e-6, atol=1e-7)
    if schedule != "constant":  # from the full rate at p = 0 to final_fraction at p = 1
        assert float(got[1]) == 1.0 and float(got[7]) == pytest.approx(final, abs=1e-7)


@pytest.mark.parametrize("schedule", ["constant", "cosine", "linear"])
def test_decay_start_holds_the_full_rate_then_runs_the_schedule_over_the_rest(schedule):
    start, final = 0.75, 0.1
    optim = OptimConfig(schedule=schedule, final_fraction=final, decay_start=start)
    got = np.asarray(jax.jit(lambda p: schedule_scale(optim, p))(PS))
    # the closed form on the remapped fraction, computed here in float64
    remapped = np.clip((np.clip(PS.astype(np.float64), 0, 1) - start) / (1 - start), 0, 1)
    np.testing.assert_allclose(got, reference_scale(schedule, final, remapped), rtol=1e-6, atol=1e-7)
    before = np.clip(PS, 0, 1) <= start
    assert np.all(got[before] == 1.0)
    if schedule != "constant":
        assert np.all(got[~before] < 1.0) and float(got[7]) == pytest.approx(final, abs=1e-7)
        # p = 0.9 is 60 % of the way through the decay, not 90 %
        assert float(got[6]) != pytest.approx(float(reference_scale(schedule, final, PS[6:7])[0]), abs=1e-3)


def test_schedule_scale_rejects_an_unknown_schedule():
    with pytest.raises(ValueError, match="'step'"):
        schedule_scale(dataclasses.replace(OptimConfig(), schedule="step"), 0.5)


@pytest.mark.parametrize("updates, num_steps, time_fraction, expected", [
    (0, 100, 0.0, 0.0),
    (25, 100, 0.0, 0.25),
    (25, 100, 0.5, 0.5),  # the time budget runs out first
    (75, 100, 0.5, 0.75),  # the step budget runs out first
    (150, 100, 0.0, 1.0),
    (10, 100, 1.7, 1.0),
    (10, 100, -1.0, 0.1),
    (0, 0, 0.0, 0.0),  # no steps to run
])
def test_budget_fraction_is_the_larger_part_clipped(updates, num_steps, time_fraction, expected):
    fraction = jax.jit(lambda u, t: budget_fraction(u, num_steps, t))(jnp.int32(updates), np.float32(time_fraction))
    assert fraction.dtype == jnp.float32
    assert float(fraction) == pytest.approx(expected, abs=1e-7)


def test_budget_time_fraction_of_the_host():
    assert budget_time_fraction(30.0, None) == 0.0
    assert budget_time_fraction(15.0, 60.0) == np.float32(0.25)
    assert budget_time_fraction(90.0, 60.0) == 1.0 and budget_time_fraction(-1.0, 60.0) == 0.0
    assert isinstance(budget_time_fraction(15.0, 60.0), np.float32)


def cosine_config(num_steps: int = 100, schedule: str = "cosine", **optim) -> Config:
    return Config(optim=OptimConfig(schedule=schedule, **optim),
                  train=TrainConfig(batch_size=BATCH, num_steps=num_steps, log_every=1, checkpoint_every=1000))


def test_lr_scale_counts_the_updates_applied_not_the_steps():
    """p's step part is step - skipped (optax's counter): 60 steps with 10 skipped are p = 0.5."""
    assert make_lr_scale(cosine_config(schedule="constant")) is None
    lr_scale = make_lr_scale(cosine_config(100))
    _, state = create_train_state(cosine_config(100), model=TinyNet())
    state = state.replace(step=jnp.int32(60), skipped=jnp.int32(10))
    scale = jax.jit(lr_scale)
    assert float(scale(state, np.float32(0.0))) == pytest.approx(0.5, abs=1e-6)
    assert float(scale(state, np.float32(1.0))) == pytest.approx(0.0, abs=1e-7)  # the time part wins


def batch_of(seed: int) -> dict[str, np.ndarray]:
    examples = [RandomPairs().load(seed * BATCH + i) for i in range(BATCH)]
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def mesh1():
    from jax.sharding import Mesh

    return Mesh(np.array(jax.devices()[:1]), ("data",))


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_lr_scale_one_is_todays_step_bit_for_bit_and_scales_the_update():
    config = Config()
    graphdef, state0 = create_train_state(config, model=TinyNet())
    step = shard_train_step(make_train_step(config, graphdef, loss_fn=tiny_loss), mesh1())
    plain, one = state0, state0
    for i in range(3):
        plain, plain_metrics = step(plain, batch_of(i), KEY)
        one, one_metrics = step(one, batch_of(i), KEY, np.float32(1.0))
        assert float(one_metrics["train/learning_rate"]) == float(plain_metrics["train/learning_rate"]) == \
            np.float32(config.optim.learning_rate)
    for name in ("params", "batch_stats", "opt_state"):
        assert_trees_equal(getattr(one, name), getattr(plain, name))
    # Adam's update is linear in its rate: lr_scale 0.25 moves every parameter a quarter as far
    # and leaves the moments as they are.
    full, _ = step(state0, batch_of(0), KEY)
    quarter, metrics = step(state0, batch_of(0), KEY, np.float32(0.25))
    assert float(metrics["train/learning_rate"]) == pytest.approx(0.25 * config.optim.learning_rate, rel=1e-6)
    assert_trees_equal(quarter.opt_state, full.opt_state)
    for p0, p1, pq in zip(*(jax.tree.leaves(s.params) for s in (state0, full, quarter)), strict=True):
        p0, p1, pq = (np.asarray(x, np.float64) for x in (p0, p1, pq))
        rounding = 2 * np.spacing(np.abs(p0).astype(np.float32)).max()  # of the float32 parameters
        np.testing.assert_allclose(pq - p0, 0.25 * (p1 - p0), rtol=0, atol=rounding)


def test_the_global_step_of_a_constant_schedule_is_todays_bit_for_bit():
    """make_lr_scale's None (constant) and a scale of exactly 1.0 give the same states."""
    config = Config()
    graphdef, state = create_train_state(config, model=TinyNet())
    body = make_train_step(config, graphdef, loss_fn=tiny_loss)
    mesh = mesh1()
    plain = make_global_step(body, mesh, lr_scale=make_lr_scale(config))
    ones = make_global_step(body, mesh, lr_scale=lambda state, time_fraction: jnp.ones((), jnp.float32))
    a = b = jax.device_put(state, NamedSharding(mesh, P()))
    for i in range(3):
        batch = jax.device_put(batch_of(i), NamedSharding(mesh, P("data")))
        a, _ = plain(a, batch, np.float32(0.3))
        b, _ = ones(b, batch, np.float32(0.3))
    assert_trees_equal(a, b)


def logged(workdir) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def run(config, workdir, source=None, **kwargs):
    return train(config, workdir, loss_fn=tiny_loss, model_fn=TinyNet, source=source or RandomPairs(),
                 progress=False, **kwargs)


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
def test_the_logged_rate_follows_the_schedule_over_the_steps_with_warmup(tmp_path, schedule):
    config = cosine_config(5, schedule, learning_rate=1e-3, warmup_steps=2, final_fraction=0.1)
    run(config, tmp_path)
    rates = [line["train/learning_rate"] for line in logged(tmp_path)]
    updates = np.arange(5)  # the rate of step k + 1 is that of update k
    warmup = np.minimum(updates / 2, 1.0)
    expected = 1e-3 * warmup * reference_scale(schedule, 0.1, updates / 5)
    np.testing.assert_allclose(rates, expected, rtol=1e-6, atol=1e-12)


def test_a_constant_rate_is_logged_as_the_config_gives_it(tmp_path):
    run(cosine_config(3, "constant", learning_rate=5e-4), tmp_path)
    assert [line["train/learning_rate"] for line in logged(tmp_path)] == [float(np.float32(5e-4))] * 3


def test_the_time_budget_drives_the_rate(tmp_path):
    """A run of a million steps on a 40 s budget: the time part of p anneals the rate. The clock
    moves 1 s at every reading, so p grows from step to step by the loop's readings per step."""
    ticks = itertools.count()
    config = cosine_config(1_000_000)
    with compiled_programs() as compiled:
        result = run(config, tmp_path, max_seconds=40.0, clock=TrainClock(now=lambda: float(next(ticks))))
    assert 5 < result.step < 40  # stopped by the budget
    assert sum("global_step" in str(name) for name in compiled) == 1, compiled  # a new fraction is no new program
    rates = np.array([line["train/learning_rate"] for line in logged(tmp_path)]) / config.optim.learning_rate
    assert np.all(np.diff(rates) < 0)
    assert rates[0] > 0.9  # a few readings into the budget
    # the last step starts within a step's readings of the end: p >= 1 - 10 / 40
    assert rates[-1] < reference_scale("cosine", 0.0, np.array(0.75))


def arrays(state) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in flatten_state(jax.device_get(state)).items()}


def test_an_interrupted_scheduled_run_resumes_bit_identically(tmp_path):
    """The data fails while batch 4 is loaded; the resume ends with the state of a straight run
    of the same budget, and logs the same rates."""
    from hrjax.data.pipeline import BatchIterator

    config = cosine_config(7, final_fraction=0.05)
    poisoned = {index for index, _ in BatchIterator(RandomPairs(), BATCH, seed=0).examples(4)}
    with pytest.raises(KeyboardInterrupt):
        run(config, tmp_path / "run", RandomPairs(poison=poisoned, exception=KeyboardInterrupt))
    resumed = run(config, tmp_path / "run")
    assert resumed.resumed_from == 4 and resumed.step == 7
    straight = run(config, tmp_path / "straight")
    a, b = arrays(resumed.state), arrays(straight.state)
    assert a.keys() == b.keys() and not [k for k in a if not np.array_equal(a[k], b[k])]
    # (step 4's line is lost with the crash: it was due after the batch that failed)
    resumed_rates, straight_rates = ({line["step"]: line["train/learning_rate"] for line in logged(tmp_path / name)}
                                     for name in ("run", "straight"))
    assert len(straight_rates) == 7 and resumed_rates == {s: straight_rates[s] for s in resumed_rates}
    assert {5, 6, 7} <= set(resumed_rates)

"""The per-shard train step on one device: the update against an NNX + optax reference,
non-finite losses and gradients, the optimiser and its schedule, one compilation."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from _train_fixtures import RandomPairs, TinyNet, compiled_programs, tiny_loss
from hrjax.config import Config, OptimConfig
from hrjax.train.state import create_train_state, make_optimizer, make_schedule
from hrjax.train.step import make_global_step, make_train_step, shard_train_step, step_key


CONFIG = Config()
KEY = jax.random.key_data(jax.random.key(3))


def batch_of(seed: int, size: int = 4) -> dict[str, np.ndarray]:
    examples = [RandomPairs().load(seed * size + i) for i in range(size)]
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def mesh1() -> Mesh:
    return Mesh(np.array(jax.devices()[:1]), ("data",))


def sharded_step(loss_fn=tiny_loss, optimizer=None, config=CONFIG):
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer
    graphdef, state = create_train_state(config, optimizer, model=TinyNet())
    step = shard_train_step(make_train_step(config, graphdef, loss_fn=loss_fn, optimizer=optimizer), mesh1())
    return step, state


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_update_matches_nnx_and_optax_reference():
    """Two steps of the functional step == NNX's stateful value_and_grad + optax.adam(1e-4)."""
    step, state = sharded_step()
    reference = TinyNet(axis_name=None)  # same seed, no mesh axis
    reference.train()
    adam = optax.adam(1e-4, b1=0.9, b2=0.999)
    opt_state = adam.init(nnx.state(reference, nnx.Param))

    @nnx.jit  # one program instead of every op compiled on its own; the model is updated in place
    def reference_step(model, opt_state, batch, step):
        def loss(model):
            return tiny_loss(model, batch, jax.random.wrap_key_data(KEY), step)

        (ref_loss, terms), grads = nnx.value_and_grad(loss, has_aux=True)(model)
        params = nnx.state(model, nnx.Param)
        updates, opt_state = adam.update(nnx.state(grads, nnx.Param), opt_state, params)
        nnx.update(model, optax.apply_updates(params, updates))
        return ref_loss, terms, opt_state

    for i in range(2):
        batch = batch_of(i)
        state, metrics = step(state, batch, KEY)
        ref_batch = dict(batch, example_index=jnp.arange(4))  # the global example indices
        ref_loss, terms, opt_state = reference_step(reference, opt_state, ref_batch, i)
        np.testing.assert_allclose(metrics["loss"], ref_loss, rtol=1e-6)
        np.testing.assert_allclose(metrics["mse"], terms["mse"], rtol=1e-6)
    for ours, theirs in ((state.params, nnx.state(reference, nnx.Param)),
                         (state.batch_stats, nnx.state(reference, nnx.BatchStat))):
        for x, y in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert int(state.step) == 2 and int(state.skipped) == 0
    # the BatchNorm running mean moved away from its zero init: statistics are updated
    assert np.abs(np.asarray(jax.tree.leaves(state.batch_stats)[0])).max() > 1e-3


def nan_when_flagged(model, batch, key, step):
    """tiny_loss, but NaN when the batch's first pixel is negative (a poisoned batch)."""
    loss, terms = tiny_loss(model, batch, key, step)
    poisoned = batch["target"][0, 0, 0, 0] < 0
    return jnp.where(poisoned, jnp.nan, loss), terms


def infinite_gradient_when_flagged(model, batch, key, step):
    """A finite loss whose gradient is not: d sqrt(u) / du at u = 0."""
    loss, terms = tiny_loss(model, batch, key, step)
    poisoned = batch["target"][0, 0, 0, 0] < 0
    u = jnp.where(poisoned, 0.0, 1.0) * model.scale
    return loss + jnp.sqrt(u), terms


@pytest.mark.parametrize("loss_fn, finite_loss", [(nan_when_flagged, False),
                                                   (infinite_gradient_when_flagged, True)])
def test_nonfinite_update_is_skipped(loss_fn, finite_loss):
    step, state0 = sharded_step(loss_fn)
    clean, poisoned = batch_of(0), batch_of(1)
    poisoned["target"][0, 0, 0, 0] = -1.0
    state1, metrics = step(state0, poisoned, KEY)
    assert float(metrics["nonfinite"]) == 1.0 and int(metrics["skipped"]) == 1
    assert np.isfinite(float(metrics["loss"])) == finite_loss
    if finite_loss:
        assert not np.isfinite(float(metrics["grad_norm"]))
    # parameters, statistics and optimiser state untouched; the step counter moves on
    for name in ("params", "batch_stats", "opt_state"):
        assert_trees_equal(getattr(state1, name), getattr(state0, name))
    assert int(state1.step) == 1 and int(state1.skipped) == 1
    # the next finite batch gives the update a clean run would have made from state0
    state2, metrics2 = step(state1, clean, KEY)
    expected, _ = step(state0, clean, KEY)
    assert float(metrics2["nonfinite"]) == 0.0 and int(metrics2["skipped"]) == 1
    assert np.isfinite(float(metrics2["loss"]))
    for name in ("params", "batch_stats", "opt_state"):
        assert_trees_equal(getattr(state2, name), getattr(expected, name))


def test_optimizer_is_adam_with_the_config_betas():
    params = {"w": jnp.array([0.3, -1.2, 2.0])}
    grads = [{"w": jnp.array([0.5, -0.1, 2.0])}, {"w": jnp.array([-0.2, 0.4, 1.0])}]
    config = OptimConfig(learning_rate=1e-3, b1=0.8, b2=0.99)
    ours, theirs = make_optimizer(config), optax.adam(1e-3, b1=0.8, b2=0.99)
    a, b = ours.init(params), theirs.init(params)
    for g in grads:
        ua, a = ours.update(g, a, params)
        ub, b = theirs.update(g, b, params)
        np.testing.assert_allclose(ua["w"], ub["w"], rtol=1e-6)
    defaults = OptimConfig()
    assert (defaults.learning_rate, defaults.b1, defaults.b2) == (1e-4, 0.9, 0.999)


def test_step_decay_schedule():
    constant = make_schedule(OptimConfig(learning_rate=1e-4))
    assert [float(constant(n)) for n in (0, 10, 10_000)] == pytest.approx([1e-4] * 3)
    decayed = make_schedule(OptimConfig(learning_rate=1e-4, decay_steps=3, decay_factor=0.5))
    got = [float(decayed(n)) for n in range(8)]
    assert got == pytest.approx([1e-4] * 3 + [5e-5] * 3 + [2.5e-5] * 2, rel=1e-6)


def test_warmup_ramps_linearly_before_the_schedule():
    warm = make_schedule(OptimConfig(learning_rate=1e-4, warmup_steps=4))
    assert [float(warm(n)) for n in (0, 1, 2, 4, 100)] == pytest.approx([0.0, 2.5e-5, 5e-5, 1e-4, 1e-4], rel=1e-6)
    both = make_schedule(OptimConfig(learning_rate=1e-4, warmup_steps=2, decay_steps=3, decay_factor=0.5))
    assert [float(both(n)) for n in (1, 2, 4, 5)] == pytest.approx([5e-5, 1e-4, 1e-4, 5e-5], rel=1e-6)


def test_gradient_clipping_scales_large_gradients_before_adam():
    """clip_grad_norm = c: Adam sees g * min(1, c / |g|) (the global norm over all leaves)."""
    params = {"a": jnp.array([0.3, -1.2]), "b": jnp.array([2.0])}
    grads = [{"a": jnp.array([30.0, -40.0]), "b": jnp.array([0.0])},
             {"a": jnp.array([0.1, 0.2]), "b": jnp.array([0.2])}]
    ours = make_optimizer(OptimConfig(learning_rate=1e-3, clip_grad_norm=5.0))
    plain = optax.adam(1e-3)
    a, b = ours.init(params), plain.init(params)
    for g in grads:
        norm = float(np.sqrt(sum(np.sum(np.square(x)) for x in jax.tree.leaves(g))))
        clipped = jax.tree.map(lambda x: x * min(1.0, 5.0 / norm), g)
        ua, a = ours.update(g, a, params)
        ub, b = plain.update(clipped, b, params)
        for k in params:
            np.testing.assert_allclose(ua[k], ub[k], rtol=1e-6)


def explicit_mesh1() -> Mesh:
    """``jax.make_mesh``'s kind of mesh: axes typed Explicit (``Mesh``'s default is Auto)."""
    return jax.make_mesh((1,), ("data",), axis_types=(jax.sharding.AxisType.Explicit,),
                         devices=jax.devices()[:1])


@pytest.mark.parametrize("make_mesh", [mesh1, explicit_mesh1])
def test_global_step_compiles_once_and_draws_a_key_per_step(make_mesh):
    traces = []
    graphdef, state = create_train_state(CONFIG, model=TinyNet())
    body = make_train_step(CONFIG, graphdef, loss_fn=tiny_loss)

    def counted(state, batch, key):
        traces.append(1)
        return body(state, batch, key)

    compiles = []

    def on_event(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    mesh = make_mesh()
    global_step = make_global_step(counted, mesh)
    state = jax.device_put(state, NamedSharding(mesh, P()))
    batches = [jax.device_put(batch_of(i), NamedSharding(mesh, P("data"))) for i in range(3)]
    seen = set()
    for batch in batches:
        seen.add(tuple(np.asarray(jax.random.key_data(step_key(state))).tolist()))
        jax.monitoring.register_event_duration_secs_listener(on_event)
        try:
            state, metrics = jax.block_until_ready(global_step(state, batch))
        finally:
            jax.monitoring.unregister_event_duration_listener(on_event)
    # One trace is not enough: a returned state sharded unlike the one passed in traces once
    # but compiles again on the second step.
    assert len(traces) == 1 and int(state.step) == 3
    assert len(compiles) == 1
    assert len(seen) == 3  # fold_in(base key, step): a new key every step


def test_train_loop_compiles_the_step_once_before_the_first_step(tmp_path):
    """The loop compiles ahead (to return the compiler's heap before step 1); the steps reuse it."""
    from hrjax.config import TrainConfig
    from hrjax.train.loop import train

    config = Config(train=TrainConfig(batch_size=4, num_steps=3, log_every=1, checkpoint_every=1000))
    with compiled_programs() as compiled:
        train(config, tmp_path, loss_fn=tiny_loss, model_fn=TinyNet, source=RandomPairs(), progress=False)
    assert sum("global_step" in str(name) for name in compiled) == 1, compiled
    assert [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_step_key_is_a_function_of_rng_and_step():
    _, state = create_train_state(CONFIG, model=TinyNet())
    later = state.replace(step=jnp.asarray(5, jnp.int32))
    base = jax.random.wrap_key_data(state.rng)
    assert np.array_equal(jax.random.key_data(step_key(later)), jax.random.key_data(jax.random.fold_in(base, 5)))
    other_seed = dataclasses.replace(CONFIG, train=dataclasses.replace(CONFIG.train, seed=1))
    _, state_b = create_train_state(other_seed, model=TinyNet())
    assert not np.array_equal(state.rng, state_b.rng)


@pytest.mark.integration  # traces the full objective
def test_the_gated_objective_traces_under_the_step():
    """The augmentation gated by a traced step (lax.cond, as official_code starts it halfway);
    the ungated step is what the shared trained run (tests/conftest.py) trains."""
    from hrjax.config import load_config
    from hrjax.train.distributed import make_data_mesh
    from hrjax.train.state import abstract_train_state

    config = load_config("cpu_test", ["augment.start_step=5"])
    graphdef, state = abstract_train_state(config)
    step = make_global_step(make_train_step(config, graphdef), make_data_mesh(1))
    image = jax.ShapeDtypeStruct((2, 32, 64, 3), jnp.float32)
    batch = {"target": image, "reference": image, "K": jax.ShapeDtypeStruct((2, 3, 3), jnp.float32)}
    new_state, metrics = jax.eval_shape(step, state, batch)
    assert metrics["loss"].shape == () and "augment/active" in metrics
    assert jax.tree.structure(new_state) == jax.tree.structure(state)

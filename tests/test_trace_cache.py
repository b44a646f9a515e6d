"""The trace cache (hrjax.trace_cache): a step exported once is loaded without tracing and
computes what the traced step computes; every change of what built it is a miss; an unreadable
entry is traced again; named host functions come back by their names.

The step is the real ``make_global_step`` around the tiny stand-in net (tests/_train_fixtures);
tests/test_compilation_cache.py checks a second ``hrjax train`` process skips the trace.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh

from _train_fixtures import RandomPairs, TinyNet, tiny_loss
from hrjax import trace_cache
from hrjax.config import Config, load_config
from hrjax.kernels import host_callback
from hrjax.train.loop import step_identity
from hrjax.train.state import create_train_state, make_optimizer
from hrjax.train.step import make_global_step, make_train_step

CONFIG = Config()


def batch_of(seed: int, size: int = 4) -> dict[str, np.ndarray]:
    examples = [RandomPairs().load(seed * size + i) for i in range(size)]
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


class Counted:
    """``loss_fn`` that counts how often Python traces it."""

    def __init__(self, loss_fn=tiny_loss):
        self.loss_fn, self.traces = loss_fn, 0

    def __call__(self, model, batch, key, step):
        self.traces += 1
        return self.loss_fn(model, batch, key, step)


def global_step(loss_fn):
    """A fresh jitted global step (a new function to JAX) and its initial state."""
    optimizer = make_optimizer(CONFIG.optim)
    graphdef, state = create_train_state(CONFIG, optimizer, model=TinyNet())
    mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    return make_global_step(make_train_step(CONFIG, graphdef, loss_fn=loss_fn, optimizer=optimizer), mesh), state


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def cached(step, folder, identity=None):
    return trace_cache.CachedStep(step, identity=identity or {"test": 1}, cache_folder=folder)


def test_a_second_step_loads_the_trace_and_computes_what_tracing_does(tmp_path):
    loss = Counted()
    first = cached(global_step(loss)[0], tmp_path)
    step, state = global_step(loss)
    batch = batch_of(0)
    state_a, metrics_a = first(state, batch, np.float32(0.0))
    assert first.loaded is False and loss.traces == 1
    assert len(list(tmp_path.iterdir())) == 1

    second = cached(global_step(loss)[0], tmp_path)
    second.lower(state, batch, np.float32(0.0)).compile()
    state_b, metrics_b = second(state, batch, np.float32(0.0))
    assert second.loaded is True and loss.traces == 1  # nothing traced

    state_ref, metrics_ref = step(state, batch, np.float32(0.0))  # the plain jitted step
    assert loss.traces == 2
    assert jax.tree.structure(state_b) == jax.tree.structure(state_ref)
    assert sorted(metrics_b) == sorted(metrics_ref)
    assert_same(state_b, state_a)
    assert_same(metrics_b, metrics_a)
    for x, y in zip(jax.tree.leaves((state_b, metrics_b)), jax.tree.leaves((state_ref, metrics_ref)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    # the loaded step goes on training: a second step from its own output
    _, again = second(state_b, batch_of(1), np.float32(0.5))
    assert int(again["skipped"]) == 0 and np.isfinite(float(again["loss"]))


def test_another_identity_or_argument_is_a_miss(tmp_path):
    loss = Counted()
    _, state = global_step(loss)
    cached(global_step(loss)[0], tmp_path)(state, batch_of(0), np.float32(0.0))
    other = cached(global_step(loss)[0], tmp_path, identity={"test": 2})
    other(state, batch_of(0), np.float32(0.0))
    assert other.loaded is False and loss.traces == 2
    smaller = cached(global_step(loss)[0], tmp_path)
    smaller(state, batch_of(0, size=2), np.float32(0.0))
    assert smaller.loaded is False and loss.traces == 3
    assert len(list(tmp_path.iterdir())) == 3


def test_an_unreadable_entry_is_traced_again_and_rewritten(tmp_path):
    loss = Counted()
    _, state = global_step(loss)
    batch = batch_of(0)
    _, reference = cached(global_step(loss)[0], tmp_path)(state, batch, np.float32(0.0))
    (entry,) = tmp_path.iterdir()
    for damaged in (entry.read_bytes()[:100], b"not json\n" + entry.read_bytes().split(b"\n", 1)[1]):
        entry.write_bytes(damaged)
        retry = cached(global_step(loss)[0], tmp_path)
        _, metrics = retry(state, batch, np.float32(0.0))
        assert retry.loaded is False
        assert_same(metrics, reference)
    loaded = cached(global_step(loss)[0], tmp_path)
    loaded(state, batch, np.float32(0.0))
    assert loaded.loaded is True


def test_a_step_that_cannot_be_exported_runs_traced(tmp_path, capsys):
    def with_python_callback(model, batch, key, step):
        value, terms = tiny_loss(model, batch, key, step)
        one = jax.pure_callback(lambda: np.float32(1.0), jax.ShapeDtypeStruct((), jnp.float32))
        return value * one, terms

    step, state = global_step(with_python_callback)
    wrapped = cached(step, tmp_path)
    _, metrics = wrapped(state, batch_of(0), np.float32(0.0))
    _, reference = step(state, batch_of(0), np.float32(0.0))
    assert wrapped.loaded is False and list(tmp_path.iterdir()) == []
    assert "the step is traced in every process" in capsys.readouterr().err
    assert_same(metrics, reference)


@pytest.mark.skipif(not host_callback.ffi_available(), reason="the C++ kernels are not available")
def test_named_host_functions_are_recorded_and_registered_again_by_name(tmp_path):
    def scaled(factor):
        return lambda x: np.asarray(x) * factor

    host_callback.provide("tests.trace_cache.scaled", functools.cache(scaled))
    name = "tests.trace_cache.scaled(factor=2.0)"

    def with_host_function(model, batch, key, step):
        value, terms = tiny_loss(model, batch, key, step)
        doubled = host_callback.host_callback(functools.cache(scaled)(2.0), jax.ShapeDtypeStruct((), jnp.float32),
                                              jax.lax.stop_gradient(value), name=name)
        return value + 0.0 * doubled, dict(terms, doubled=doubled)

    step, state = global_step(with_host_function)
    _, metrics = cached(step, tmp_path)(state, batch_of(0), np.float32(0.0))
    np.testing.assert_allclose(metrics["doubled"], 2.0 * metrics["loss"], rtol=1e-6)
    (entry,) = tmp_path.iterdir()
    header, _ = trace_cache._read(entry)
    assert header["host_functions"] == [name]
    assert header["key"]["identity"] == {"test": 1} and header["key"]["hrjax"] == trace_cache.source_digest()
    # what a fresh process does with the header: the name alone gives the function
    assert host_callback.register_names([name, "tests.trace_cache.scaled(factor=3.0)"])
    assert host_callback._NAMED["tests.trace_cache.scaled(factor=3.0)"](np.float32(1.0)) == 3.0
    assert not host_callback.register_names(["tests.trace_cache.unknown(factor=2.0)"])
    assert not host_callback.register_names(["tests.trace_cache.scaled(2.0)"])  # keywords only
    assert not host_callback.register_names(["tests.trace_cache.scaled(factor=len)"])  # literals only


def test_the_identity_leaves_out_what_only_the_loop_reads():
    base = load_config("cpu_test")
    loop_only = load_config("cpu_test", ["data.root=/elsewhere", "train.log_every=7", "train.checkpoint_every=9",
                                         "train.eval_every=3", "data.num_threads=1", "data.eval_frames=9",
                                         "train.num_steps=1000"])
    assert step_identity(loop_only) == step_identity(base)
    for override in ("model.width=0.125", "loss.num_scales=1", "augment.enabled=false", "optim.learning_rate=1e-3",
                     "train.batch_size=2", "data.height=64", "train.seed=1", "augment.start_step=3"):
        assert step_identity(load_config("cpu_test", [override])) != step_identity(base), override
    assert dataclasses.asdict(base)["data"]["root"] == ""  # the config itself is untouched


def test_the_key_holds_the_settings_that_change_a_trace_and_not_the_cpu_device_count():
    """``hrjax train`` sets jax_num_cpu_devices, a process calling train() keeps JAX's default:
    the same step on the same devices (which are in the key) must be one entry."""
    settings = trace_cache.key_parts({}, ())["jax_config"]
    assert "jax_enable_x64" in settings and "jax_default_matmul_precision" in settings
    assert not any("num_cpu_devices" in name or "cache" in name for name in settings)


@pytest.mark.parametrize("overrides, same_step", [
    ([], True),  # a constant rate, augmentation from step 0: the length is not in the step
    (["augment.start_fraction=0.5"], False),  # starts at step 1 of 2, step 6 of 12
    (["optim.schedule=cosine"], False),  # anneals over the length
])
def test_the_run_s_length_is_in_the_identity_exactly_where_it_is_in_the_step(overrides, same_step):
    """The loop's step around stand-in networks, traced for a 2-step and a 12-step run: the
    identities agree exactly when the jaxprs do (a new reader of train.num_steps in the step
    would make them differ while the identities agree)."""
    from _stand_ins import StandInModel
    from flax import nnx

    from hrjax.train.distributed import make_data_mesh
    from hrjax.train.state import DATA_AXIS, make_lr_scale

    def identity_and_jaxpr(num_steps: int) -> tuple[dict, str]:
        config = load_config("cpu_test", [*overrides, f"train.num_steps={num_steps}", "augment.filler=diffuse",
                                          "loss.num_scales=1"])
        graphdef, state = create_train_state(config, model=StandInModel(nnx.Rngs(0), axis_name=DATA_AXIS))
        step = make_global_step(make_train_step(config, graphdef), make_data_mesh(1), lr_scale=make_lr_scale(config))
        image = jax.ShapeDtypeStruct((4, 32, 64, 3), jnp.float32)
        batch = {"target": image, "reference": image, "K": jax.ShapeDtypeStruct((4, 3, 3), jnp.float32)}
        return step_identity(config), str(step.trace(state, batch, np.float32(0.0)).jaxpr)

    (identity_2, jaxpr_2), (identity_12, jaxpr_12) = identity_and_jaxpr(2), identity_and_jaxpr(12)
    assert (jaxpr_2 == jaxpr_12) is same_step
    assert (identity_2 == identity_12) is same_step


def test_used_only_on_cpu_in_one_process_with_the_switch_on(monkeypatch, tmp_path):
    before = jax.config.jax_compilation_cache_dir  # the suite's (tests/conftest.py)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        assert trace_cache.folder() == tmp_path / trace_cache.FOLDER_NAME
        monkeypatch.setenv(trace_cache.ENV_FOLDER, str(tmp_path / "elsewhere"))
        assert trace_cache.folder() == tmp_path / "elsewhere"
        assert not trace_cache.usable("gpu")
        assert trace_cache.usable("cpu") == host_callback.ffi_available()
        monkeypatch.setenv(trace_cache.ENV_SWITCH, "0")
        assert trace_cache.folder() is None and not trace_cache.usable("cpu")
        monkeypatch.delenv(trace_cache.ENV_SWITCH)  # off unless asked for
        assert trace_cache.folder() is None
        step = object()
        assert trace_cache.cached_step(step, identity={}, platform="cpu") is step
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@pytest.mark.skipif(not host_callback.ffi_available(), reason="the C++ kernels are not available")
def test_the_telea_name_gives_the_function_that_tracing_registers():
    """A process that loaded a step registers Telea by name; a program it traces afterwards
    (telea_fill) must find the same function under that name, not a second one."""
    from hrjax.augment import holes

    name = f"{holes.TELEA_HOST_NAME}(radius=4)"
    assert host_callback._from_name(name) is holes._telea_host(4)
    assert host_callback.register_names([name])
    image = jnp.zeros((8, 8, 3), jnp.float32)
    hit = jnp.ones((8, 8), jnp.float32).at[3:5, 3:5].set(0.0)
    filled = jax.jit(lambda i, h: holes.telea_fill(i, h, 1.0 - h, radius=4).image)(image, hit)
    assert filled.shape == (8, 8, 3)

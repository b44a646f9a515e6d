"""The persistent compilation cache: a second process loads the first one's programs (a second
trainer also its traced step, hrjax.trace_cache), and programs with the C++ kernels and the host
callback are safe to load (no address of another process is called)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hrjax.kernels import loader

pytestmark = pytest.mark.skipif(not loader.available(), reason="the C++ kernels are not available")

# One program with a C++ warp kernel and the (named) Telea host callback, one with an unnamed
# host callback; each process prints the cache hits and the results.
SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from hrjax.compilation_cache import enable
    folder = enable()
    hits = []
    jax.monitoring.register_event_listener(
        lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None)
    from hrjax.augment.holes import telea_fill
    from hrjax.geometry.warp import bilinear_sample
    from hrjax.kernels.host_callback import host_callback

    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.uniform(size=(16, 24, 3)), jnp.float32)
    hit = jnp.asarray(rng.uniform(size=(16, 24)) > 0.3, jnp.float32)
    fill = jnp.asarray((1 - hit) * (rng.uniform(size=(16, 24)) > 0.5), jnp.float32)
    coords = jnp.asarray(rng.uniform(0, 20, size=(16, 24, 2)), jnp.float32)

    @jax.jit
    def kernels(image, hit, fill, coords):
        return telea_fill(image, hit, fill).image + bilinear_sample(image, coords)

    def plus_one(x):
        return np.asarray(x) + 1.0

    @jax.jit
    def unnamed(x):
        return host_callback(plus_one, jax.ShapeDtypeStruct(x.shape, x.dtype), x * 2.0)

    out = {"folder": str(folder)}
    for name, fn, args in (("kernels", kernels, (image, hit, fill, coords)), ("unnamed", unnamed, (image,))):
        before = len(hits)
        out[name] = np.asarray(jax.block_until_ready(fn(*args))).tolist()
        out["hits_" + name] = len(hits) - before
    print(json.dumps(out))
""")


def _run(tmp_path, **env):
    """The script in a process whose hrjax cache is ``tmp_path/cache``: JAX's cache starts empty
    there, and the C++ kernels this test run built are copied in rather than built again."""
    library = loader.build()
    (tmp_path / "cache").mkdir(exist_ok=True)
    if not (tmp_path / "cache" / library.name).exists():
        shutil.copy2(library, tmp_path / "cache" / library.name)
    environ = dict(os.environ, HRJAX_CACHE_DIR=str(tmp_path / "cache"), HRJAX_COMPILATION_CACHE="1",
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    environ.update(env)
    environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=environ, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.integration
def test_a_second_process_loads_the_programs_and_calls_its_own_callbacks(tmp_path):
    first = _run(tmp_path)
    assert first["folder"].startswith(str(tmp_path / "cache"))
    assert first["hits_kernels"] == 0 and first["hits_unnamed"] == 0
    second = _run(tmp_path)
    # the kernels' program (C++ warp + named Telea callback) comes from the cache and computes
    # the same; the unnamed callback's key is new in every process, so its program is compiled
    assert second["hits_kernels"] == 1 and second["hits_unnamed"] == 0
    np.testing.assert_array_equal(np.asarray(second["kernels"]), np.asarray(first["kernels"]))
    np.testing.assert_array_equal(np.asarray(second["unnamed"]), np.asarray(first["unnamed"]))
    image = np.random.default_rng(0).uniform(size=(16, 24, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(second["unnamed"]), image * 2.0 + 1.0, rtol=1e-6)


@pytest.mark.integration  # a subprocess
def test_the_switch_turns_it_off(tmp_path):
    off = _run(tmp_path, HRJAX_COMPILATION_CACHE="0")
    assert off["folder"] == "None" and not (tmp_path / "cache" / "compiled").exists()


def test_an_unregistered_key_is_an_error_not_a_jump():
    import jax
    import jax.numpy as jnp

    from hrjax.kernels.host_callback import TARGET

    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((3,), jnp.float32))
    with pytest.raises(Exception, match="no function registered under key 12345"):
        jax.block_until_ready(call(jnp.ones(3), key=np.int64(12345)))


def test_one_name_stands_for_one_function():
    import jax
    import jax.numpy as jnp

    from hrjax.kernels.host_callback import host_callback

    shape = jax.ShapeDtypeStruct((2,), jnp.float32)
    x = jnp.ones(2)
    jax.jit(lambda x: host_callback(np.negative, shape, x, name="tests.one_name"))(x)
    with pytest.raises(ValueError, match="already stands for"):
        jax.jit(lambda x: host_callback(np.positive, shape, x, name="tests.one_name"))(x)


@pytest.mark.integration  # two trainer processes
def test_a_second_trainer_loads_the_traced_step_and_trains_alike(tmp_path, synthetic_world):
    """hrjax.trace_cache: the first ``hrjax train`` exports its step, the second (another work
    directory, the same step) runs the entry as it is, neither rewriting it nor adding one, and
    logs the same losses. The suite's compilation cache serves both compiles."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", HRJAX_TRACE_CACHE_DIR=str(tmp_path / "traced"))
    env.pop("XLA_FLAGS", None)

    def train(name: str) -> list[dict]:
        command = [sys.executable, "-m", "hrjax", "train", "--config", "cpu_test", "--workdir", str(tmp_path / name),
                   "--steps", "2", "--no-progress", "--set", f"data.root={synthetic_world}"]
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
        return [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    first = train("first")
    (entry,) = (tmp_path / "traced").iterdir()
    written = entry.stat()
    second = train("second")
    assert [p.name for p in (tmp_path / "traced").iterdir()] == [entry.name]
    assert (entry.stat().st_ino, entry.stat().st_mtime_ns) == (written.st_ino, written.st_mtime_ns)
    for a, b in zip(first, second, strict=True):
        assert (a["step"], a["loss"], a["photometric"], a["augment"]) == (b["step"], b["loss"], b["photometric"], b["augment"])

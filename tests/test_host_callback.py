"""The FFI host callback (hrjax.kernels.host_callback) and the kernels' portability.

``host_callback`` replaces jax.pure_callback on CPU, where pure_callback deadlocks a program on
several CPU devices (it copies its operands to device 0 first); tests/test_training_processes.py
runs the real training command on 2 devices and on 2 hosts of 2 devices.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hrjax.kernels import host_callback as hc
from hrjax.kernels import loader

needs_kernels = pytest.mark.skipif(not (loader.enabled_by_env() and loader.load() is not None),
                                   reason="the CPU kernels are off or could not be built")


def _affine(x, y):
    return (2.0 * np.asarray(x) + 1.0).astype(np.float32), np.asarray(y).sum(axis=-1).astype(np.int32)


@needs_kernels
def test_values_shapes_and_vmap_match_pure_callback():
    x = jnp.arange(12, dtype=jnp.float32).reshape(3, 4)
    y = jnp.arange(24, dtype=jnp.int32).reshape(3, 4, 2)
    shapes = (jax.ShapeDtypeStruct((4,), jnp.float32), jax.ShapeDtypeStruct((4,), jnp.int32))

    def one(fn):
        return jax.jit(jax.vmap(lambda a, b: fn(_affine, shapes, a, b, vmap_method="broadcast_all")))

    ours = one(hc.host_callback)(x, y)
    reference = one(jax.pure_callback)(x, y)
    for a, b in zip(ours, reference):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    # One host call for the whole vmapped batch (not one per example).
    calls = []

    def counting(a):
        calls.append(a.shape)
        return np.asarray(a)

    f = jax.jit(jax.vmap(lambda a: hc.host_callback(counting, jax.ShapeDtypeStruct((4,), jnp.float32), a)))
    np.testing.assert_array_equal(f(x), x)
    assert calls == [(3, 4)]
    assert "hrjax_host_callback" in jax.jit(
        lambda a, b: hc.host_callback(_affine, shapes[0:1] + shapes[1:], a, b)).lower(x[0], y[0]).as_text()


@needs_kernels
def test_the_host_function_gets_read_only_numpy_and_its_errors_reach_the_caller():
    seen = []

    def record(x):
        seen.append((type(x), x.flags.writeable))
        return np.zeros_like(x)

    out = jax.jit(lambda x: hc.host_callback(record, jax.ShapeDtypeStruct(x.shape, x.dtype), x))(jnp.ones(3))
    np.testing.assert_array_equal(out, 0.0)
    assert seen == [(np.ndarray, False)]

    def boom(x):
        raise ValueError("the host says no")

    with pytest.raises(Exception, match="the host says no"):
        jax.jit(lambda x: hc.host_callback(boom, jax.ShapeDtypeStruct(x.shape, x.dtype), x))(jnp.ones(3)).block_until_ready()

    def wrong_shape(x):
        return np.zeros(5, np.float32)

    with pytest.raises(Exception, match="shape"):
        jax.jit(lambda x: hc.host_callback(wrong_shape, jax.ShapeDtypeStruct(x.shape, x.dtype), x))(jnp.ones(3)).block_until_ready()


@pytest.mark.integration  # a subprocess with 2 fake CPU devices
def test_under_shard_map_on_two_cpu_devices_it_does_not_deadlock(tmp_path):
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_num_cpu_devices", 2)
        from jax.sharding import NamedSharding, PartitionSpec as P
        from hrjax.kernels.host_callback import host_callback
        mesh = jax.make_mesh((2,), ("data",))
        def double(x):
            return (2 * np.asarray(x)).astype(np.float32)
        def body(x):
            y = host_callback(double, jax.ShapeDtypeStruct(x.shape, x.dtype), x @ x.T)
            return jax.lax.psum(y.sum(), "data")
        f = jax.jit(jax.shard_map(body, mesh=mesh, in_specs=P("data"), out_specs=P()))
        x = jax.device_put(np.ones((512, 256), np.float32), NamedSharding(mesh, P("data")))
        print(float(f(x)), float(f(x)))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    # jax.pure_callback in its place hangs here until XLA's rendezvous aborts the process.
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == [str(2.0 * 256 * 256 * 512)] * 2


@pytest.mark.integration  # a subprocess
def test_import_and_warps_work_where_the_kernels_cannot_load(tmp_path):
    """No fcntl, no os.getuid (Windows): hrjax.geometry imports, the warps run on pure JAX, and
    one warning says why the kernels are off."""
    script = textwrap.dedent("""
        import os, sys, warnings
        sys.modules["fcntl"] = None  # an import of it fails, as on Windows
        del os.getuid
        os.environ["CXX"] = "/nonexistent/c++"
        import numpy as np
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            import hrjax.geometry as g
            out = g.inverse_warp(np.ones((8, 8, 3), np.float32), np.ones((8, 8), np.float32), np.eye(4),
                                 np.array([[4.0, 0, 4], [0, 4, 4], [0, 0, 1]]))
            g.inverse_warp(np.ones((8, 8, 3), np.float32), np.ones((8, 8), np.float32), np.eye(4),
                           np.array([[4.0, 0, 4], [0, 4, 4], [0, 0, 1]]))
        messages = [str(w.message) for w in caught if "kernels unavailable" in str(w.message)]
        print(len(messages), float(out[0].mean()))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", HRJAX_CACHE_DIR=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    count, mean = proc.stdout.split()
    assert count == "1" and float(mean) == pytest.approx(1.0, abs=0.05)


def test_the_cache_key_names_the_machine(monkeypatch, tmp_path):
    monkeypatch.setenv("HRJAX_CACHE_DIR", str(tmp_path))
    cxx = loader.compiler()
    if cxx is None:
        pytest.skip("no C++ compiler")
    here = loader._library_path(cxx)
    monkeypatch.setattr(loader.platform, "machine", lambda: "another-architecture")
    assert loader._library_path(cxx) != here


@pytest.mark.integration  # a subprocess
def test_build_ahead_of_time_from_the_command_line(tmp_path):
    env = dict(os.environ, HRJAX_CACHE_DIR=str(tmp_path))
    if loader.compiler() is None:
        pytest.skip("no C++ compiler")
    proc = subprocess.run([sys.executable, "-m", "hrjax.kernels", "build"], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    built = proc.stdout.strip().splitlines()[-1]
    assert built.startswith(str(tmp_path)) and os.path.isfile(built)
    again = subprocess.run([sys.executable, "-m", "hrjax.kernels", "path"], env=env, capture_output=True,
                           text=True, timeout=120)
    assert again.stdout.strip() == built


def test_telea_on_several_cpu_devices_without_the_kernels_is_a_clear_error(monkeypatch):
    """Without the FFI host callback the Telea filler would fall back to jax.pure_callback and
    deadlock on several CPU devices: train refuses up front and names the way out."""
    import types

    from hrjax.config import load_config
    from hrjax.errors import HrjaxError
    from hrjax.kernels import host_callback
    from hrjax.train.loop import check_host_callbacks

    cpu = types.SimpleNamespace(platform="cpu")
    two, one = (types.SimpleNamespace(devices=types.SimpleNamespace(flat=[cpu] * n)) for n in (2, 1))
    monkeypatch.setattr(host_callback, "ffi_available", lambda: False)
    with pytest.raises(HrjaxError, match="augment.filler=diffuse"):
        check_host_callbacks(load_config("cpu_tiny"), two)
    check_host_callbacks(load_config("cpu_tiny"), one)
    check_host_callbacks(load_config("cpu_tiny", ["augment.filler=diffuse"]), two)
    monkeypatch.setattr(host_callback, "ffi_available", lambda: True)
    check_host_callbacks(load_config("cpu_tiny"), two)

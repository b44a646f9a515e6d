"""hrjax.xla_options: which compiler options, where they apply, and that results do not change."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from hrjax import xla_options


def _conv(x, w):
    return lax.conv_general_dilated(x, w, (2, 2), [(3, 3), (3, 3)], dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _conv_grads(x, w, dy):
    _, vjp = jax.vjp(_conv, x, w)
    return vjp(dy)


def _inputs():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 16, 24, 3), np.float32)
    w = rng.standard_normal((7, 7, 3, 8), np.float32)
    dy = rng.standard_normal(_conv(x, w).shape, np.float32)
    return x, w, dy


def test_options_only_on_cpu(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert xla_options.compiler_options("gpu") == {}
    assert xla_options.compiler_options("tpu") == {}
    cpu = xla_options.compiler_options("cpu")
    assert cpu == {xla_options.YNN_FUSION_OPTION: xla_options.CPU_YNN_FUSION_TYPES}
    assert "INDIVIDUAL_CONVOLUTION" not in cpu[xla_options.YNN_FUSION_OPTION]


def test_user_xla_flags_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=-REDUCE")
    assert xla_options.compiler_options("cpu") == {}


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the options are CPU options")
def test_convolutions_leave_the_ynn_fusion(monkeypatch):
    """The reason for the option: no convolution is compiled into a YNNPACK library fusion."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    x, w, dy = _inputs()
    hlo = xla_options.jit(_conv_grads).lower(x, w, dy).compile().as_text()
    fusions = [line for line in hlo.splitlines() if '"kind":"__ynn_fusion"' in line]
    assert "convolution(" in hlo
    assert not any("convolution" in line or "conv_general_dilated" in line for line in fusions), fusions


def test_results_do_not_change():
    """Same convolution values and gradients with and without the options (float rounding only)."""
    x, w, dy = _inputs()
    plain = jax.jit(_conv_grads)(x, w, dy)
    ours = xla_options.jit(_conv_grads)(x, w, dy)
    for a, b in zip(plain, ours):
        scale = float(jnp.max(jnp.abs(a)))
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=2e-6 * scale)
    np.testing.assert_allclose(
        np.asarray(xla_options.jit(_conv)(x, w)), np.asarray(jax.jit(_conv)(x, w)), rtol=0, atol=1e-5
    )


def test_train_step_is_compiled_with_the_options(monkeypatch):
    """make_global_step's executable carries the option (the step the loop and benchmarks run)."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    from jax.sharding import Mesh

    from hrjax.train.state import DATA_AXIS
    from hrjax.train.step import make_global_step

    expected = xla_options.compiler_options(jax.devices()[0].platform) or None  # warms the probe's cache
    calls = []
    real_jit = jax.jit

    def recording_jit(fun, **kwargs):
        calls.append(kwargs.get("compiler_options"))
        return real_jit(fun, **kwargs)

    monkeypatch.setattr(xla_options.jax, "jit", recording_jit)
    mesh = Mesh(np.array(jax.devices()[:1]), (DATA_AXIS,))
    make_global_step(lambda state, batch, key: (state, {}), mesh)
    assert calls == [expected]
    assert jax.default_backend() != "cpu" or expected


def test_release_host_heap_returns_freed_memory():
    """After freeing many small blocks (which glibc keeps), trimming lowers the resident size."""
    import ctypes.util

    if ctypes.util.find_library("c") is None or not xla_options.release_host_heap():
        pytest.skip("no glibc malloc_trim here")

    def rss_mib():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024

    blocks = [bytearray(4096) for _ in range(60_000)]  # ~250 MB in small blocks
    keep = blocks[-1]
    del blocks
    before = rss_mib()
    assert xla_options.release_host_heap()
    assert rss_mib() < before - 50, "malloc_trim returned less than 50 MiB of ~250 MiB freed"
    assert len(keep) == 4096


@pytest.mark.integration  # a subprocess
def test_map_large_allocations_maps_large_blocks():
    """With the threshold set, 2 MiB blocks are mapped on their own (so a free unmaps them);
    without it, once a 4 MiB block has been freed, glibc's dynamic threshold puts them in the
    heap. Counted by mallinfo2's hblks. The setting is process-wide: subprocesses."""
    import subprocess
    import sys

    if xla_options._glibc() is None or not hasattr(xla_options._glibc(), "mallinfo2"):
        pytest.skip("not glibc >= 2.33")
    script = """
import ctypes, ctypes.util, sys
from hrjax import xla_options
class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "1":
    assert xla_options.map_large_allocations()
first = bytearray(4 << 20)  # mapped, then freed: raises glibc's dynamic threshold to 4 MiB
del first
before = libc.mallinfo2().hblks
blocks = [bytearray(2 << 20) for _ in range(50)]
print(libc.mallinfo2().hblks - before)
"""

    def mapped_blocks(setting: bool) -> int:
        out = subprocess.run([sys.executable, "-c", script, str(int(setting))],
                             capture_output=True, text=True, check=True)
        return int(out.stdout.split()[-1])

    assert mapped_blocks(True) >= 50
    assert mapped_blocks(False) < 50

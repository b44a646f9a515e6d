"""XLA compiler options that hrjax's jitted steps and predictors are compiled with.

On CPU, XLA hands every convolution to its YNNPACK library fusion by default. For the paper's
networks that path was much slower than XLA's Eigen convolutions, above all for kernel gradients
(``benchmarks/bench_convs.py``; the numbers are in docs/performance.md), so hrjax keeps YNNPACK
for dots and reductions (which it speeds up) and leaves convolutions to Eigen. Only the kernels differ: results agree to float
rounding (they sum in another order).

The options are passed per ``jax.jit`` (``compiler_options=``), not through the process-wide
``XLA_FLAGS``: nothing else in the process is affected, and a user who sets
``--xla_cpu_experimental_ynn_fusion_type`` in ``XLA_FLAGS`` keeps their own choice.

``release_host_heap`` and ``map_large_allocations`` are the other host-side settings of how
hrjax runs XLA on CPU: the heap the compiler freed goes back to the OS after the train step is
compiled, before it first runs, and large blocks are returned to the OS as soon as they are freed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
from collections.abc import Callable
from typing import Any

import jax

YNN_FUSION_OPTION = "xla_cpu_experimental_ynn_fusion_type"
# Dots and reductions (BatchNorm statistics, loss means) stay on YNNPACK; convolutions
# (LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION) and elementwise fusions do not.
CPU_YNN_FUSION_TYPES = "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"


@functools.cache
def _option_accepted(name: str, value: str) -> bool:
    """Whether this jaxlib's CPU compiler knows the option (it is experimental, so it may go)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - any rejection means "do not pass it"
        return False
    return True


def compiler_options(platform: str | None = None) -> dict[str, Any]:
    """The compiler options for jitted functions that run on ``platform`` (default: JAX's backend).

    Empty except on CPU, and empty there too when ``XLA_FLAGS`` already sets the YNNPACK fusion
    types or when the installed XLA does not know the option.
    """
    platform = platform or jax.default_backend()
    if platform != "cpu" or YNN_FUSION_OPTION in os.environ.get("XLA_FLAGS", ""):
        return {}
    if not _option_accepted(YNN_FUSION_OPTION, CPU_YNN_FUSION_TYPES):
        return {}
    return {YNN_FUSION_OPTION: CPU_YNN_FUSION_TYPES}


def jit(fun: Callable, *, platform: str | None = None, **jit_kwargs) -> Callable:
    """``jax.jit(fun, **jit_kwargs)`` with ``compiler_options(platform)``."""
    return jax.jit(fun, compiler_options=compiler_options(platform) or None, **jit_kwargs)


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name) if name else None
        return lib if lib is not None and hasattr(lib, "malloc_trim") and hasattr(lib, "mallopt") else None
    except OSError:  # not glibc (musl, macOS): nothing to tune
        return None


def release_host_heap() -> bool:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim``); False elsewhere.

    Compiling a train step leaves a few hundred MB of the compiler's freed working memory in the
    process, which glibc keeps for reuse. The training loop compiles its step ahead and calls
    this before the first step runs, so the first step's peak is the step's own
    (docs/performance.md has the measurement).
    """
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


# glibc's M_MMAP_THRESHOLD (malloc.h) and the value the training loop sets.
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 1 << 20


def map_large_allocations(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Have glibc map every allocation of ``threshold`` bytes or more on its own and unmap it
    when freed (``mallopt(M_MMAP_THRESHOLD)``, process-wide); False where that is not glibc.

    By default glibc raises this threshold to the largest block freed so far (up to 32 MiB), so
    the blocks that each train step allocates and frees stay in the heap, and resident memory
    creeps up from step to step. The training loop sets 1 MiB before compiling its step, and
    resident memory then stays flat between steps (docs/performance.md).
    """
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(threshold)))

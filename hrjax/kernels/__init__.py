"""Optional C++ kernels for the warps and the photometric error on CPU, through XLA's FFI.

XLA's CPU backend executes gathers, scatters and scatter-mins element by element, and
materialises the SSIM's box statistics image-sized several times over; the bilinear sampler,
its gradients, the z-buffer (``warp_kernels.cc``), the photometric error with its gradients
(``photometric_kernels.cc``) and the reprojection of a depth map with its VJP
(``camera_kernels.cc``) are short loops in C++ instead, compiled on first use by
``loader.py``. Their callers pick them with ``jax.lax.platform_dependent``, so a jitted function
still lowers to the pure-JAX version on GPU and TPU, and on CPU when the kernels cannot be built.

``implementation`` arguments of the warps and of ``losses.photometric_error``: None (the
kernels on CPU when available), "xla" (pure JAX everywhere), "cpu_kernels" (the kernels on
CPU, an error if they cannot be built).
"""

from __future__ import annotations

import jax

from hrjax.kernels import ops
from hrjax.kernels.loader import (
    ENV_SWITCH,
    KernelBuildError,
    available,
    build,
    compiler,
    enabled_by_env,
    load,
)

IMPLEMENTATIONS = (None, "xla", "cpu_kernels")


def use_cpu_kernels(implementation: str | None, dtype) -> bool:
    """Whether a warp traced now with ``implementation`` and ``dtype`` should call the kernels."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    if implementation == "xla" or not enabled_by_env():
        if implementation == "cpu_kernels":
            raise KernelBuildError(f"implementation='cpu_kernels' but {ENV_SWITCH}=0")
        return False
    if implementation == "cpu_kernels":
        if not ops.supports(dtype):
            raise ValueError(f"the CPU kernels are compiled for float32 and float64, not {dtype}")
        if load() is None:
            raise KernelBuildError("the CPU kernels failed to build: see the warning above")
        return True
    # Building is only worth it where CPU is the default backend; elsewhere the CPU branch of
    # platform_dependent would rarely run.
    return ops.supports(dtype) and jax.default_backend() == "cpu" and available()


__all__ = ["ENV_SWITCH", "IMPLEMENTATIONS", "KernelBuildError", "available", "build", "compiler",
           "enabled_by_env", "load", "ops", "use_cpu_kernels"]

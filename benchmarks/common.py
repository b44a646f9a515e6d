"""Helpers shared by the benchmarks: timing, the machine's copy bandwidth, tables and JSON rows.

Timings are medians of many runs after warm-up (the first calls compile and fill caches). JAX
calls are synchronised with ``jax.block_until_ready`` inside the timed region, so asynchronous
dispatch cannot hide work.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Timing:
    """Wall-clock statistics of one callable, in milliseconds."""

    median_ms: float
    min_ms: float
    max_ms: float
    runs: int


def _block(result: Any) -> Any:
    try:
        import jax
    except ImportError:  # pragma: no cover - jax is a dependency
        return result
    return jax.block_until_ready(result)


def time_fn(
    fn: Callable[[], Any],
    *,
    warmup: int = 3,
    repeats: int = 20,
    min_time_s: float = 0.0,
    max_repeats: int = 1000,
) -> Timing:
    """Time ``fn()`` (no arguments; close over the inputs): ``warmup`` untimed calls, then at least
    ``repeats`` timed calls, continuing until ``min_time_s`` of timed work (at most ``max_repeats``).

    JAX results are blocked on inside the timed region; NumPy and PyTorch CPU calls are synchronous.
    """
    for _ in range(warmup):
        _block(fn())
    times = []
    total = 0.0
    while len(times) < repeats or (total < min_time_s and len(times) < max_repeats):
        start = time.perf_counter()
        _block(fn())
        elapsed = time.perf_counter() - start
        times.append(elapsed * 1e3)
        total += elapsed
    return Timing(statistics.median(times), min(times), max(times), len(times))


def copy_bandwidth_gbs(nbytes: int = 256 * 2**20, repeats: int = 10) -> float:
    """Measured memory copy bandwidth of this machine in GB/s (bytes read + bytes written).

    Copies a buffer well beyond the caches with NumPy (one thread) and reports the best of
    ``repeats``: an optimistic floor, which is what a bandwidth bound should be.
    """
    src = np.ones(nbytes // 8, dtype=np.float64)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - start)
    return 2 * src.nbytes / best / 1e9


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """This machine's rate on a jitted n x n float32 matmul (2 n^3 FLOP), best of ``repeats``: the
    practical compute peak that a step's achieved FLOP/s is compared with."""
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32)
    return 2 * n**3 / _best_seconds(jax.jit(lambda x: x @ x), a, repeats) / 1e9


def _best_seconds(jitted, x, repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``jitted(x)`` after one warm-up call."""
    import jax

    jax.block_until_ready(jitted(x))
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(jitted(x))
        best = min(best, time.perf_counter() - start)
    return best


def jax_copy_bandwidth_gbs(nbytes: int = 256 * 2**20, repeats: int = 10) -> float:
    """Bandwidth (GB/s, read + written) of a jitted elementwise op on a buffer beyond the caches,
    with all of XLA's threads: the memory roof of a step.

    The input is donated, so every call writes into the buffer it reads, as a step's fusions
    write into XLA's preallocated temporaries; with a fresh output per call the time is mostly
    the kernel's first touch of new pages (several times slower here)."""
    import jax
    import jax.numpy as jnp

    scale = jax.jit(lambda v: v * 1.0001, donate_argnums=0)
    x = jax.block_until_ready(scale(jnp.ones((nbytes // 4,), jnp.float32)))
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        x = jax.block_until_ready(scale(x))
        best = min(best, time.perf_counter() - start)
    return 2 * x.nbytes / best / 1e9


def compiled_cost(compiled) -> tuple[float, float]:
    """(FLOPs, bytes accessed) of a compiled JAX program from XLA's cost analysis (NaN if absent)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per program
        cost = cost[0] if cost else {}
    cost = cost or {}
    return float(cost.get("flops", math.nan)), float(cost.get("bytes accessed", math.nan))


def count_conv_flops(jaxpr) -> float:
    """FLOPs of every convolution in a jaxpr, sub-jaxprs included, counted from the shapes:
    2 x output elements x input features per group x kernel window. A hand count of what the
    networks and their gradients convolve; it counts the multiplications with the zeros of the
    padding and of dilated inputs (backward convolutions), so it bounds XLA's count from above."""
    import jax

    total = 0.0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            lhs, rhs = (v.aval for v in eqn.invars)
            out = eqn.outvars[0].aval
            dn = eqn.params["dimension_numbers"]
            rhs_spec = dn.rhs_spec  # (out feature, in feature, spatial...)
            in_features = rhs.shape[rhs_spec[1]]
            window = math.prod(rhs.shape[d] for d in rhs_spec[2:])
            total += 2.0 * math.prod(out.shape) * in_features * window
        for param in eqn.params.values():
            for sub in (param if isinstance(param, (list, tuple)) else (param,)):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    total += count_conv_flops(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    total += count_conv_flops(sub)
    return total


def bandwidth_floor_ms(nbytes: float, bandwidth_gbs: float) -> float:
    """Time to move ``nbytes`` (read + written) at ``bandwidth_gbs``: no kernel can beat it."""
    return nbytes / (bandwidth_gbs * 1e9) * 1e3


@dataclass
class Row:
    """One benchmark result; ``ratio`` = hrjax_ms / reference_ms (NaN without a reference)."""

    name: str
    shape: str
    hrjax_ms: float
    reference_ms: float = math.nan
    floor_ms: float = math.nan
    reference: str = ""
    extra: dict = field(default_factory=dict)  # e.g. FLOPs, bytes, fractions of the machine's peaks

    @property
    def ratio(self) -> float:
        if not (self.reference_ms > 0):
            return math.nan
        return self.hrjax_ms / self.reference_ms

    def as_json(self) -> dict:
        """Row as a JSON object with at least name, shape, hrjax_ms, reference_ms, ratio."""
        out = asdict(self)
        out.update(out.pop("extra"))
        out["ratio"] = self.ratio
        # JSON has no NaN: missing numbers become null.
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def format_table(rows: Sequence[Row]) -> str:
    """Plain-text table of the rows."""
    header = ("name", "shape", "hrjax ms", "ref ms", "ratio", "floor ms", "reference")
    body = [
        (
            r.name,
            r.shape,
            _fmt(r.hrjax_ms),
            _fmt(r.reference_ms),
            _fmt(r.ratio, 3),
            _fmt(r.floor_ms, 3),
            r.reference or "-",
        )
        for r in rows
    ]
    widths = [max(len(str(c)) for c in col) for col in zip(header, *body)]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(line, widths)) for line in (header, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_json(path: str | os.PathLike, rows: Iterable[Row]) -> None:
    """Write the rows as a JSON list of objects (keys: name, shape, hrjax_ms, reference_ms, ratio, ...)."""
    with open(path, "w") as f:
        json.dump([r.as_json() for r in rows], f, indent=2)
        f.write("\n")


def report(rows: Sequence[Row], json_path: str | os.PathLike | None, *, notes: Sequence[str] = (),
           shown: Sequence[Row] | None = None) -> int:
    """End of a benchmark run: the table of ``shown`` (default all rows), the notes, the JSON file.

    Returns 0, the script's exit status.
    """
    print()
    print(format_table(rows if shown is None else shown))
    if notes:
        print("\n".join(notes))
    if json_path:
        write_json(json_path, rows)
    return 0


def machine_summary() -> str:
    """One line describing where the numbers were measured."""
    import platform

    import jax

    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"jax {jax.__version__} on {jax.default_backend()}"
    )

"""The benchmarks' one timer, and the line naming the machine every number was measured on.

``interleaved(candidates)`` times several zero-argument callables (close over the inputs)
against each other: warm-up calls first (the first calls compile and fill caches), then rounds
that call every candidate once, in the given order on even rounds and in reverse on odd ones,
so that the load of a shared machine, and whatever one candidate leaves in the caches for the
next, falls on all of them alike. Each call is timed with its result blocked on
(``jax.block_until_ready``: asynchronous dispatch cannot hide work; NumPy and PyTorch CPU
results are synchronous and pass through). A ``Timing`` per candidate holds every timed call;
its median and spread (interquartile range) are in milliseconds.

``once(fn)`` times one call of a phase that runs once (tracing, compiling, a subprocess, a
throughput loop). ``machine()`` is the line every benchmark prints at the top of its output:
the project rule is that every ratio is stated with the machine it was measured on.

    from benchmarks.timing import interleaved, machine
    print(machine())
    ours, ref = interleaved([lambda: f(x), lambda: g(x)], warmup=2, repeats=10, min_time_s=1.0)
    print(f"{ours.median_ms:.2f} ms (spread {ours.spread_ms:.2f}) against {ref.median_ms:.2f} ms")
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

Candidate = Callable[[], Any]


@dataclass(frozen=True)
class Timing:
    """Wall-clock times (ms) of one candidate's timed calls; NaN statistics when it was not timed."""

    times_ms: tuple[float, ...] = ()

    @property
    def runs(self) -> int:
        return len(self.times_ms)

    @property
    def median_ms(self) -> float:
        return statistics.median(self.times_ms) if self.times_ms else math.nan

    @property
    def min_ms(self) -> float:
        return min(self.times_ms) if self.times_ms else math.nan

    @property
    def max_ms(self) -> float:
        return max(self.times_ms) if self.times_ms else math.nan

    @property
    def spread_ms(self) -> float:
        """The interquartile range (75th minus 25th percentile); 0 for a single run."""
        if len(self.times_ms) < 2:
            return 0.0 if self.times_ms else math.nan
        q1, _, q3 = statistics.quantiles(self.times_ms, n=4, method="inclusive")
        return q3 - q1

    def stat(self, name: str) -> float:
        """``median`` or ``min`` (the best case, for a shared and noisy machine)."""
        if name not in ("median", "min"):
            raise ValueError(f"stat must be median or min, not {name!r}")
        return self.min_ms if name == "min" else self.median_ms


def _blocker() -> Callable[[Any], Any]:
    """``jax.block_until_ready``, looked up once (outside the timed calls); without JAX, identity."""
    try:
        import jax
    except ImportError:  # pragma: no cover - jax is a dependency
        return lambda result: result
    return jax.block_until_ready


def interleaved(
    candidates: Sequence[Candidate | None] | Mapping[str, Candidate | None],
    *,
    warmup: int = 2,
    repeats: int = 10,
    min_time_s: float = 0.0,
    max_rounds: int = 1000,
) -> list[Timing] | dict[str, Timing]:
    """Times the candidates round by round; returns a ``Timing`` for each, in their order.

    ``candidates``: zero-argument callables, as a sequence (returns a list) or a mapping from
    names (returns a dict with the same keys); a ``None`` entry is not called and gets an empty
    ``Timing`` (NaN statistics). ``warmup`` untimed rounds, then at least ``repeats`` timed
    rounds, continuing while less than ``min_time_s`` seconds of wall time have passed since the
    first timed round, up to ``max_rounds`` rounds in all (never fewer than ``repeats``). Each round calls every candidate once,
    alternating the order: as given on even rounds, reversed on odd ones.
    """
    names = list(candidates) if isinstance(candidates, Mapping) else list(range(len(candidates)))
    fns = [candidates[name] for name in names]
    live = [i for i, fn in enumerate(fns) if fn is not None]
    block = _blocker()
    for _ in range(warmup):
        for i in live:
            block(fns[i]())
    times: dict[int, list[float]] = {i: [] for i in live}
    limit = max(repeats, max_rounds)
    started = time.perf_counter()
    rounds = 0
    while live and rounds < limit and (rounds < repeats or time.perf_counter() - started < min_time_s):
        for i in (live if rounds % 2 == 0 else live[::-1]):
            start = time.perf_counter()
            block(fns[i]())
            times[i].append((time.perf_counter() - start) * 1e3)
        rounds += 1
    timings = [Timing(tuple(times.get(i, ()))) for i in range(len(fns))]
    return dict(zip(names, timings)) if isinstance(candidates, Mapping) else timings


def once(fn: Candidate) -> tuple[Any, float]:
    """(result, seconds) of one call of ``fn``, its result blocked on."""
    block = _blocker()
    start = time.perf_counter()
    result = block(fn())
    return result, time.perf_counter() - start


def _cpuinfo() -> tuple[str, set[str]]:
    """(CPU model, instruction-set flags) from /proc/cpuinfo; ("", set()) where it is absent.

    On x86 the model carries the family and model numbers, which tell CPU generations apart
    where the name does not (a virtual machine's "AMD EPYC" is a Zen 2, 3 or 4: family 23, 25
    with model 1, 25 with model 17)."""
    model, flags, numbers = "", set(), {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if not model and key in ("model name", "cpu model", "hardware"):
                    model = value.strip()
                elif not flags and key in ("flags", "features"):
                    flags = set(value.split())
                elif key in ("cpu family", "model") and key not in numbers:
                    numbers[key] = value.strip()
                if not line.strip() and model:
                    break  # the first processor's block is enough
    except OSError:  # not Linux
        pass
    if model and len(numbers) == 2:
        model += f", family {numbers['cpu family']} model {numbers['model']}"
    return model, flags


def machine() -> str:
    """One line naming where the numbers were measured: the CPU model (/proc/cpuinfo), whether it
    has AVX2 and AVX-512, the cores this process may use, the jax and jaxlib versions and the
    default backend."""
    import jax

    model, flags = _cpuinfo()
    model = model or platform.processor() or platform.machine()
    simd = ", ".join(f"{name} {'yes' if flag in flags else 'no'}"
                     for name, flag in (("AVX2", "avx2"), ("AVX-512", "avx512f"))) if flags else "flags unknown"
    total = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = total
    cores = f"{usable} cores" if usable == total else f"{usable} of {total} cores"
    try:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    except (ImportError, AttributeError):  # pragma: no cover - old jaxlib
        jaxlib_version = "?"
    return (f"{model} ({simd}), {cores}, jax {jax.__version__}, jaxlib {jaxlib_version} "
            f"on {jax.default_backend()}")

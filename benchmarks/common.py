"""Helpers shared by the benchmarks: the machine's peaks, cost counts, tables and JSON rows; and
where the real KITTI sample files are (the tests and the studies in experiments/ read them too).

Timing is ``benchmarks.timing`` (one interleaved timer, the machine line).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.timing import interleaved

REPO_ROOT = Path(__file__).resolve().parents[1]
KITTI_SAMPLES_ENV = "HRJAX_KITTI_SAMPLES"


def kitti_samples_dir() -> Path:
    """The folder of real KITTI sample files: $HRJAX_KITTI_SAMPLES, else ../shared/data/kitti_samples
    beside the checkout (never copied into the repository)."""
    env = os.environ.get(KITTI_SAMPLES_ENV)
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data" / "kitti_samples"


def load_average() -> str:
    """The 1-minute load average of the machine (noise indicator), as text."""
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:  # pragma: no cover
        return "?"


def copy_bandwidth_gbs(nbytes: int = 256 * 2**20, repeats: int = 10) -> float:
    """Measured memory copy bandwidth of this machine in GB/s (bytes read + bytes written).

    Copies a buffer well beyond the caches with NumPy (one thread) and reports the best of
    ``repeats``: an optimistic floor, which is what a bandwidth bound should be.
    """
    src = np.ones(nbytes // 8, dtype=np.float64)
    dst = np.empty_like(src)
    best_ms = interleaved([lambda: np.copyto(dst, src)], warmup=1, repeats=repeats, max_rounds=repeats)[0].min_ms
    return 2 * src.nbytes / (best_ms / 1e3) / 1e9


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """This machine's rate on a jitted n x n float32 matmul (2 n^3 FLOP), best of ``repeats``: the
    practical compute peak that a step's achieved FLOP/s is compared with."""
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32)
    square = jax.jit(lambda x: x @ x)
    best_ms = interleaved([lambda: square(a)], warmup=1, repeats=repeats, max_rounds=repeats)[0].min_ms
    return 2 * n**3 / (best_ms / 1e3) / 1e9


def jax_copy_bandwidth_gbs(nbytes: int = 256 * 2**20, repeats: int = 10) -> float:
    """Bandwidth (GB/s, read + written) of a jitted elementwise op on a buffer beyond the caches,
    with all of XLA's threads: the memory roof of a step.

    The input is donated, so every call writes into the buffer it reads, as a step's fusions
    write into XLA's preallocated temporaries; with a fresh output per call the time is mostly
    the kernel's first touch of new pages (several times slower here)."""
    import jax
    import jax.numpy as jnp

    scale = jax.jit(lambda v: v * 1.0001, donate_argnums=0)
    x = [jax.block_until_ready(scale(jnp.ones((nbytes // 4,), jnp.float32)))]

    def step():
        x[0] = scale(x[0])
        return x[0]

    best_ms = interleaved([step], warmup=0, repeats=repeats, max_rounds=repeats)[0].min_ms
    return 2 * x[0].nbytes / (best_ms / 1e3) / 1e9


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

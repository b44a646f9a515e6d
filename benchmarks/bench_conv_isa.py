"""Which instruction set XLA's CPU convolutions run on, and what a narrower one costs.

    python -m benchmarks.bench_conv_isa [--rounds 5] [--settings default AVX2 AVX eigen]

XLA lowers a convolution on CPU to Eigen's spatial convolution, a tensor contraction whose inner
matrix products Eigen hands to oneDNN's sgemm (its "custom contraction kernel") unless
``TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL`` is ``false`` or ``0``; oneDNN picks its code for the
CPU it runs on (AVX-512 where the CPU has it), and ``ONEDNN_MAX_CPU_ISA`` caps that choice.
Eigen's own kernel is compiled into jaxlib for one instruction set when jaxlib is built.

Each setting is an environment for a fresh process that times a few convolutions of the paper
and demo networks (the value and both gradients in one jitted ``jax.vjp``, medians); the
settings' processes alternate within each round (order reversed on odd rounds), and the table
gives each setting's median over rounds against ``default``. A setting that changes the time
shows that the choice it constrains is on the convolutions' path.

Settings: ``default`` (nothing set), ``AVX512`` / ``AVX2`` / ``AVX`` / ``SSE41``
(``ONEDNN_MAX_CPU_ISA``; a cap above the CPU's own set changes nothing), ``eigen``
(``TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL=false``: Eigen's kernel as built into jaxlib).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from benchmarks.common import REPO_ROOT, Row, report

SETTINGS = {
    "default": {},
    "AVX512": {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"},
    "AVX2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    "AVX": {"ONEDNN_MAX_CPU_ISA": "AVX"},
    "SSE41": {"ONEDNN_MAX_CPU_ISA": "SSE41"},
    "eigen": {"TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL": "false"},
}
# name: (batch, height, width, in channels, out channels), 3x3, stride 1, SAME
CONVS = {
    "paper layer1 64->64 at 32x104": (4, 32, 104, 64, 64),
    "paper layer3 256->256 at 8x26": (4, 8, 26, 256, 256),
    "demo layer1 16->16 at 16x48": (4, 16, 48, 16, 16),
    "demo decoder 32->16 at 32x96": (4, 32, 96, 32, 16),
}


def time_convs(repeats: int) -> dict[str, float]:
    """{conv name: median ms} of value + input and kernel gradients, in this process."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks.timing import interleaved

    out = {}
    for name, (n, h, w, c, o) in CONVS.items():
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(size=(n, h, w, c)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, c, o)), jnp.float32)

        def conv(x, k):
            return jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))

        @jax.jit
        def value_and_grads(x, k):
            y, vjp = jax.vjp(conv, x, k)
            return y, vjp(y)

        (timing,) = interleaved([lambda: value_and_grads(x, k)], warmup=2, repeats=repeats)
        out[name] = timing.median_ms
    return out


def measure_in_process(setting: str, repeats: int) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA",
                                                            "TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL")}
    env.update(SETTINGS[setting], JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_conv_isa", "--worker", str(repeats)],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", default=["default", "AVX2", "AVX", "eigen"], choices=sorted(SETTINGS))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per convolution per process")
    parser.add_argument("--worker", type=int, metavar="REPEATS", help=argparse.SUPPRESS)
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(time_convs(args.worker)))
        return 0
    from benchmarks.timing import machine

    print(machine(), flush=True)
    settings = ["default"] + [s for s in args.settings if s != "default"]
    results = {s: [] for s in settings}
    for r in range(args.rounds):
        for setting in (settings if r % 2 == 0 else settings[::-1]):
            results[setting].append(measure_in_process(setting, args.repeats))
        print(f"round {r + 1} of {args.rounds} done", flush=True)
    rows = []
    for name in CONVS:
        base = statistics.median(run[name] for run in results["default"])
        for setting in settings[1:]:
            ms = statistics.median(run[name] for run in results[setting])
            rows.append(Row(f"conv_isa/{setting}", name, ms, base, reference="default",
                            extra={"rounds_ms": [run[name] for run in results[setting]],
                                   "default_rounds_ms": [run[name] for run in results["default"]]}))
    notes = ["columns: 'hrjax ms' is the setting's median over rounds, 'ref ms' the default's, ratio the first "
             "over the second (value + both gradients, one convolution)",
             f"settings: {', '.join(f'{s} {SETTINGS[s]}' for s in settings)}"]
    return report(rows, args.json, notes=notes)


if __name__ == "__main__":
    sys.exit(main())

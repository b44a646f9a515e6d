"""Where the first call of a train step goes: tracing, lowering, XLA's compilation, the first run;
and what XLA compiler options do to the compile time and to the step time.

    python benchmarks/bench_compile.py [--row demo] [--option KEY=VALUE ...] [--repeats 5]

The step is ``bench_train_step.py``'s (``demo``: ``cpu_tiny``, quarter-width networks at 64x192,
M = 2 + augmentation). Each phase is timed once with ``time.perf_counter``; the lowered program's
size is its count of StableHLO operations. Every ``--option`` (a comma-free KEY=VALUE, several
separated by ``;``) compiles the same lowered program again with those options added to
hrjax's; the compiled variants' steps are then timed interleaved, one call of each per round.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_networks import time_interleaved  # noqa: E402
from bench_train_step import NAMED_ROWS  # noqa: E402
from common import machine_summary  # noqa: E402

from hrjax import xla_options  # noqa: E402
from train_steps import HrjaxStep  # noqa: E402


def _value(text: str):
    """"true"/"false" -> bool (XLA takes no other spelling of a bool), digits -> int, else text."""
    if text in ("true", "false"):
        return text == "true"
    return int(text) if text.lstrip("-").isdigit() else text


def parse_options(text: str) -> dict:
    """"A=1;B=true" -> {"A": 1, "B": True}."""
    return {key: _value(value) for key, value in (item.split("=", 1) for item in text.split(";") if item)}


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--row", default="demo", choices=sorted(NAMED_ROWS))
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE[;KEY=VALUE] per variant")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    config, m, aug, h, w = NAMED_ROWS[args.row]
    print(machine_summary(), f"| {args.row}: {config}, M = {m}, augmentation {aug}, {h}x{w}")
    hr = HrjaxStep(m, aug, h, w, config=config)
    traced, trace_s = timed(lambda: hr.step.trace(hr.state, hr.batch))
    lowered, lower_s = timed(traced.lower)
    ops = len(re.findall(r"= stablehlo\.|stablehlo\.\w+\s*\(", lowered.as_text()))
    print(f"trace {trace_s:.1f} s, lower {lower_s:.1f} s, {ops} StableHLO operations")
    variants = [("hrjax", {})] + [(text, parse_options(text)) for text in args.option]
    compiled = []
    base = xla_options.compiler_options()
    for name, options in variants:
        program, compile_s = timed(lambda: lowered.compile({**base, **options} or None))
        xla_options.release_host_heap()
        compiled.append(program)
        print(f"  {name}: compile {compile_s:.1f} s", flush=True)
    state = [hr.state]

    def step(program):
        def run():
            state[0], metrics = program(state[0], hr.batch)
            return metrics["loss"]
        return run

    _, first_s = timed(lambda: jax.block_until_ready(step(compiled[0])()))
    print(f"first run {first_s:.2f} s")
    ms = time_interleaved([step(p) for p in compiled], warmup=1, repeats=args.repeats)
    for (name, _), t in zip(variants, ms):
        print(f"  {name}: step {t:.0f} ms ({t / ms[0]:.2f}x hrjax's)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

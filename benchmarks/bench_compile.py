"""Where the first call of a train step goes: tracing, lowering, XLA's compilation, the first run;
and what XLA compiler options do to the compile time and to the step time.

    python -m benchmarks.bench_compile [--row demo] [--option KEY=VALUE ...] [--repeats 5]

The step is ``bench_train_step``'s (``demo``: ``cpu_tiny``, quarter-width networks at 64x192,
M = 2 + augmentation). Each phase is timed once (``benchmarks.timing.once``); the lowered
program's size is its count of StableHLO operations. Every ``--option`` (a comma-free KEY=VALUE,
several separated by ``;``) compiles the same lowered program again with those options added to
hrjax's; the compiled variants' steps are then timed interleaved, one call of each per round
(``benchmarks.timing.interleaved``).
"""

from __future__ import annotations

import argparse
import re
import sys

from benchmarks.bench_train_step import NAMED_ROWS
from benchmarks.timing import interleaved, machine, once
from benchmarks.train_steps import HrjaxStep
from hrjax import xla_options


def _value(text: str):
    """"true"/"false" -> bool (XLA takes no other spelling of a bool), digits -> int, else text."""
    if text in ("true", "false"):
        return text == "true"
    return int(text) if text.lstrip("-").isdigit() else text


def parse_options(text: str) -> dict:
    """"A=1;B=true" -> {"A": 1, "B": True}."""
    return {key: _value(value) for key, value in (item.split("=", 1) for item in text.split(";") if item)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--row", default="demo", choices=sorted(NAMED_ROWS))
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE[;KEY=VALUE] per variant")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    config, m, aug, h, w = NAMED_ROWS[args.row]
    print(machine(), f"| {args.row}: {config}, M = {m}, augmentation {aug}, {h}x{w}")
    hr = HrjaxStep(m, aug, h, w, config=config)
    traced, trace_s = once(lambda: hr.step.trace(hr.state, hr.batch))
    lowered, lower_s = once(traced.lower)
    ops = len(re.findall(r"= stablehlo\.|stablehlo\.\w+\s*\(", lowered.as_text()))
    print(f"trace {trace_s:.1f} s, lower {lower_s:.1f} s, {ops} StableHLO operations")
    variants = [("hrjax", {})] + [(text, parse_options(text)) for text in args.option]
    compiled = []
    base = xla_options.compiler_options()
    for name, options in variants:
        program, compile_s = once(lambda: lowered.compile({**base, **options} or None))
        xla_options.release_host_heap()
        compiled.append(program)
        print(f"  {name}: compile {compile_s:.1f} s", flush=True)
    state = [hr.state]

    def step(program):
        def run():
            state[0], metrics = program(state[0], hr.batch)
            return metrics["loss"]
        return run

    _, first_s = once(step(compiled[0]))
    print(f"first run {first_s:.2f} s")
    ms = [t.median_ms for t in interleaved([step(p) for p in compiled], warmup=1, repeats=args.repeats)]
    for (name, _), t in zip(variants, ms):
        print(f"  {name}: step {t:.0f} ms ({t / ms[0]:.2f}x hrjax's)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

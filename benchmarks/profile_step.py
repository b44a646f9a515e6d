"""Where the hrjax train step's time goes: JAX's profiler over a few steps, summed per HLO op.

    python -m benchmarks.profile_step [--rows M1 M2+aug] [--shape 128x416] [--steps 3] [--json FILE]

Each row builds the production step of ``benchmarks.bench_train_step`` (the paper's networks,
batch 4, one device, state donated), compiles it, runs one step, then records ``--steps`` steps with
``jax.profiler.trace``. The trace's events of the XLA CPU executor are named after the compiled
program's instructions (``convolution.12``, ``fusion.3``, ``custom-call.7``); each is put in a
category from the optimised HLO: convolutions (and fusions around one), the C++ kernels
(custom calls), reductions, copies and transposes, the rest of the elementwise work, and the
host callback. Per category: milliseconds per step (the events' durations summed, so work that
ran at the same time on both cores counts twice) and its share of the sum, beside the step's
wall time; then the instructions that took the most.

The convolutions run as tasks on Eigen's thread pool, which the trace does not name: their
thunks' events cover only the launch, so the convolutions' time is the worker threads' time
that no event covers (printed as "untraced"). Run it on an idle machine: with other work on the
cores, the wall time includes the waits.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

import jax

from benchmarks.timing import machine, once
from benchmarks.train_steps import HrjaxStep
from hrjax import xla_options

ROWS = {"M1": (1, False), "M2": (2, False), "M2+aug": (2, True)}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*[^=]*?\s([\w\-]+)\(", re.M)
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", re.M)


def hlo_categories(hlo_text: str) -> dict[str, str]:
    """{instruction name: category} of the top-level instructions of an optimised HLO module."""
    # The opcodes inside each computation (fusions call theirs by name).
    bodies: dict[str, list[str]] = {}
    current = None
    for line in hlo_text.splitlines():
        head = _COMPUTATION.match(line)
        if head:
            current = head.group(1)
            bodies[current] = []
            continue
        match = _INSTRUCTION.match(line)
        if match and current is not None:
            bodies[current].append(match.group(2))
    categories = {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name, opcode = match.groups()
        called = re.search(r"calls=%?([\w.\-]+)", line)
        inner = set(bodies.get(called.group(1), [])) if called else set()
        categories[name] = categorize(opcode, inner, line)
    return categories


_LAYOUT_OPS = {"copy", "transpose", "reverse", "reshape", "bitcast", "parameter"}


def categorize(opcode: str, inner: set[str], line: str) -> str:
    """One of a few categories for an instruction (``inner``: the opcodes of a fusion's body)."""
    if opcode == "convolution" or "convolution" in inner:
        return "convolution"
    if opcode == "custom-call":
        return "host callback" if "callback" in line or "host_function" in line else "C++ kernels"
    if opcode in _LAYOUT_OPS or (inner and inner <= _LAYOUT_OPS):
        return "copies, transposes"
    if opcode == "sort" or "sort" in inner:
        return "sort"
    if opcode == "dot" or "dot" in inner:
        return "matmul"
    if opcode in ("reduce", "reduce-window") or inner & {"reduce", "reduce-window"}:
        return "reductions"
    if opcode in ("scatter", "gather", "dynamic-slice", "dynamic-update-slice") or inner & {"scatter", "gather"}:
        return "gather, scatter"
    if opcode in ("while", "conditional", "call"):
        return "control flow"
    return "elementwise"


def trace_events(folder: str) -> tuple[list[dict], set]:
    """The complete events of the newest trace under ``folder``, and the (pid, tid) of XLA's
    Eigen worker threads."""
    files = glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)
    if not files:
        raise RuntimeError(f"no trace written under {folder}")
    with gzip.open(max(files, key=os.path.getmtime)) as f:
        events = json.load(f)["traceEvents"]
    workers = {(e.get("pid"), e.get("tid")) for e in events if e.get("ph") == "M"
               and e.get("name") == "thread_name" and "XLAEigen" in e.get("args", {}).get("name", "")}
    return [e for e in events if e.get("ph") == "X"], workers


def profile(row: str, height: int, width: int, steps: int) -> dict:
    num_pose_nets, augment = ROWS[row]
    step = HrjaxStep(num_pose_nets, augment, height, width)
    compiled = step.step.lower(step.state, step.batch).compile()
    categories = hlo_categories(compiled.as_text())
    xla_options.release_host_heap()
    jax.block_until_ready(step())
    with tempfile.TemporaryDirectory() as folder:
        def traced_steps():
            with jax.profiler.trace(folder):
                for _ in range(steps):
                    jax.block_until_ready(step())

        wall_ms = once(traced_steps)[1] * 1e3 / steps
        events, workers = trace_events(folder)
    per_instruction: dict[str, float] = collections.defaultdict(float)
    for e in events:
        if e["name"] in categories and (e.get("pid"), e.get("tid")) in workers:
            per_instruction[e["name"]] += e.get("dur", 0.0) / 1e3 / steps
    per_category: dict[str, float] = collections.defaultdict(float)
    for name, ms in per_instruction.items():
        per_category[categories[name]] += ms
    top = sorted(per_instruction.items(), key=lambda kv: -kv[1])[:15]
    traced = sum(per_instruction.values())
    per_category["untraced (convolutions)"] = max(0.0, wall_ms * len(workers) - traced)
    return {"row": row, "shape": f"{height}x{width}", "wall_ms_per_step": wall_ms, "worker_threads": len(workers),
            "summed_ms_per_step": traced + per_category["untraced (convolutions)"],
            "categories_ms": dict(sorted(per_category.items(), key=lambda kv: -kv[1])),
            "top_instructions_ms": [(name, categories[name], ms) for name, ms in top]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="+", default=["M1"], choices=sorted(ROWS))
    parser.add_argument("--shape", default="128x416", help="HxW")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.shape.split("x"))
    print(machine())
    results = []
    for row in args.rows:
        result = profile(row, height, width, args.steps)
        results.append(result)
        total = result["summed_ms_per_step"]
        print(f"\n{row} {args.shape}: wall {result['wall_ms_per_step']:.0f} ms per step (under the "
              f"profiler) x {result['worker_threads']} worker threads = {total:.0f} thread-ms")
        for category, ms in result["categories_ms"].items():
            print(f"  {category:20s} {ms:8.1f} ms  {ms / total:6.1%}")
        print("  most expensive instructions:")
        for name, category, ms in result["top_instructions_ms"]:
            print(f"    {name:40s} {category:20s} {ms:8.1f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""One framework's train step in a process of its own, timed on request
(``benchmarks.bench_frameworks`` starts one per framework and alternates between them).

    python -m benchmarks.framework_worker {jax,torch} M HEIGHT WIDTH

Only the chosen framework is imported. The worker builds the step, runs the first call (for
JAX: the compile) and one warm-up step, then prints one JSON line ``{"ready": ..., "first_s":
..., "num_params": ..., "modules": [...]}`` with, for JAX, the machine line
(``benchmarks.timing.machine``) and, for torch, its version and thread count. After that it reads one command per line from
stdin: ``run N`` times N steps, each one blocked on, and prints ``{"times_ms": [...]}``;
``quit`` (or the end of stdin) ends it. Between commands it only waits on stdin, so its thread
pool sleeps while the other framework is timed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from benchmarks.train_steps import HrjaxStep, TorchStep


def build(framework: str, num_pose_nets: int, height: int, width: int):
    """(one step as a zero-argument callable that returns when the step's work is done, params)."""
    if framework == "jax":
        import jax

        from hrjax import xla_options

        step = HrjaxStep(num_pose_nets, False, height, width)
        step.step = step.step.lower(step.state, step.batch).compile()
        xla_options.release_host_heap()  # as the train loop does before its first step
        return (lambda: jax.block_until_ready(step())), step.num_params
    step = TorchStep(num_pose_nets, height, width)
    return step, step.num_params  # torch's CPU results are synchronous


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("framework", choices=("jax", "torch"))
    parser.add_argument("num_pose_nets", type=int, metavar="M")
    parser.add_argument("height", type=int, metavar="HEIGHT")
    parser.add_argument("width", type=int, metavar="WIDTH")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    run, num_params = build(args.framework, args.num_pose_nets, args.height, args.width)
    run()
    first_s = time.perf_counter() - started
    run()  # warm-up
    ready = {"ready": args.framework, "first_s": first_s, "num_params": num_params,
             "modules": sorted({"jax", "torch"} & set(sys.modules))}
    if args.framework == "jax":
        from benchmarks.timing import machine

        ready["machine"] = machine()
    else:
        import torch

        ready.update(version=torch.__version__, threads=torch.get_num_threads())
    print(json.dumps(ready), flush=True)
    for line in sys.stdin:
        command = line.split()
        if not command or command[0] == "quit":
            break
        if command[0] != "run" or len(command) != 2:
            print(json.dumps({"error": f"unknown command {line.strip()!r}"}), flush=True)
            continue
        # Timed here rather than with benchmarks.timing.interleaved: its blocker imports JAX,
        # which the torch worker must not hold (``run`` already returns when the step is done).
        times = []
        for _ in range(int(command[1])):
            began = time.perf_counter()
            run()
            times.append((time.perf_counter() - began) * 1e3)
        print(json.dumps({"times_ms": times}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

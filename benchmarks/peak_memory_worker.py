"""Peak resident memory of one train step configuration in a fresh process
(``benchmarks.bench_train_step --memory`` runs it once per framework and configuration).

    python -m benchmarks.peak_memory_worker {jax,torch} M AUGMENT HEIGHT WIDTH

Only the chosen framework is imported. Prints one JSON line: ``maxrss_gib``, the high-water mark
of resident memory (VmHWM) after 3 steps, and for JAX ``maxrss_after_compile_gib`` and XLA's
``xla_temp_gib`` / ``xla_argument_gib``. The JAX step is prepared as the train loop prepares it:
``xla_options.map_large_allocations`` before compiling, ``release_host_heap`` after.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys

from benchmarks.train_steps import HrjaxStep, TorchStep


def peak_rss_gib() -> float:
    """This process's resident-memory high-water mark (VmHWM), GiB; ru_maxrss where /proc is absent."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("framework", choices=("jax", "torch"))
    parser.add_argument("num_pose_nets", type=int, metavar="M")
    parser.add_argument("augment", type=int, choices=(0, 1), metavar="AUGMENT", help="1: with augmentation")
    parser.add_argument("height", type=int, metavar="HEIGHT")
    parser.add_argument("width", type=int, metavar="WIDTH")
    args = parser.parse_args(argv)
    framework, m, aug, h, w = args.framework, args.num_pose_nets, bool(args.augment), args.height, args.width
    out = {}
    if framework == "jax":
        import jax

        from hrjax import xla_options

        step = HrjaxStep(m, aug, h, w)
        xla_options.map_large_allocations()
        # Compile first, so that the compiler's own peak and the step's are told apart.
        compiled = step.step.lower(step.state, step.batch).compile()
        out["maxrss_after_compile_gib"] = peak_rss_gib()
        xla_options.release_host_heap()
        analysis = compiled.memory_analysis()
        if analysis is not None:
            out["xla_temp_gib"] = analysis.temp_size_in_bytes / 2**30
            out["xla_argument_gib"] = analysis.argument_size_in_bytes / 2**30
        step.step = compiled
        run = lambda: jax.block_until_ready(step())  # noqa: E731
    else:
        run = TorchStep(m, h, w)
    for _ in range(3):
        run()
    out["maxrss_gib"] = peak_rss_gib()
    out["modules"] = sorted({"jax", "torch"} & set(sys.modules))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

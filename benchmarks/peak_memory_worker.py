"""Peak resident memory of one train step configuration in a fresh process (bench_train_step.py
--memory runs it once per framework and configuration).

    python benchmarks/peak_memory_worker.py {jax,torch} M AUGMENT HEIGHT WIDTH

Only the chosen framework is imported. Prints one JSON line: ``maxrss_gib``, the high-water mark
of resident memory (VmHWM) after 3 steps, and for JAX ``maxrss_after_compile_gib`` and XLA's
``xla_temp_gib`` / ``xla_argument_gib``. The JAX step is prepared as the train loop prepares it:
``xla_options.map_large_allocations`` before compiling, ``release_host_heap`` after.
"""

from __future__ import annotations

import json
import os
import resource
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from train_steps import HrjaxStep, TorchStep  # noqa: E402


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


def main(framework: str, num_pose_nets: str, augment: str, height: str, width: str) -> int:
    m, aug, h, w = int(num_pose_nets), bool(int(augment)), int(height), int(width)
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
    elif framework == "torch":
        run = TorchStep(m, h, w)
    else:
        raise SystemExit(f"framework must be jax or torch, not {framework!r}")
    for _ in range(3):
        run()
    out["maxrss_gib"] = peak_rss_gib()
    out["modules"] = sorted({"jax", "torch"} & set(sys.modules))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:6]))

"""What JAX's persistent compilation cache and hrjax's trace cache do for the start of ``hrjax
train``, its resume, ``hrjax predict`` and ``hrjax demo``: wall time of each command with empty
caches, with the caches the first run filled (``HRJAX_TRACE_CACHE=1``), with the compilation
cache alone (the default: every process traces its step) and with both off
(``HRJAX_COMPILATION_CACHE=0``).

    python -m benchmarks.bench_startup [--config cpu_small] [--steps 2] [--json FILE]

Each command runs in a fresh process with its own ``HRJAX_CACHE_DIR`` (a temporary folder; the
C++ kernels are built there once, before the timed runs). ``cpu_small`` is the paper's networks
at 128x416 with M = 2 and augmentation, whose train step takes the longest to compile.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.timing import machine, once


def run(args: list[str], env: dict) -> float:
    """Seconds of ``python -m hrjax ARGS`` in a fresh process (``benchmarks.timing.once``)."""
    done, seconds = once(lambda: subprocess.run([sys.executable, "-m", "hrjax", *args], env=env,
                                                capture_output=True, text=True))
    if done.returncode != 0:
        raise SystemExit(f"hrjax {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu_small")
    parser.add_argument("--steps", type=int, default=2, help="steps of the first run; the resume adds as many")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    print(machine())
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = dict(os.environ)
        base.pop("JAX_COMPILATION_CACHE_DIR", None)
        modes = {"on": {"HRJAX_TRACE_CACHE": "1"}, "compilation cache only": {"HRJAX_TRACE_CACHE": "0"},
                 "off": {"HRJAX_COMPILATION_CACHE": "0"}}
        for index, (mode, switches) in enumerate(modes.items()):
            folder = tmp / f"cache{index}"
            subprocess.run([sys.executable, "-m", "hrjax.kernels", "build"], env=dict(base, HRJAX_CACHE_DIR=str(folder)),
                           check=True, capture_output=True)
            env = {**base, "HRJAX_CACHE_DIR": str(folder), "HRJAX_COMPILATION_CACHE": "1", **switches}
            work = tmp / f"run{index}"
            train = ["train", "--config", args.config, "--no-progress",
                     "--set", "data.synthetic_frames=12", "data.synthetic_sequences=1", f"data.root={work}/synthetic"]
            times = {
                "train (first start, empty cache)": run([*train, "--workdir", str(work), "--steps", str(args.steps)], env),
                "train (the same run, another work directory)": run(
                    [*train, "--workdir", str(tmp / f"again{index}"), "--steps", str(args.steps)], env),
                "train (resume)": run([*train, "--workdir", str(work), "--steps", str(2 * args.steps)], env),
            }
            frames = work / "synthetic" / "sequences" / "00" / "image_2"
            predict = ["predict", "--checkpoint", str(work), "--images", str(frames), "--limit", "8",
                       "--out", str(tmp / f"pred{index}"), "--no-progress"]
            times["predict (first)"] = run(predict, env)
            times["predict (again)"] = run(predict, env)
            demo = ["demo", "--steps", str(args.steps), "--test-frames", "8", "--eval-every", "0", "--no-progress",
                    "--set", "data.synthetic_frames=10", "data.synthetic_sequences=1"]
            times["demo (first)"] = run([*demo, "--workdir", str(tmp / f"demo1_{index}")], env)
            times["demo (another work directory)"] = run([*demo, "--workdir", str(tmp / f"demo2_{index}")], env)
            results[f"caches {mode}"] = times
            print(f"caches {mode}: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()), flush=True)
    columns = list(results)
    print("\n| command | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
    for key in results[columns[0]]:
        print(f"| {key} | " + " | ".join(f"{results[c][key]:.1f} s" for c in columns) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

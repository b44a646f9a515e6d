"""What JAX's persistent compilation cache does for the start of ``hrjax train``, its resume,
``hrjax predict`` and ``hrjax demo``: wall time of each command with an empty cache, with the
cache the first run filled, and with the cache off (``HRJAX_COMPILATION_CACHE=0``).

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
        subprocess.run([sys.executable, "-m", "hrjax.kernels", "build"], env=dict(base, HRJAX_CACHE_DIR=str(tmp / "on")),
                       check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "hrjax.kernels", "build"], env=dict(base, HRJAX_CACHE_DIR=str(tmp / "off")),
                       check=True, capture_output=True)
        for mode in ("on", "off"):
            env = dict(base, HRJAX_CACHE_DIR=str(tmp / mode), HRJAX_COMPILATION_CACHE="1" if mode == "on" else "0")
            work = tmp / f"run_{mode}"
            train = ["train", "--config", args.config, "--workdir", str(work), "--no-progress",
                     "--set", "data.synthetic_frames=12", "data.synthetic_sequences=1"]
            times = {
                "train (first start, empty cache)": run([*train, "--steps", str(args.steps)], env),
                "train (resume)": run([*train, "--steps", str(2 * args.steps)], env),
            }
            frames = work / "synthetic" / "sequences" / "00" / "image_2"
            predict = ["predict", "--checkpoint", str(work), "--images", str(frames), "--limit", "8",
                       "--out", str(tmp / f"pred_{mode}"), "--no-progress"]
            times["predict (first)"] = run(predict, env)
            times["predict (again)"] = run(predict, env)
            demo = ["demo", "--steps", str(args.steps), "--test-frames", "8", "--eval-every", "0", "--no-progress",
                    "--set", "data.synthetic_frames=10", "data.synthetic_sequences=1"]
            times["demo (first)"] = run([*demo, "--workdir", str(tmp / f"demo1_{mode}")], env)
            times["demo (another work directory)"] = run([*demo, "--workdir", str(tmp / f"demo2_{mode}")], env)
            results[f"cache {mode}"] = times
            print(f"cache {mode}: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()), flush=True)
    keys = list(results["cache on"])
    print("\n| command | cache on | cache off |\n|---|---|---|")
    for key in keys:
        print(f"| {key} | {results['cache on'][key]:.1f} s | {results['cache off'][key]:.1f} s |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

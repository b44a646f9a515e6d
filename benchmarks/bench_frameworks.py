"""The hrjax train step against PyTorch's, each framework alone in its own worker process,
alternating rounds.

    python -m benchmarks.bench_frameworks [--rows M1@128x416 ...] [--rounds 10] [--steps 2]

Two frameworks' thread pools in one process on a 2-core machine disturb each other: the M = 1
step at 128x416 measured 1.22x PyTorch interleaved in one process, 0.88x with each framework in
its own block of the same process, and about 1.0x with each alone in its own process (an AMD
EPYC Zen 4). Here each framework lives in a ``benchmarks.framework_worker`` process that imports
only it; the workers are built one after the other (no compile overlaps a timed step), then the
rounds alternate: round r times ``--steps`` steps of one worker, waits ``--settle`` seconds (so
that the other pool's spinning threads sleep), then ``--steps`` of the other, the order reversed
on odd rounds. Only one worker runs at a time; the parent imports neither framework.

Printed per row: each framework's median step (ms) and interquartile range over all timed steps,
the ratio of the medians, and the median and range of the per-round ratios (a round's hrjax
median over its torch median: paired, so slow drift of the machine falls on both). The machine
line (CPU model, AVX2 / AVX-512, cores, jax versions) comes first: every ratio holds for the
machine it was measured on.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

from benchmarks.common import REPO_ROOT, Row, load_average, report
from benchmarks.timing import Timing

# name: (M, height, width); the paper's networks without augmentation (torch has no counterpart)
ROWS = {"M1@128x416": (1, 128, 416), "M2@128x416": (2, 128, 416), "M1@64x96": (1, 64, 96),
        "M1@256x832": (1, 256, 832)}


class Worker:
    """A ``benchmarks.framework_worker`` process: built and warmed up when constructed."""

    def __init__(self, framework: str, num_pose_nets: int, height: int, width: int):
        self.framework = framework
        self.process = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.framework_worker", framework, str(num_pose_nets), str(height),
             str(width)], cwd=REPO_ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            self.ready = self._reply()
            if self.ready.get("modules") != [framework]:
                raise RuntimeError(f"the {framework} worker holds {self.ready.get('modules')}, not {framework} alone")
        except BaseException:
            self.process.kill()
            raise

    def _reply(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the {self.framework} worker ended (exit status {self.process.wait()})")
        return json.loads(line)

    def run(self, steps: int) -> list[float]:
        self.process.stdin.write(f"run {steps}\n")
        self.process.stdin.flush()
        return self._reply()["times_ms"]

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.write("quit\n")
            self.process.stdin.close()
            self.process.wait(timeout=60)


def alternate(workers: dict[str, Worker], rounds: int, steps: int, settle_s: float) -> dict[str, list[list[float]]]:
    """{framework: [times of round 0, round 1, ...]}: every round times each worker once, the
    order reversed on odd rounds, ``settle_s`` seconds of rest before each turn."""
    names = list(workers)
    times = {name: [] for name in names}
    for r in range(rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            time.sleep(settle_s)
            times[name].append(workers[name].run(steps))
    return times


def summarise(name: str, shape: str, times: dict[str, list[list[float]]], first_s: dict[str, float]) -> tuple[Row, str]:
    jax_all = Timing(tuple(t for round_ in times["jax"] for t in round_))
    torch_all = Timing(tuple(t for round_ in times["torch"] for t in round_))
    per_round = [statistics.median(a) / statistics.median(b) for a, b in zip(times["jax"], times["torch"])]
    row = Row(f"frameworks/{name}", shape, jax_all.median_ms, torch_all.median_ms,
              reference="torch eager, own process",
              extra={"jax_iqr_ms": jax_all.spread_ms, "torch_iqr_ms": torch_all.spread_ms,
                     "round_ratios": per_round, "first_call_s": first_s})
    note = (f"{name}: hrjax {jax_all.median_ms:.0f} ms (IQR {jax_all.spread_ms:.0f}), torch "
            f"{torch_all.median_ms:.0f} ms (IQR {torch_all.spread_ms:.0f}), ratio {row.ratio:.2f}; per round "
            f"{statistics.median(per_round):.2f} (range {min(per_round):.2f}-{max(per_round):.2f}, "
            f"{len(per_round)} rounds); first call hrjax {first_s['jax']:.1f} s, torch {first_s['torch']:.1f} s")
    return row, note


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="+", default=["M1@128x416"], choices=sorted(ROWS))
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=2, help="steps per worker per round")
    parser.add_argument("--settle", type=float, default=1.0, help="seconds of rest before each turn")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    rows, notes = [], []
    for name in args.rows:
        m, h, w = ROWS[name]
        workers = {}
        try:
            workers["jax"] = Worker("jax", m, h, w)  # built one after the other: no compile overlaps
            workers["torch"] = Worker("torch", m, h, w)
            if not rows:
                print(workers["jax"].ready["machine"], f"| torch {workers['torch'].ready['version']} "
                      f"({workers['torch'].ready['threads']} threads)", flush=True)
            load = load_average()
            times = alternate(workers, args.rounds, args.steps, args.settle)
        finally:
            for worker in workers.values():
                worker.close()
        row, note = summarise(name, f"4x{h}x{w}", times, {k: v.ready["first_s"] for k, v in workers.items()})
        note += f"; load before the rounds {load}"
        rows.append(row)
        notes.append(note)
        print(note, flush=True)
    return report(rows, args.json, notes=notes)


if __name__ == "__main__":
    sys.exit(main())

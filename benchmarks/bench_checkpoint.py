"""What a checkpoint costs the training loop: a synchronous save (``train.async_checkpoints=false``,
the loop waits for all of it) against the part of an asynchronous save that the loop waits for
(the copy to the host; Orbax writes the rest on a thread), for the train states of shipped configs.

    python -m benchmarks.bench_checkpoint [--configs cpu_test cpu_tiny paper_table3b_augmentation] [--repeats 5]

Rows: seconds per save (median), and the ratio synchronous / asynchronous-blocking in the same
run. A synchronous save costs ``checkpoint_every`` steps' time by this much per interval; what it
buys is the kill bound of docs/fault_tolerance.md (at most ``checkpoint_every`` steps lost).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks.timing import machine


def state_bytes(state) -> int:
    return sum(np.asarray(x).nbytes for x in jax.tree.leaves(state))


def time_save(config, state, directory: Path, asynchronous: bool) -> float:
    """Seconds the caller waits for one save (``save()`` returning), after a first save that
    creates the folders and warms Orbax up; each save starts with nothing in flight."""
    from hrjax.train.checkpoint import Checkpointer

    with Checkpointer(directory, keep=2, async_save=asynchronous) as checkpointer:
        for step in (1, 2):
            step_state = dataclasses.replace(state, step=jax.numpy.asarray(step, jax.numpy.int32))
            began = time.perf_counter()
            checkpointer.save(step_state, data_position=step, config=config)
            waited = time.perf_counter() - began
            checkpointer.wait()
    return waited


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["cpu_test", "cpu_tiny", "paper_table3b_augmentation"])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    from hrjax.config import load_config
    from hrjax.train.state import create_train_state, make_optimizer

    print(machine())
    print("| config | state MiB | synchronous save s | asynchronous, loop waits s | ratio |")
    print("|---|---|---|---|---|")
    for name in args.configs:
        config = load_config(name, ["model.pretrained_encoder=none"] if name.startswith("paper") else [])
        _, state = create_train_state(config, make_optimizer(config.optim))
        state = jax.device_get(state)
        with tempfile.TemporaryDirectory() as tmp:
            # interleaved by repeat: sync, async, sync, ... share the machine's load alike
            sync, asyn = [], []
            for r in range(args.repeats):
                sync.append(time_save(config, state, Path(tmp) / f"sync{r}", asynchronous=False))
                asyn.append(time_save(config, state, Path(tmp) / f"async{r}", asynchronous=True))
        s, a = statistics.median(sync), statistics.median(asyn)
        print(f"| {name} | {state_bytes(state) / 2**20:.1f} | {s:.3f} | {a:.3f} | {s / a:.1f}x |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

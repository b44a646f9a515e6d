"""hrjax train: train DepthNet and the PoseNet chain from a config in a work directory.

    hrjax train --config FILE [--set k=v ...] --workdir DIR [--steps N] [--devices N]

Trains on the data the config names (the synthetic world by default, rendered into
DIR/synthetic), shows a progress bar, appends DIR/metrics.jsonl, checkpoints into
DIR/checkpoints and resumes from the newest checkpoint there. The last line printed is
``final loss: X``. JAX is imported only after the arguments are read, so ``--devices N`` can
still fake N CPU devices.
"""

from __future__ import annotations

import argparse
import dataclasses

from hrjax.errors import HrjaxError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE",
                        help="config file or shipped config name (e.g. cpu_tiny)")
    parser.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                        metavar="KEY=VALUE", help="override config values, e.g. loss.geometry_weight=0.2")
    parser.add_argument("--workdir", required=True, metavar="DIR",
                        help="checkpoints, config.json and metrics.jsonl; resumes when it has checkpoints")
    parser.add_argument("--steps", type=int, metavar="N",
                        help="train until step N in total (default: train.num_steps of the config)")
    parser.add_argument("--devices", type=int, metavar="N",
                        help="data-parallel over N devices (on CPU: N fake devices; with several "
                             "processes, N per process); default all")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")


def run(args: argparse.Namespace) -> int:
    from hrjax.config import load_config

    config = load_config(args.config, args.overrides)
    if args.steps is not None:
        if args.steps < 0:
            raise HrjaxError(f"--steps {args.steps}: must be non-negative")
        config = config.replace(train=dataclasses.replace(config.train, num_steps=args.steps))

    # Before anything initialises a JAX backend.
    from hrjax.train import distributed

    if args.devices is not None:
        distributed.request_cpu_devices(args.devices)
    distributed.maybe_initialize_distributed()

    import jax

    from hrjax.train.loop import train

    # Several processes: --devices is the count per process, and the mesh spans them all.
    num_devices = args.devices if jax.process_count() == 1 else None
    result = train(config, args.workdir, num_devices=num_devices, progress=not args.no_progress,
                   manage_host_memory=True)
    if result.resumed_from is not None and result.resumed_from >= config.train.num_steps:
        print(f"{result.workdir}: already at step {result.step} (train.num_steps {config.train.num_steps})")
    print(f"final loss: {result.final_loss:.6g}")
    return 0

"""The ``hrjax`` command line.

Each subcommand lives in its own module under ``hrjax.commands`` and defines
``add_arguments(parser)`` and ``run(args) -> int``; its one-line help is in ``COMMANDS`` here.
Modules are imported only when their subcommand runs, so ``hrjax --help`` stays fast and does
not import JAX.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Sequence

from hrjax.errors import HrjaxError

# subcommand -> (module, one-line help). The help lives here so `hrjax --help` imports nothing.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("hrjax.commands.demo", "render the synthetic world, train a small model, write a report"),
    "train": ("hrjax.commands.train", "train DepthNet and the PoseNet chain from a config"),
    "predict": ("hrjax.commands.predict", "predict depth and the trajectory for a folder of frames"),
    "evaluate-depth": ("hrjax.commands.evaluate_depth", "evaluate depth (Eigen protocol) from predictions or a checkpoint"),
    "evaluate-pose": ("hrjax.commands.evaluate_pose", "evaluate trajectories (KITTI t_rel/r_rel, ATE, RPE)"),
    "make-synthetic": ("hrjax.commands.make_synthetic", "render the synthetic street in KITTI odometry layout"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="hrjax",
        description="Unsupervised depth and pose with hierarchical refinement and 6-DoF augmentation.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers = {}
    for name, (_, help_text) in COMMANDS.items():
        subparsers[name] = sub.add_parser(name, help=help_text, description=help_text)
    return parser, subparsers


def _load(name: str):
    module_name = COMMANDS[name][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            raise HrjaxError(f"'hrjax {name}' is not available in this version") from err
        raise


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subparsers = build_parser()
    # The subcommand's own arguments are added only once we know which one runs (lazy imports).
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        parser.parse_args(argv)  # prints help, or the usage error for an unknown command
        parser.print_help()
        return 0
    debug = "--debug" in argv
    try:
        module = _load(command)
        module.add_arguments(subparsers[command])
        args = parser.parse_args(argv)
        if command in ("demo", "train", "predict") or getattr(args, "checkpoint", None):
            from hrjax.compilation_cache import enable

            enable()  # restarts, resumes and predictions load the compiled programs
        return int(module.run(args) or 0)
    except HrjaxError as err:
        if debug:
            traceback.print_exc()
        print(f"hrjax {command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hrjax {command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

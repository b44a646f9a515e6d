"""``hrjax make-synthetic``: render the synthetic street in KITTI odometry layout."""

from __future__ import annotations

import argparse
import time


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (sequences/, poses/, synthetic.json)")
    parser.add_argument("--sequences", type=_positive, default=2, help="number of drives (default 2)")
    parser.add_argument("--frames", type=_positive, default=100, help="frames per drive, at least 2 (default 100)")
    parser.add_argument("--height", type=_positive, default=128, help="image height (default 128)")
    parser.add_argument("--width", type=_positive, default=416, help="image width (default 416)")
    parser.add_argument("--seed", type=int, default=0, help="world seed; output is a pure function of it (default 0)")
    parser.add_argument("--threads", type=_positive, default=None, help="render threads (default: up to 4 cores)")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hrjax.data.synthetic import write_dataset
    from hrjax.errors import HrjaxError

    if args.frames < 2:
        raise HrjaxError(f"--frames must be at least 2 (training uses consecutive pairs), got {args.frames}")
    total = args.sequences * args.frames
    start = time.perf_counter()
    with tqdm(total=total, unit="frame", desc="make-synthetic") as bar:
        out = write_dataset(args.out, args.sequences, args.frames, args.height, args.width, args.seed,
                            num_threads=args.threads, progress=bar.update)
    seconds = time.perf_counter() - start
    print(f"wrote {total} frames of {args.width}x{args.height} in {seconds:.1f} s to {out}")
    return 0

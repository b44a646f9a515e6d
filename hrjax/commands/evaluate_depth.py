"""hrjax evaluate-depth: Eigen-protocol depth metrics of saved predictions.

The per-image loop is `hrjax.eval.depth.evaluate_depth_pairs`, fed by an iterable of
(gt, prediction) pairs; a mode that runs a checkpoint only needs to yield its own pairs
(see `_pairs_from_files`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hrjax.errors import HrjaxError

HELP = "evaluate depth (Eigen protocol) from predictions or a checkpoint"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hrjax.eval.depth import CROPS, PRED_KINDS

    parser.add_argument(
        "--gt", required=True, help="ground truth: gt_depths.npz (key 'data') or a folder of KITTI 16-bit PNGs"
    )
    parser.add_argument("--pred", required=True, help="predictions: .npy / .npz of (N, H, W), in gt order")
    parser.add_argument(
        "--pred-kind", choices=PRED_KINDS, default="disparity", help="what --pred holds (default: disparity)"
    )
    parser.add_argument(
        "--crop",
        choices=CROPS,
        default="eigen",
        help="eigen/garg: Garg crop, gt in (min, max); none: whole image; benchmark: all gt > 0",
    )
    parser.add_argument(
        "--no-median-scaling", action="store_true", help="do not rescale each prediction by its median ratio"
    )
    parser.add_argument(
        "--scale", type=float, default=1.0, help="multiply predicted depths first (e.g. 5.4 for stereo models)"
    )
    parser.add_argument("--min-depth", type=float, default=1e-3)
    parser.add_argument("--max-depth", type=float, default=80.0)
    parser.add_argument("--json", metavar="OUT", help="write the mean metrics to this JSON file")


def _pairs_from_files(args: argparse.Namespace):
    from hrjax.eval.depth_io import load_gt_depths, load_predictions

    gts = load_gt_depths(args.gt)
    preds = load_predictions(args.pred)
    if len(gts) != len(preds):
        raise HrjaxError(f"{args.pred}: {len(preds)} predictions for {len(gts)} ground-truth maps in {args.gt}")
    return zip(gts, preds), len(gts)


def run(args: argparse.Namespace) -> int:
    from hrjax.eval.depth import METRIC_NAMES, evaluate_depth_pairs

    if not args.min_depth < args.max_depth:
        raise HrjaxError(f"--min-depth {args.min_depth} must be below --max-depth {args.max_depth}")
    options = dict(
        pred_kind=args.pred_kind,
        crop=args.crop,
        median_scaling=not args.no_median_scaling,
        scale=args.scale,
        min_depth=args.min_depth,
        max_depth=args.max_depth,
    )
    pairs, total = _pairs_from_files(args)
    result = evaluate_depth_pairs(pairs, **options, progress=True, total=total)
    mean = result.mean
    if not args.no_median_scaling:
        print(f" Scaling ratios | med: {mean['ratio_median']:0.3f} | std: {mean['ratio_std']:0.3f}")
    print("  " + " | ".join(f"{name:>8}" for name in METRIC_NAMES))
    print("  " + " | ".join(f"{mean[name]:8.3f}" for name in METRIC_NAMES))
    print(f"  ({mean['num_images']} images)")
    if args.json:
        report = {**mean, "gt": str(args.gt), "pred": str(args.pred), **options}
        try:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        except OSError as err:
            raise HrjaxError(f"{args.json}: cannot write ({err})") from None
        print(f"metrics written to {args.json}")
    return 0

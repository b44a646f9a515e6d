"""hrjax evaluate-depth: Eigen-protocol depth metrics of saved predictions or of a checkpoint.

    hrjax evaluate-depth --gt gt_depths.npz --pred disps.npy
    hrjax evaluate-depth --checkpoint DIR --data kitti_raw --root RAW --split test_files.txt [--gt gt_depths.npz]
    hrjax evaluate-depth --checkpoint DIR --data synthetic --root SYN --sequence 00

With --checkpoint the model of DIR's newest checkpoint predicts the disparity of every frame
(at the config's size; resized to the ground truth as Monodepth2 does). Ground truth: --gt
(gt_depths.npz in split order, or a folder of KITTI 16-bit PNGs); without it, kitti_raw
projects each frame's velodyne scan (ROOT/<drive>/velodyne_points/data/<frame>.bin) and the
synthetic world uses its exact depth.

The per-image loop is `hrjax.eval.depth.evaluate_depth_pairs`, fed by an iterable of
(gt, prediction) pairs; a mode that runs a checkpoint only needs to yield its own pairs
(see `_pairs_from_files`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hrjax.errors import HrjaxError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hrjax.eval.depth import CROPS, PRED_KINDS

    parser.add_argument(
        "--gt", help="ground truth: gt_depths.npz (key 'data') or a folder of KITTI 16-bit PNGs"
    )
    parser.add_argument("--pred", help="predictions: .npy / .npz of (N, H, W), in gt order")
    parser.add_argument("--checkpoint", metavar="DIR",
                        help="instead of --pred: run the model of this work directory on --data")
    parser.add_argument("--data", choices=("kitti_raw", "synthetic", "kitti_odom", "folder"), default="kitti_raw",
                        help="with --checkpoint: the dataset layout of --root (default kitti_raw)")
    parser.add_argument("--root", metavar="DIR", help="with --checkpoint: the dataset root (or the image folder)")
    parser.add_argument("--split", metavar="FILE",
                        help="with --data kitti_raw: the split file of 'folder frame side' lines (e.g. the Eigen "
                        "test_files.txt)")
    parser.add_argument("--sequence", metavar="XX", help="with --data synthetic / kitti_odom: the sequence")
    parser.add_argument("--intrinsics", metavar="FILE", help="with --data folder: the intrinsics file")
    parser.add_argument("--limit", type=int, metavar="N", help="with --checkpoint: only the first N frames")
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


def _gt_source(args: argparse.Namespace, reader, total: int):
    """A function frame index -> (H, W) ground-truth depth, for the frames of ``reader``."""
    from hrjax.eval.depth_io import load_gt_depths

    if args.gt:
        gts = load_gt_depths(args.gt)
        if len(gts) < total:
            raise HrjaxError(f"{args.gt}: {len(gts)} ground-truth maps for {total} frames")
        return lambda i: gts[i]
    if args.data == "synthetic":
        from hrjax.data import read_depth

        return lambda i: read_depth(args.root, args.sequence, i)
    if args.data == "kitti_raw":
        from hrjax.eval.velodyne import generate_depth_map

        def velodyne(i):
            image = Path(reader.paths[i])
            drive = image.parents[2]  # DATE/DRIVE/image_0X/data/FRAME.png
            velo = drive / "velodyne_points" / "data" / f"{image.stem}.bin"
            if not velo.is_file():
                raise HrjaxError(f"frame {image}: no velodyne scan {velo}; give --gt gt_depths.npz")
            return generate_depth_map(drive.parent, velo, cam=int(image.parents[1].name[-1]))

        return velodyne
    raise HrjaxError(f"--data {args.data} has no depth ground truth of its own; give --gt")


def _pairs_from_checkpoint(args: argparse.Namespace):
    """Lazily yields (gt, predicted disparity) for the frames of --data, and their number."""
    from hrjax.data import make_frame_reader
    from hrjax.inference import load_predictor, read_run_config

    if args.pred:
        raise HrjaxError("give either --pred (saved predictions) or --checkpoint (a work directory), not both")
    if not args.root:
        raise HrjaxError("--checkpoint needs --root (the dataset root or image folder)")
    if args.data == "kitti_raw" and not args.split:
        raise HrjaxError("--data kitti_raw needs --split FILE (e.g. splits/eigen/test_files.txt)")
    if args.data in ("synthetic", "kitti_odom") and args.sequence is None:
        raise HrjaxError(f"--data {args.data} needs --sequence")
    if args.limit is not None and args.limit < 1:
        raise HrjaxError(f"--limit {args.limit}: must be at least 1")
    config = read_run_config(args.checkpoint)
    reader = make_frame_reader(args.data, args.root, config.data.height, config.data.width, sequence=args.sequence,
                               split_file=args.split, intrinsics_file=args.intrinsics)
    total = len(reader) if args.limit is None else min(args.limit, len(reader))
    gt_of = _gt_source(args, reader, total)
    predictor = load_predictor(args.checkpoint, config=config)

    def pairs():
        for indices, _, depths, _ in _depth_batches(predictor, reader, total):
            for index, depth in zip(indices, depths):
                yield gt_of(int(index)), 1.0 / depth

    return pairs(), total


def _depth_batches(predictor, reader, total: int):
    """(indices, images, depths, None) per batch: depth only (no poses for a depth evaluation)."""
    for images, _, indices in reader.batches(predictor.batch_size):
        keep = indices < total
        if not keep.any():
            return
        yield indices[keep], images[keep], predictor.predict_depth(images[keep]), None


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
    if args.checkpoint:
        if args.pred_kind != "disparity":
            raise HrjaxError("--pred-kind does not apply to --checkpoint (the model predicts disparity)")
        pairs, total = _pairs_from_checkpoint(args)
    elif args.gt and args.pred:
        pairs, total = _pairs_from_files(args)
    else:
        raise HrjaxError("give --gt and --pred (saved predictions), or --checkpoint DIR with --data and --root")
    result = evaluate_depth_pairs(pairs, **options, progress=True, total=total)
    mean = result.mean
    if not args.no_median_scaling:
        print(f" Scaling ratios | med: {mean['ratio_median']:0.3f} | std: {mean['ratio_std']:0.3f}")
    print("  " + " | ".join(f"{name:>8}" for name in METRIC_NAMES))
    print("  " + " | ".join(f"{mean[name]:8.3f}" for name in METRIC_NAMES))
    print(f"  ({mean['num_images']} images)")
    if args.json:
        report = {**mean, "gt": str(args.gt), "pred": str(args.pred), **options}
        if args.checkpoint:
            report.update(checkpoint=str(args.checkpoint), data=args.data, root=str(args.root),
                          split=args.split, sequence=args.sequence)
        try:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        except OSError as err:
            raise HrjaxError(f"{args.json}: cannot write ({err})") from None
        print(f"metrics written to {args.json}")
    return 0

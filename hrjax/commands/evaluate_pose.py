"""hrjax evaluate-pose: KITTI t_rel / r_rel, ATE and RPE of a trajectory file or of a checkpoint.

    hrjax evaluate-pose --gt poses/09.txt --pred 09.txt [--align 7dof]
    hrjax evaluate-pose --checkpoint DIR --data kitti_odom --root ROOT --sequence 09 [--align 7dof]

With --checkpoint the model of DIR's newest checkpoint predicts the motion of every pair of
consecutive frames of the sequence (the whole PoseNet chain), the motions are chained into a
trajectory (frame 0 at the origin) and evaluated against ROOT/poses/XX.txt (or --gt). A drive
shorter than the shortest KITTI segment (100 m), on either path, gets ATE, RPE and the 5-frame
ATE, and the report says which KITTI metrics were skipped and why.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hrjax.errors import HrjaxError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hrjax.eval.odometry import ALIGN_MODES

    parser.add_argument("--gt", help="ground-truth poses, KITTI rows (e.g. poses/09.txt); with --checkpoint "
                        "the default is ROOT/poses/XX.txt")
    parser.add_argument(
        "--pred", help="predicted poses: 12 numbers per row, or 13 with a leading frame index"
    )
    parser.add_argument("--checkpoint", metavar="DIR",
                        help="instead of --pred: run the model of this work directory on --data/--root/--sequence")
    parser.add_argument("--data", choices=("kitti_odom", "synthetic"), default="kitti_odom",
                        help="with --checkpoint: the dataset layout of --root (default kitti_odom)")
    parser.add_argument("--root", metavar="DIR", help="with --checkpoint: the folder holding sequences/ and poses/")
    parser.add_argument("--sequence", metavar="XX", help="with --checkpoint: the sequence to run (e.g. 09)")
    parser.add_argument("--limit", type=int, metavar="N", help="with --checkpoint: only the first N frames")
    parser.add_argument("--save-trajectory", metavar="OUT.txt",
                        help="with --checkpoint: write the predicted trajectory (KITTI rows)")
    parser.add_argument(
        "--align",
        choices=ALIGN_MODES,
        default="none",
        help="alignment of the prediction (kitti-odom-eval): none, scale (least squares), "
        "scale_7dof (scale of a Umeyama fit), 7dof (Umeyama with scale), 6dof (without scale)",
    )
    parser.add_argument("--json", metavar="OUT", help="write the metrics to this JSON file")
    parser.add_argument("--plot", metavar="OUT.png", help="write trajectories and per-length errors to a PNG")
    parser.add_argument(
        "--no-rebase",
        action="store_true",
        help="keep both world frames instead of re-basing them to the prediction's first frame (evo's convention)",
    )


def _checkpoint_trajectory(args: argparse.Namespace):
    """(gt poses (M, 4, 4), predicted poses (N, 4, 4), frame indices (N,), label) from a checkpoint."""
    import numpy as np

    from hrjax.data import make_frame_reader
    from hrjax.eval.trajectory_io import load_trajectory, save_trajectory
    from hrjax.inference import load_predictor, predict_sequence, read_run_config

    if args.pred:
        raise HrjaxError("give either --pred (a trajectory file) or --checkpoint (a work directory), not both")
    if not args.root or args.sequence is None:
        raise HrjaxError("--checkpoint needs --root (the folder with sequences/ and poses/) and --sequence")
    if args.limit is not None and args.limit < 2:
        raise HrjaxError(f"--limit {args.limit}: a trajectory needs at least 2 frames")
    config = read_run_config(args.checkpoint)
    reader = make_frame_reader(args.data, args.root, config.data.height, config.data.width, sequence=args.sequence)
    if args.gt:
        gt = load_trajectory(args.gt).poses
    elif reader.poses is not None:
        gt = np.asarray(reader.poses)
    else:
        raise HrjaxError(f"{args.root}: no poses/{args.sequence}.txt for sequence {args.sequence}; give --gt FILE")
    total = len(reader) if args.limit is None else min(args.limit, len(reader))
    if len(gt) < total:
        raise HrjaxError(f"{args.gt or args.root}: {len(gt)} ground-truth poses for {total} frames")
    predictor = load_predictor(args.checkpoint, config=config)
    prediction = predict_sequence(predictor, reader, keep_depths=False, limit=total, progress=True)
    if args.save_trajectory:
        try:
            save_trajectory(args.save_trajectory, prediction.poses)
        except OSError as err:
            raise HrjaxError(f"--save-trajectory {args.save_trajectory}: cannot write ({err})") from None
    label = f"{args.checkpoint} (step {predictor.step}) on {args.root} sequence {args.sequence}"
    return gt, prediction.poses, np.arange(total), label


def _short_report(args, gt_poses, pred_poses, frame_indices, label: str) -> int:
    """What a drive shorter than the KITTI segments gets: ATE, RPE and the 5-frame ATE."""
    from hrjax.eval.odometry import SHORT_ALIGN_MODES, trajectory_metrics

    align = args.align if args.align in SHORT_ALIGN_MODES else "7dof"
    m = trajectory_metrics(gt_poses, pred_poses, align, frame_indices=frame_indices)
    print(f"ground truth {args.gt or args.root}, prediction {label} ({m['num_frames']} frames, "
          f"{m['path_length']:.1f} m)")
    if align != args.align:
        print(f"alignment: {align} (--align {args.align} is for the KITTI segments; a short monocular "
              f"drive is scored after {' or '.join(SHORT_ALIGN_MODES)})")
    else:
        print(f"alignment: {align}")
    print(f"  ATE        {m['ate']:.6f} m")
    print(f"  RPE trans  {m['rpe_trans']:.6f} m")
    print(f"  RPE rot    {m['rpe_rot']:.6f} deg")
    if "snippet_ate" in m:
        print(f"  5-frame ATE {m['snippet_ate']:.6f} m, std {m['snippet_ate_std']:.6f} m (SfMLearner)")
    for reason in dict.fromkeys(m.get("skipped", {}).values()):
        names = [k for k, v in m["skipped"].items() if v == reason]
        print(f"  skipped {', '.join(names)}: {reason}")
    if args.json:
        report = dict(m, gt=str(args.gt or args.root), pred=label,
                      checkpoint=str(args.checkpoint) if args.checkpoint else None)
        _write(args.json, json.dumps(report, indent=2) + "\n")
        print(f"metrics written to {args.json}")
    return 0


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hrjax.eval.odometry import evaluate_odometry, snippet_ate
    from hrjax.eval.trajectory_io import Trajectory, load_trajectory, match_to_ground_truth

    if args.checkpoint:
        gt_poses, pred_poses, frame_indices, label = _checkpoint_trajectory(args)
        if _too_short(gt_poses, frame_indices):
            return _short_report(args, gt_poses[frame_indices], pred_poses, frame_indices, label)
        gt = Trajectory(gt_poses, np.arange(len(gt_poses)), np.arange(1, len(gt_poses) + 1), False,
                        str(args.gt or args.root))
        pred = Trajectory(pred_poses, frame_indices, frame_indices + 1, True, label)
        args.gt, args.pred = gt.path, label
    else:
        if not args.gt or not args.pred:
            raise HrjaxError("give --gt and --pred (trajectory files), or --checkpoint DIR with --root and --sequence")
        gt = load_trajectory(args.gt)
        pred = load_trajectory(args.pred)
        frame_indices = match_to_ground_truth(gt, pred)
        if _too_short(gt.poses, frame_indices):
            return _short_report(args, gt.poses[frame_indices], pred.poses, frame_indices, args.pred)
    try:
        result = evaluate_odometry(
            gt.poses, pred.poses, args.align, frame_indices=frame_indices, rebase_first=not args.no_rebase
        )
    except HrjaxError as err:
        raise HrjaxError(f"{args.pred} against {args.gt}: {err}") from None
    m = dict(result.metrics)
    # The 5-frame snippet ATE chains consecutive motions, so it needs frames without gaps.
    if np.all(np.diff(frame_indices) == 1):
        m["snippet_ate"], m["snippet_ate_std"] = snippet_ate(gt.poses[frame_indices], pred.poses)
    print(f"ground truth {args.gt} ({len(gt)} poses), prediction {args.pred} ({len(pred)} poses)")
    print(f"alignment: {args.align}, {len(result.segments)} segments")
    print(f"  t_rel      {m['t_rel']:.6f} %")
    print(f"  r_rel      {m['r_rel']:.6f} deg/100 m")
    print(f"  ATE        {m['ate']:.6f} m")
    print(f"  RPE trans  {m['rpe_trans']:.6f} m")
    print(f"  RPE rot    {m['rpe_rot']:.6f} deg")
    if "snippet_ate" in m:
        print(f"  5-frame ATE {m['snippet_ate']:.6f} m, std {m['snippet_ate_std']:.6f} m (SfMLearner)")

    if args.json:
        report = dict(m)
        report.update(
            align=args.align,
            gt=str(args.gt),
            pred=str(args.pred),
            num_frames=int(len(frame_indices)),
            num_segments=int(len(result.segments)),
            per_length={
                f"{length:g}": {"t_rel": t, "r_rel": r, "num_segments": n}
                for length, (t, r, n) in result.per_length().items()
            },
        )
        _write(args.json, json.dumps(report, indent=2) + "\n")
        print(f"metrics written to {args.json}")
    if args.plot:
        from hrjax.eval.plots import plot_odometry

        try:
            plot_odometry(result, args.plot, title=f"{_short(args.pred)} vs {_short(args.gt)}")
        except OSError as err:
            raise HrjaxError(f"{args.plot}: cannot write plot ({err})") from None
        print(f"plot written to {args.plot}")
    return 0


def _too_short(gt_poses, frame_indices) -> bool:
    """Whether the ground truth between the first and last predicted frame is no longer than the
    shortest KITTI segment, so that no segment can be scored."""
    from hrjax.eval.odometry import SEGMENT_LENGTHS, trajectory_distances

    span = gt_poses[frame_indices[0] : frame_indices[-1] + 1, :3, 3]
    return trajectory_distances(span)[-1] <= min(SEGMENT_LENGTHS)


def _short(path: str) -> str:
    return "/".join(Path(path).parts[-2:])


def _write(path: str, text: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as err:
        raise HrjaxError(f"{path}: cannot write ({err})") from None

"""hrjax evaluate-pose: KITTI t_rel / r_rel, ATE and RPE of a trajectory file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hrjax.errors import HrjaxError

HELP = "evaluate trajectories (KITTI t_rel/r_rel, ATE, RPE)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hrjax.eval.odometry import ALIGN_MODES

    parser.add_argument("--gt", required=True, help="ground-truth poses, KITTI rows (e.g. poses/09.txt)")
    parser.add_argument(
        "--pred", required=True, help="predicted poses: 12 numbers per row, or 13 with a leading frame index"
    )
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


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hrjax.eval.odometry import evaluate_odometry, snippet_ate
    from hrjax.eval.trajectory_io import load_trajectory, match_to_ground_truth

    gt = load_trajectory(args.gt)
    pred = load_trajectory(args.pred)
    frame_indices = match_to_ground_truth(gt, pred)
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


def _short(path: str) -> str:
    return "/".join(Path(path).parts[-2:])


def _write(path: str, text: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as err:
        raise HrjaxError(f"{path}: cannot write ({err})") from None

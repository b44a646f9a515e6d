"""hrjax demo: the whole method on a fresh machine, in minutes, with nothing but the package.

    hrjax demo [--workdir DIR] [--minutes N] [--config NAME] [--set key=value ...]

1. renders the synthetic street: training drives into DIR/synthetic, a separate test drive
   (another world seed, never trained on) into DIR/synthetic_test;
2. evaluates the freshly initialised model (the one training starts from), a constant-depth /
   zero-motion baseline, trains for --minutes (cpu_demo: quarter-width networks, M = 2
   PoseNets with stop_D, no augmentation; ``--set augment.enabled=true`` adds the paper's 6-DoF
   augmentation, which did not help at this scale) and evaluates the trained model;
3. writes DIR/report.md, DIR/report.json ({"depth": {"untrained", "trained", "baseline"},
   "pose": {...}, "evaluations": [...], "lowest": {...}}), DIR/depth.png, DIR/trajectory.png,
   DIR/loss.png and DIR/eval.png (the held-out metrics every --eval-every steps of training).

Depth: the Eigen-style protocol (Garg crop fractions, per-image median scaling, depth capped
at 80) against the renderer's exact depth, averaged over the test frames. Pose: the chained
trajectory against the exact poses, ATE after a 7-DoF alignment, RPE, the 5-frame snippet ATE
and, when the drive covers 100 m, KITTI t_rel / r_rel. Running it again resumes training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError
from hrjax.eval.demo_report import (  # noqa: F401 -- DEPTH_KEYS, POSE_KEYS, MODELS: their old paths
    DEPTH_KEYS,
    MODELS,
    POSE_KEYS,
    improvement,
    markdown_report,
    print_summary,
)

# The imports of JAX and what uses it are inside the functions: ``hrjax demo --help`` stays fast.

DEFAULT_STEPS = 1_000_000  # the time budget stops training long before this
# Applied before the user's --set: a few hundred CPU steps learn visibly faster at 5e-4 than at
# the paper's 1e-4 (which is meant for 200k steps).
DEMO_OVERRIDES = ("optim.learning_rate=5e-4",)
DEFAULT_EVAL_EVERY = 250


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workdir", default="hrjax_demo", metavar="DIR",
                        help="where data, checkpoints and the report go (default ./hrjax_demo)")
    parser.add_argument("--minutes", type=float, default=10.0, metavar="N",
                        help="training time budget in minutes (default 10)")
    parser.add_argument("--steps", type=int, metavar="N",
                        help="stop at this many training steps even if time is left (default: the time budget)")
    parser.add_argument("--config", default="cpu_demo", metavar="NAME",
                        help="shipped config name or file (default cpu_demo: cpu_tiny without augmentation)")
    parser.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override config values, e.g. data.height=32 data.synthetic_frames=10")
    parser.add_argument("--test-frames", type=int, default=60, metavar="N",
                        help="frames of the held-out test drive (default 60)")
    parser.add_argument("--eval-every", type=int, default=DEFAULT_EVAL_EVERY, metavar="N",
                        help=f"evaluate on the test drive every N training steps (default {DEFAULT_EVAL_EVERY}; "
                             "0 = only before and after)")
    parser.add_argument("--json", metavar="OUT.json", help="also write report.json's content here")
    parser.add_argument("--no-progress", action="store_true", help="do not show progress bars")


def demo_config(name: str, overrides, steps: int | None, test_frames: int = 60,
                eval_every: int = DEFAULT_EVAL_EVERY):
    from hrjax.config import load_config

    if eval_every < 0:
        raise HrjaxError(f"--eval-every {eval_every}: must be non-negative")
    demo = [*DEMO_OVERRIDES, f"data.eval_frames={test_frames}", f"train.eval_every={eval_every}"]
    config = load_config(name, [*demo, *overrides])
    if config.data.dataset != "synthetic":
        raise HrjaxError(f"hrjax demo runs on the synthetic world; config {config.name!r} has data.dataset "
                         f"{config.data.dataset!r}")
    explicit_steps = any(o.split("=", 1)[0].strip() == "train.num_steps" for o in overrides)
    num_steps = steps if steps is not None else (config.train.num_steps if explicit_steps else DEFAULT_STEPS)
    if num_steps < 0:
        raise HrjaxError(f"--steps {num_steps}: must be non-negative")
    return config.replace(train=dataclasses.replace(config.train, num_steps=num_steps))


def evaluate_model(predictor, drive) -> tuple[dict, dict, np.ndarray, np.ndarray]:
    """(depth metrics, pose metrics, predicted depths, predicted camera-to-world trajectory)."""
    from hrjax.eval.heldout import evaluate

    metrics, depths, trajectory = evaluate(predictor, drive)
    return metrics["depth"], metrics["pose"], depths, trajectory


def train_for(config, workdir: Path, seconds: float, progress: bool) -> int:
    """Trains until ``config.train.num_steps`` or until ``seconds`` have passed; returns the step."""
    from hrjax.train.loop import train

    return train(config, workdir, progress=progress, max_seconds=seconds, manage_host_memory=True).step


def _sample_indices(n: int, count: int = 4) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()))


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0:
        raise HrjaxError(f"--minutes {args.minutes}: must be positive")
    if args.test_frames < 6:
        raise HrjaxError(f"--test-frames {args.test_frames}: at least 6 frames (5-frame snippets)")
    workdir = Path(args.workdir).absolute()
    if workdir.exists() and not workdir.is_dir():
        raise HrjaxError(f"--workdir {workdir}: exists and is not a folder")
    config = demo_config(args.config, args.overrides, args.steps, args.test_frames, args.eval_every)
    from hrjax.train.workdir_lock import hold_workdir

    with hold_workdir(workdir, "hrjax demo"):  # before rendering: a second demo there refuses at once
        return _run_in(workdir, config, args)


def _run_in(workdir: Path, config, args: argparse.Namespace) -> int:
    progress = not args.no_progress
    started = time.perf_counter()

    from hrjax import viz
    from hrjax.data.synthetic.worlds import TEST_SEED_OFFSET, ensure_training_world
    from hrjax.eval.heldout import depth_scores, heldout_set
    from hrjax.eval.odometry import identity_trajectory, trajectory_metrics
    from hrjax.inference import load_predictor
    from hrjax.predictor import fresh_predictor
    from hrjax.workdir import read_metrics

    print(f"[1/4] rendering the synthetic world into {workdir} "
          f"({config.data.synthetic_sequences} training drives x {config.data.synthetic_frames} frames, "
          f"1 test drive x {args.test_frames}, {config.data.width}x{config.data.height})", flush=True)
    workdir.mkdir(parents=True, exist_ok=True)
    ensure_training_world(config, workdir)
    drive = heldout_set(config, workdir)  # DIR/synthetic_test, also scored during training

    print("[2/4] evaluating the untrained model and the baselines", flush=True)
    predictor = fresh_predictor(config)
    untrained_depth, untrained_pose, untrained_depths, untrained_traj = evaluate_model(predictor, drive)
    baseline_depth = depth_scores(drive.depths, np.ones_like(drive.depths))
    baseline_traj = identity_trajectory(len(drive.poses))
    baseline_pose = trajectory_metrics(drive.poses, baseline_traj)

    print(f"[3/4] training for up to {args.minutes:g} min (config {config.name}; Ctrl-C stops and reports)",
          flush=True)
    train_start = time.perf_counter()
    try:
        steps = train_for(config, workdir, args.minutes * 60.0, progress)
    except KeyboardInterrupt:
        print("training interrupted; reporting the last checkpoint", flush=True)
        steps = -1
    train_seconds = time.perf_counter() - train_start

    print("[4/4] evaluating the trained model and writing the report", flush=True)
    predictor.use_weights(load_predictor(workdir, config=config))  # reuses the compiled functions
    steps = predictor.step if steps < 0 else steps
    trained_depth, trained_pose, trained_depths, trained_traj = evaluate_model(predictor, drive)
    rows = read_metrics(workdir)
    evaluations = [r for r in rows if "eval/abs_rel" in r]

    report = {
        "depth": {"untrained": untrained_depth, "trained": trained_depth, "baseline": baseline_depth},
        "pose": {"untrained": untrained_pose, "trained": trained_pose, "baseline": baseline_pose},
        "run": {
            "config": config.name, "height": config.data.height, "width": config.data.width,
            "model_width": config.model.width, "num_pose_nets": config.model.num_pose_nets,
            "augment": config.augment.enabled, "steps": int(steps), "train_seconds": train_seconds,
            "minutes_budget": args.minutes, "train_sequences": config.data.synthetic_sequences,
            "train_frames": config.data.synthetic_frames, "test_frames": len(drive.images),
            "test_seed": config.data.synthetic_seed + TEST_SEED_OFFSET,
            "test_path_length": trained_pose["path_length"], "workdir": str(workdir),
        },
    }
    report["summary"] = improvement(report)
    report["evaluations"] = evaluations
    if evaluations:
        # Measured on the test drive itself, so it is a diagnostic (a collapse shows as lowest <<
        # last), never the reported model: that is the last one.
        report["lowest"] = min(evaluations, key=lambda r: r["eval/abs_rel"])

    frames = _sample_indices(len(drive.images))
    viz.plot_depth_panel(
        workdir / "depth.png", [drive.images[i] for i in frames],
        {"exact depth": [drive.depths[i] for i in frames],
         "untrained": [untrained_depths[i] for i in frames],
         "trained": [trained_depths[i] for i in frames]},
        title="held-out test drive",
    )
    similarity = {name: _similarity_aligned(drive.poses, traj) for name, traj in
                  (("untrained", untrained_traj), ("trained", trained_traj))}
    viz.plot_trajectories(workdir / "trajectory.png",
                          {"ground truth": np.linalg.inv(drive.poses[0]) @ drive.poses, **similarity, "zero motion": baseline_traj},
                          title="test drive from above (predictions 7-DoF aligned)")
    losses = [r for r in rows if "loss" in r]
    if losses:
        keys = ["loss", "unsupervised"] + [k for k in ("photometric", "geometry", "smooth", "augment")
                                           if k in losses[-1]]
        viz.plot_loss_curve(workdir / "loss.png", losses, keys)
    else:
        viz.plot_loss_curve(workdir / "loss.png", [{"step": 0, "loss": float("nan")}])
    viz.plot_eval_curve(workdir / "eval.png", evaluations,
                        baseline={"eval/abs_rel": baseline_depth["abs_rel"],
                                  "eval/rpe_trans": baseline_pose["rpe_trans"]})

    text = json.dumps(report, indent=2) + "\n"
    (workdir / "report.json").write_text(text)
    (workdir / "report.md").write_text(markdown_report(report))
    if args.json:
        Path(args.json).write_text(text)
    print_summary(report)
    print(f"report: {workdir / 'report.md'} ({time.perf_counter() - started:.0f} s in all)")
    return 0


def _similarity_aligned(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """The prediction re-based to the ground truth's first frame, its positions 7-DoF aligned (for plots)."""
    from hrjax.eval.odometry import align_prediction

    return align_prediction(np.linalg.inv(gt[0]) @ gt, np.linalg.inv(pred[0]) @ pred, "7dof")

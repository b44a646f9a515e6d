"""The demo's report: the markdown page, the console summary and the gain over the baselines.

``report`` is the dict ``hrjax demo`` writes to report.json: ``{"depth": {model: metrics},
"pose": {model: metrics}, "run": {...}, "summary": improvement(report), "evaluations": [...],
"lowest": {...}}`` with the models of ``MODELS``.
"""

from __future__ import annotations

import numpy as np

from hrjax.eval.depth import METRIC_NAMES as DEPTH_KEYS
from hrjax.eval.odometry import KITTI_KEYS, TRAJECTORY_KEYS

MODELS = ("untrained", "trained", "baseline")
POSE_KEYS = (*TRAJECTORY_KEYS, *KITTI_KEYS)  # the KITTI ones where the drive is long enough


def fmt(value) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return f"{value:.4f}" if abs(value) < 100 else f"{value:.1f}"


def improvement(report: dict) -> dict:
    """Relative abs_rel reduction of the trained model against the untrained one and the baseline."""
    depth = report["depth"]
    trained = depth["trained"]["abs_rel"]
    return {
        "abs_rel_vs_untrained": 1.0 - trained / depth["untrained"]["abs_rel"],
        "abs_rel_vs_baseline": 1.0 - trained / depth["baseline"]["abs_rel"],
        "trained_beats_untrained": trained < depth["untrained"]["abs_rel"],
        "trained_beats_baseline": trained < depth["baseline"]["abs_rel"],
    }


def markdown_report(report: dict) -> str:
    meta = report["run"]
    lines = [
        "# hrjax demo",
        "",
        f"Config `{meta['config']}` ({meta['height']}x{meta['width']}, width x{meta['model_width']}, "
        f"M = {meta['num_pose_nets']} PoseNets, augmentation {'on' if meta['augment'] else 'off'}); "
        f"{meta['steps']} training steps in {meta['train_seconds'] / 60:.1f} min on "
        f"{meta['train_sequences']} synthetic drives of {meta['train_frames']} frames. Evaluated on a held-out drive "
        f"of {meta['test_frames']} frames ({meta['test_path_length']:.1f} m) from another world seed.",
        "",
        "## Depth (Garg crop, per-image median scaling, depth < 80, exact ground truth)",
        "",
        "| model | " + " | ".join(DEPTH_KEYS) + " |",
        "|---" * (len(DEPTH_KEYS) + 1) + "|",
    ]
    labels = {"untrained": "untrained (initial weights)", "trained": "trained",
              "baseline": "baseline (constant depth / zero motion)"}
    for name in MODELS:
        row = report["depth"][name]
        lines.append(f"| {labels[name]} | " + " | ".join(fmt(row.get(k)) for k in DEPTH_KEYS) + " |")
    pose_keys = [k for k in POSE_KEYS if any(k in report["pose"][m] for m in MODELS)]
    lines += [
        "",
        f"## Pose (trajectory chained from consecutive frames; ATE after {report['pose']['trained']['align']} "
        "alignment, metres; RPE per frame, m / deg; 5-frame snippet ATE, m)",
        "",
        "| model | " + " | ".join(pose_keys) + " |",
        "|---" * (len(pose_keys) + 1) + "|",
    ]
    for name in MODELS:
        row = report["pose"][name]
        lines.append(f"| {labels[name]} | " + " | ".join(fmt(row.get(k)) for k in pose_keys) + " |")
    gain = report["summary"]
    verdict = "beats" if gain["trained_beats_untrained"] and gain["trained_beats_baseline"] else "does NOT beat"
    lines += [
        "",
        f"The trained model {verdict} the untrained model and the constant-depth baseline on depth: abs_rel "
        f"{fmt(report['depth']['trained']['abs_rel'])} vs {fmt(report['depth']['untrained']['abs_rel'])} "
        f"(untrained, {100 * gain['abs_rel_vs_untrained']:+.1f}% lower) and "
        f"{fmt(report['depth']['baseline']['abs_rel'])} (baseline, {100 * gain['abs_rel_vs_baseline']:+.1f}% lower).",
        "",
        *_evaluation_lines(report),
        "Monocular depth and translation are up to scale: depth is median-scaled per image, trajectories "
        "are aligned with a similarity. The zero-motion baseline's aligned ATE is the spread of the true positions.",
        "",
        "![depth](depth.png)",
        "",
        "![trajectories](trajectory.png)",
        "",
        "![loss](loss.png)",
        "",
        "![held-out evaluation during training](eval.png)",
        "",
    ]
    return "\n".join(lines)


def _evaluation_lines(report: dict) -> list[str]:
    """The lowest-error and the last held-out evaluation during training (a collapse shows as
    lowest << last). Both are on the test drive, so the lowest is no model choice: the reported
    model is the last."""
    evaluations = report.get("evaluations") or []
    if not evaluations:
        return []
    lowest, last = report["lowest"], evaluations[-1]

    def line(name, r):
        return (f"{name}: step {r['step']}, abs_rel {fmt(r['eval/abs_rel'])}, a1 {fmt(r.get('eval/a1'))}, "
                f"RPE {fmt(r.get('eval/rpe_trans'))} m / {fmt(r.get('eval/rpe_rot'))} deg")

    return [f"Held-out evaluation during training ({len(evaluations)} evaluations, on the test drive; the "
            f"model above is the last): {line('lowest abs_rel', lowest)}; {line('last', last)}.", ""]


def print_summary(report: dict) -> None:
    print("  depth      " + " ".join(f"{k:>9}" for k in DEPTH_KEYS))
    for name in MODELS:
        print(f"  {name:<10} " + " ".join(f"{fmt(report['depth'][name][k]):>9}" for k in DEPTH_KEYS))
    keys = [k for k in TRAJECTORY_KEYS if k in report["pose"]["trained"]]
    print("  pose       " + " ".join(f"{k:>11}" for k in keys))
    for name in MODELS:
        print(f"  {name:<10} " + " ".join(f"{fmt(report['pose'][name].get(k)):>11}" for k in keys))
    for text in _evaluation_lines(report)[:1]:
        print("  " + text)
    gain = report["summary"]
    print(f"  trained abs_rel is {100 * gain['abs_rel_vs_untrained']:.1f}% below the untrained model's and "
          f"{100 * gain['abs_rel_vs_baseline']:.1f}% below the constant-depth baseline's")

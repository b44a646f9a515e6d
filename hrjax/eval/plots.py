"""Figures of an odometry evaluation (matplotlib, drawn off-screen with Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hrjax.eval.odometry import OdometryResult


def plot_odometry(result: OdometryResult, path: str | Path, *, title: str | None = None) -> None:
    """Write a PNG: both trajectories seen from above (x-z) and the error per segment length."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_traj, ax_t, ax_r = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.3, 1, 1]})

    gt_xz = result.gt_poses[:, [0, 2], 3]
    pred_xz = result.pred_poses[:, [0, 2], 3]
    ax_traj.plot(gt_xz[:, 0], gt_xz[:, 1], color="black", lw=1.5, label="ground truth")
    ax_traj.plot(pred_xz[:, 0], pred_xz[:, 1], color="tab:red", lw=1.2, label=f"prediction (align: {result.align})")
    ax_traj.plot(gt_xz[0, 0], gt_xz[0, 1], "o", color="tab:green", ms=7, label="start")
    ax_traj.set_aspect("equal", adjustable="datalim")
    ax_traj.set_xlabel("x (m)")
    ax_traj.set_ylabel("z (m)")
    ax_traj.legend(loc="best", fontsize=8)
    ax_traj.grid(alpha=0.3)

    table = result.per_length()
    lengths = np.array(sorted(table))
    t_rel = np.array([table[k][0] for k in lengths])
    r_rel = np.array([table[k][1] for k in lengths])
    width = 0.6 * (np.min(np.diff(lengths)) if len(lengths) > 1 else 100.0)
    for ax, values, overall, label, color in (
        (ax_t, t_rel, result.metrics["t_rel"], "translation error (%)", "tab:blue"),
        (ax_r, r_rel, result.metrics["r_rel"], "rotation error (deg / 100 m)", "tab:orange"),
    ):
        ax.bar(lengths, values, width=width, color=color, alpha=0.8, label="per length")
        ax.axhline(overall, color="black", ls="--", lw=1, label=f"all segments: {overall:.3f}")
        ax.set_xticks(lengths)
        ax.set_xlabel("segment length (m)")
        ax.set_ylabel(label)
        ax.legend(loc="best", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    m = result.metrics
    ax_traj.set_title(f"trajectory from above, ATE {m['ate']:.3f} m")
    ax_t.set_title(f"t_rel {m['t_rel']:.3f} % ({len(result.segments)} segments)")
    ax_r.set_title(f"r_rel {m['r_rel']:.3f} deg / 100 m")
    summary = f"RPE {m['rpe_trans']:.4f} m, {m['rpe_rot']:.4f} deg per frame"
    fig.suptitle(f"{title}   ({summary})" if title else summary)
    fig.savefig(str(path), dpi=100)

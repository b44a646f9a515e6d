"""Pictures for people: colour-mapped depth, depth panels, trajectories, loss curves (matplotlib Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hrjax.workdir import read_metrics_file as read_metrics  # noqa: F401 -- its old path


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def colorize_depth(depth: np.ndarray, *, vmax_percentile: float = 95.0) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 RGB, magma on disparity (near = bright), as Monodepth2 shows it.

    Disparity is normalised by its ``vmax_percentile`` so a few near pixels do not wash out the
    picture; zero or negative depth (no value) is drawn black.
    """
    from matplotlib import colormaps

    depth = np.asarray(depth, np.float64)
    valid = depth > 0
    disparity = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    vmax = np.percentile(disparity[valid], vmax_percentile) if valid.any() else 1.0
    vmin = disparity[valid].min() if valid.any() else 0.0
    scaled = np.clip((disparity - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = colormaps["magma"](scaled)[..., :3]
    rgb[~valid] = 0.0
    return (rgb * 255.0 + 0.5).astype(np.uint8)


def save_depth_png(path: str | Path, depth: np.ndarray) -> None:
    """Write the colour-mapped preview of one depth map."""
    import cv2

    cv2.imwrite(str(path), colorize_depth(depth)[..., ::-1])


def plot_depth_panel(
    path: str | Path,
    images: Sequence[np.ndarray],
    rows: Mapping[str, Sequence[np.ndarray]],
    *,
    title: str = "",
) -> None:
    """One column per image: the image on top, then one colour-mapped depth row per entry of ``rows``."""
    n = len(images)
    fig = _figure(3.2 * n, 1.2 * (1 + len(rows)) + 0.4)
    axes = np.asarray(fig.subplots(1 + len(rows), n, squeeze=False))
    for j, image in enumerate(images):
        axes[0, j].imshow(np.clip(image, 0, 1))
        for i, (label, depths) in enumerate(rows.items(), start=1):
            axes[i, j].imshow(colorize_depth(depths[j]))
            if j == 0:
                axes[i, j].set_ylabel(label, fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0, 0].set_ylabel("image", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(str(path), dpi=110)


def plot_trajectories(path: str | Path, trajectories: Mapping[str, np.ndarray], *, title: str = "") -> None:
    """(N, 4, 4) camera-to-world trajectories seen from above (x right, z forward)."""
    fig = _figure(6, 5)
    ax = fig.subplots()
    for label, poses in trajectories.items():
        xz = np.asarray(poses)[:, [0, 2], 3]
        ax.plot(xz[:, 0], xz[:, 1], lw=1.6 if label == "ground truth" else 1.2, label=label,
                color="black" if label == "ground truth" else None)
    ax.plot([0], [0], "o", color="tab:green", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "trajectories from above")
    fig.savefig(str(path), dpi=110)


def plot_loss_curve(path: str | Path, rows: Sequence[dict], keys: Sequence[str] = ("loss",)) -> None:
    """Loss (and chosen terms) against step, log scale where all values are positive."""
    fig = _figure(7, 4)
    ax = fig.subplots()
    steps = np.array([r["step"] for r in rows])
    positive = True
    for key in keys:
        values = np.array([r.get(key, np.nan) for r in rows], np.float64)
        if np.all(np.isnan(values)):
            continue
        positive &= bool(np.nanmin(values) > 0)
        ax.plot(steps, values, lw=1.0, label=key)
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("training loss")
    fig.savefig(str(path), dpi=110)


def plot_eval_curve(path: str | Path, evaluations: Sequence[dict],
                    keys: Sequence[str] = ("eval/abs_rel", "eval/a1", "eval/rpe_trans", "eval/rpe_rot"),
                    baseline: Mapping[str, float] | None = None) -> None:
    """Held-out metrics (``{"step", "eval/...": value}`` records) against the training step, one
    panel per metric, with a baseline's value as a dashed line where given."""
    keys = [k for k in keys if any(k in r for r in evaluations)] or list(keys[:1])
    fig = _figure(3.2 * len(keys), 3.0)
    axes = np.atleast_1d(fig.subplots(1, len(keys)))
    steps = np.array([r["step"] for r in evaluations], np.float64)
    for ax, key in zip(axes, keys):
        values = np.array([r.get(key, np.nan) for r in evaluations], np.float64)
        ax.plot(steps, values, "o-", ms=3, lw=1.0, label="model")
        if baseline and key in baseline:
            ax.axhline(baseline[key], ls="--", lw=1.0, color="gray", label="baseline")
            ax.legend(fontsize=7)
        ax.set_title(key.removeprefix("eval/"), fontsize=9)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.suptitle("held-out evaluation during training", fontsize=9)
    fig.savefig(str(path), dpi=110)

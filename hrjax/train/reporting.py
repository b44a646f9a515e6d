"""What training shows and keeps: metrics.jsonl and TensorBoard (``MetricsLog``), the progress bar.

TensorBoard summaries use ``tensorboardX`` or, failing that, ``flax.metrics.tensorboard`` (needs
TensorFlow); without either only the JSON lines are written.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from hrjax.workdir import TENSORBOARD_DIR, MetricsFile


class MetricsLog:
    """DIR/metrics.jsonl (``hrjax.workdir.MetricsFile``) and TensorBoard when installed; with
    ``enabled=False`` (processes other than 0) it writes nothing."""

    def __init__(self, workdir: Path, *, resume_step: int, enabled: bool = True):
        self.enabled = enabled
        self._file = None
        self._tb = None
        if not enabled:
            return
        self._file = MetricsFile(workdir, resume_step=resume_step)
        self._tb = _tensorboard_writer(Path(workdir) / TENSORBOARD_DIR)

    @property
    def path(self) -> Path:
        return self._file.path

    def write(self, record: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        self._file.write(record)
        if self._tb is not None:
            step = int(record["step"])
            for name, value in record.items():
                if name != "step":
                    self._tb.scalar(name, value, step)

    def __enter__(self) -> "MetricsLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None


class _ScalarWriter:
    def __init__(self, scalar: Callable[[str, float, int], None], flush: Callable[[], None], close):
        self.scalar, self.flush, self._close = scalar, flush, close

    def close(self) -> None:
        self.flush()
        self._close()


def _tensorboard_writer(logdir: Path) -> _ScalarWriter | None:
    # Imported here: both are optional, and flax's imports TensorFlow.
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        pass
    else:
        writer = SummaryWriter(str(logdir))
        return _ScalarWriter(writer.add_scalar, writer.flush, writer.close)
    try:
        from flax.metrics import tensorboard
    except ImportError:
        return None
    writer = tensorboard.SummaryWriter(str(logdir))
    return _ScalarWriter(writer.scalar, writer.flush, writer.close)


def host_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """A step's metrics (device scalars) as Python floats."""
    values = jax.device_get(dict(metrics))
    return {name: float(np.asarray(value)) for name, value in values.items()}


def step_record(step: int, metrics: Mapping[str, float], steps_per_sec: float,
                data_wait_ms: float = math.nan, data_skipped: int = 0) -> dict[str, float]:
    """One metrics.jsonl line. ``data/wait_ms``: per step, how long the loop waited for the loader
    after dispatching the step (0 while the loader keeps up; near the step time when it is the
    bottleneck). ``data/skipped``: unreadable examples skipped so far; ``train/skipped_steps``:
    steps whose update was discarded as non-finite so far (both over the whole run)."""
    record: dict[str, Any] = {"step": step, "loss": metrics["loss"]}
    record.update((k, v) for k, v in metrics.items() if k not in ("loss", "skipped", "nonfinite"))
    record["steps_per_sec"] = steps_per_sec
    record["data/wait_ms"] = data_wait_ms
    record["skipped"] = int(metrics["skipped"])
    record["train/skipped_steps"] = int(metrics["skipped"])
    record["data/skipped"] = int(data_skipped)
    return record


class ProgressBar:
    """tqdm over the steps, or over the time budget when there is one (a demo's step limit is
    only a bound, so a bar over it would show an ETA of days); the steps done are in the postfix.

    ``clock`` reads the seconds of the budget spent (``time.perf_counter`` by default); with a
    clock that stops during held-out evaluations the bar stops with it.
    """

    def __init__(self, start: int, total: int, max_seconds: float | None, budget_start: float,
                 clock: Callable[[], float] | None = None):
        self._now = clock or time.perf_counter
        self._timed = max_seconds is not None
        if self._timed:
            self._bar = tqdm(total=round(max_seconds), desc="train", unit="s", dynamic_ncols=True,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total} s [{elapsed}{postfix}]")
            self._clock = budget_start  # the budget includes the compilation
        else:
            self._bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
        self._postfix = {"step": str(start)}

    def step(self, step: int) -> None:
        if self._timed:
            now = self._now()
            self._bar.update(max(0.0, min(now - self._clock, self._bar.total - self._bar.n)))
            self._clock = now
            self._postfix["step"] = str(step)
            self._bar.set_postfix(self._postfix, refresh=False)
        else:
            self._bar.update(1)

    def pause(self, seconds: float) -> None:
        """Time spent outside the budget (a held-out evaluation) does not move the bar."""
        self._clock += seconds

    def set_postfix(self, postfix: dict, refresh: bool = True) -> None:
        if self._timed:
            postfix = {"step": self._postfix["step"], **postfix}
        self._postfix = postfix
        self._bar.set_postfix(postfix, refresh=refresh)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._bar.close()


def postfix(metrics: Mapping[str, float], evaluations: list[dict[str, float]]) -> dict[str, str]:
    """The progress bar's numbers: the total loss, the unsupervised part (photometric + geometry +
    smoothness, which the augmentation's -w terms cannot hide) and the last held-out abs_rel."""
    shown = {}
    if "loss" in metrics:
        shown["loss"] = f"{metrics['loss']:.4f}"
    if "unsupervised" in metrics:
        shown["unsup"] = f"{metrics['unsupervised']:.4f}"
    if evaluations and "eval/abs_rel" in evaluations[-1]:
        shown["abs_rel"] = f"{evaluations[-1]['eval/abs_rel']:.3f}"
    if metrics.get("skipped"):
        shown["skipped"] = str(int(metrics["skipped"]))
    return shown

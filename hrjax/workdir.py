"""A work directory: its layout, the one reader of a run's config, the one metrics reader/writer.

```
DIR/config.json             the config of the latest run (hrjax.config.dumps)
DIR/checkpoints/<step>/     Orbax checkpoints of the train state (hrjax.train.checkpoint)
DIR/damaged_checkpoints/    checkpoints that did not restore, kept for inspection
DIR/metrics.jsonl           one JSON object per logged step or held-out evaluation
DIR/tensorboard/            TensorBoard summaries, when a writer is installed
DIR/synthetic/              the synthetic world a run trains on (unless data.root says where)
DIR/synthetic_test/         its held-out drive, beside the training world (<root>_test)
DIR/.lock                   the one process writing here (hrjax.train.workdir_lock)
```
Plain files and JSON only: no JAX, so the data loaders and the command line can use it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

from hrjax.config import Config, DataConfig, dumps, from_dict
from hrjax.errors import HrjaxError

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
DAMAGED_DIR = "damaged_checkpoints"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
SYNTHETIC_DIR = "synthetic"
TEST_DRIVE_SUFFIX = "_test"


def synthetic_root(data: DataConfig, workdir) -> Path:
    """Where a run's synthetic world is rendered: ``data.root``, else ``<workdir>/synthetic``."""
    return Path(data.root) if data.root else Path(workdir) / SYNTHETIC_DIR


def synthetic_test_root(training_root: str | Path) -> Path:
    """The held-out drive of a synthetic world: ``<training root>_test`` beside it."""
    root = Path(training_root)
    return root.with_name(root.name + TEST_DRIVE_SUFFIX)


def write_atomically(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` so that a reader (or a killed writer) never sees half of it."""
    partial = path.with_name(f"{path.name}.partial-{os.getpid()}")
    partial.write_text(text)
    os.replace(partial, path)


# -- the run's config ------------------------------------------------------------------------


def write_config(workdir: str | Path, config: Config) -> Path:
    """Writes DIR/config.json (the run's full config) and returns its path."""
    path = Path(workdir) / CONFIG_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, dumps(config) + "\n")
    return path


def read_config_json(workdir: str | Path) -> dict | None:
    """The parsed DIR/config.json, or None when the directory has none."""
    path = Path(workdir) / CONFIG_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise HrjaxError(f"{path}: not valid JSON ({err})") from err


def config_from_json(data: Mapping, where: str | Path) -> Config:
    """The Config of a stored dict (config.json, a checkpoint's metadata); errors name ``where``."""
    try:
        return from_dict(dict(data))
    except HrjaxError as err:
        raise HrjaxError(f"{where}: {err}") from None
    except (TypeError, AttributeError) as err:
        raise HrjaxError(f"{where}: not an hrjax config ({err})") from None


def read_config(workdir: str | Path) -> Config:
    """The Config of a work directory (DIR/config.json); HrjaxError naming what is missing."""
    workdir = Path(workdir)
    if not workdir.exists():
        raise HrjaxError(f"checkpoint directory not found: {workdir}")
    if not workdir.is_dir():
        raise HrjaxError(f"--checkpoint must be a work directory (with config.json and checkpoints/), got the file {workdir}")
    data = read_config_json(workdir)
    if data is None:
        raise HrjaxError(f"{workdir}: no {CONFIG_FILE}; is this a work directory of hrjax train or hrjax demo?")
    return config_from_json(data, workdir / CONFIG_FILE)


# -- metrics.jsonl ---------------------------------------------------------------------------


def read_metrics_file(path: str | Path) -> list[dict]:
    """The records of a metrics.jsonl file (lines cut by a crashed run are skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def read_metrics(workdir: str | Path) -> list[dict]:
    """The records of DIR/metrics.jsonl, [] when there is none."""
    path = Path(workdir) / METRICS_FILE
    return read_metrics_file(path) if path.exists() else []


def last_logged_loss(workdir: str | Path) -> float:
    """The loss of the last logged step of DIR/metrics.jsonl, NaN when there is none."""
    path = Path(workdir) / METRICS_FILE
    if path.exists():
        for line in reversed(path.read_text().splitlines()):
            try:
                return float(json.loads(line)["loss"])
            except (json.JSONDecodeError, KeyError):
                continue
    return math.nan


class MetricsFile:
    """Appends records to DIR/metrics.jsonl, one JSON object per line, flushed at once.

    Opening it for a run that resumes from ``resume_step`` first drops the lines of later steps
    (they will be redone) and lines cut by a crash.
    """

    def __init__(self, workdir: str | Path, *, resume_step: int):
        self.path = Path(workdir) / METRICS_FILE
        self._truncate_after(resume_step)
        self._file = open(self.path, "a")

    def _truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) <= step:
                    kept.append(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
        write_atomically(self.path, "".join(f"{line}\n" for line in kept))  # a kill here loses nothing

    def write(self, record: Mapping[str, float]) -> None:
        self._file.write(json.dumps(record, allow_nan=True) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


__all__ = [
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "DAMAGED_DIR",
    "METRICS_FILE",
    "SYNTHETIC_DIR",
    "TENSORBOARD_DIR",
    "MetricsFile",
    "config_from_json",
    "last_logged_loss",
    "read_config",
    "read_config_json",
    "read_metrics",
    "read_metrics_file",
    "synthetic_root",
    "synthetic_test_root",
    "write_atomically",
    "write_config",
]

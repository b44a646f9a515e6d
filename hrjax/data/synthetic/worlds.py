"""A run's synthetic worlds on disk: the training world and its held-out drive, rendered once.

Each is rendered into a temporary folder renamed at the end, so an interrupted render is redone
and a process that finds the folder finds it whole; where several processes (hosts) render the
same folder, the first rename wins. Layout: ``hrjax.workdir`` (``synthetic_root``,
``synthetic_test_root``).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from hrjax.config import Config
from hrjax.data.synthetic.dataset import write_dataset
from hrjax.workdir import synthetic_root

TEST_SEED_OFFSET = 1000  # the synthetic test drive's world seed: data.synthetic_seed + this


def _render_atomically(root: Path, partial: Path, render: Callable[[Path], None],
                       finished: Callable[[], bool]) -> Path:
    """``render(partial)``, then ``partial`` renamed to ``root``; returns ``root``."""
    shutil.rmtree(partial, ignore_errors=True)
    render(partial)
    try:
        partial.rename(root)
    except OSError:  # another process (host) finished first
        if not finished():
            raise
        shutil.rmtree(partial, ignore_errors=True)
    return root


def ensure_training_world(config: Config, workdir: str | Path) -> Path:
    """Renders the synthetic world the config names, unless it is already there; returns its root."""
    root = synthetic_root(config.data, workdir)
    if (root / "sequences").is_dir():
        return root
    data = config.data
    return _render_atomically(
        root, root.with_name(f"{root.name}.partial-{os.getpid()}"),
        lambda folder: write_dataset(folder, data.synthetic_sequences, data.synthetic_frames, data.height,
                                     data.width, data.synthetic_seed),
        lambda: (root / "sequences").is_dir(),
    )


def ensure_test_drive(config: Config, root: str | Path, num_frames: int) -> Path:
    """One drive of the world seed ``data.synthetic_seed + TEST_SEED_OFFSET`` at ``root``,
    rendered once (re-rendered when its size, length or seed differ)."""
    root = Path(root)
    data = config.data
    wanted = dict(frames=int(num_frames), height=data.height, width=data.width,
                  seed=data.synthetic_seed + TEST_SEED_OFFSET)
    meta = root / "synthetic.json"
    if meta.is_file():
        have = json.loads(meta.read_text())
        if all(have.get(k) == v for k, v in wanted.items()):
            return root
        shutil.rmtree(root)
    return _render_atomically(
        root, root.with_name(f"{root.name}.partial"),
        lambda folder: write_dataset(folder, 1, num_frames, data.height, data.width, wanted["seed"]),
        meta.is_file,
    )

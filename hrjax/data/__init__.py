"""Data: KITTI raw / odometry loaders, folders of images, the synthetic street, batches.

Host-side NumPy + OpenCV. A pair source yields examples
``{"target": (H, W, 3), "reference": (H, W, 3), "K": (3, 3)}`` float32 with target = frame
t+1 and reference = frame t of one sequence; ``hrjax.data.pipeline.BatchIterator`` stacks them.
"""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

from hrjax.choices import DATASETS
from hrjax.config import Config, DataConfig
from hrjax.data.folder import FolderPairs, folder_frames
from hrjax.data.kitti_odom import KittiOdometryPairs, odometry_frames, read_depth, read_poses
from hrjax.data.kitti_raw import KittiRawPairs, raw_split_frames, read_split
from hrjax.data.sources import FrameReader, PairSource
from hrjax.data.synthetic.worlds import ensure_training_world
from hrjax.errors import HrjaxError
from hrjax.workdir import synthetic_root  # noqa: F401 -- its old path


def make_pair_source(config: DataConfig | None = None, /, **kwargs) -> PairSource:
    """A pair source from a ``hrjax.config.DataConfig`` or the same fields as keyword arguments.

    dataset: one of ``DATASETS``; "synthetic" is a folder written by ``hrjax make-synthetic``
    (KITTI odometry layout, colour camera). root: the dataset root (kitti_raw: the folder of
    dates; kitti_odom / synthetic: the folder holding sequences/ and poses/; folder: the image
    folder). split_file: kitti_raw only. sequences: kitti_odom / synthetic, empty = all.
    intrinsics_file: folder only.
    """
    names = {f.name for f in fields(DataConfig)}
    unknown = sorted(set(kwargs) - names)
    if unknown:
        raise HrjaxError(f"make_pair_source: unknown argument(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})")
    config = replace(config if config is not None else DataConfig(), **kwargs)
    if not config.root:
        raise HrjaxError(f"data.root is empty (dataset {config.dataset!r})")
    if config.dataset in ("kitti_odom", "synthetic"):
        if config.dataset == "synthetic" and not (Path(config.root) / "sequences").is_dir():
            raise HrjaxError(
                f"no synthetic dataset at {config.root} (write one with: hrjax make-synthetic --out {config.root})"
            )
        return KittiOdometryPairs(config.root, config.sequences or None, config.height, config.width,
                                  camera=2 if config.dataset == "synthetic" else None)
    if config.dataset == "kitti_raw":
        if not config.split_file:
            raise HrjaxError("data.split_file is required for dataset 'kitti_raw'")
        return KittiRawPairs(config.root, config.split_file, config.height, config.width)
    if config.dataset == "folder":
        return FolderPairs(config.root, config.intrinsics_file, config.height, config.width)
    raise HrjaxError(f"unknown dataset {config.dataset!r} (expected one of {', '.join(DATASETS)})")


def build_source(config: Config, workdir: str | Path) -> PairSource:
    """The pair source of a run's ``config.data`` (rendering its synthetic world when needed)."""
    data = config.data
    root = ensure_training_world(config, workdir) if data.dataset == "synthetic" else Path(data.root)
    return make_pair_source(
        dataset=data.dataset,
        root=str(root),
        split_file=data.split_file or None,
        sequences=tuple(data.sequences) or None,
        height=data.height,
        width=data.width,
        intrinsics_file=data.intrinsics_file or None,
    )


def make_frame_reader(dataset: str, root, height: int, width: int, *, sequence=None, split_file=None,
                      intrinsics_file=None) -> FrameReader:
    """Frames in order for prediction: a KITTI odometry / synthetic ``sequence``, the frames of a
    KITTI raw ``split_file``, or a folder of images with ``intrinsics_file``."""
    if dataset in ("kitti_odom", "synthetic"):
        if sequence is None:
            raise HrjaxError(f"a sequence is required to read frames of dataset {dataset!r}")
        return odometry_frames(root, sequence, height, width, camera=2 if dataset == "synthetic" else None)
    if dataset == "kitti_raw":
        if not split_file:
            raise HrjaxError("a split file is required to read frames of dataset 'kitti_raw'")
        return raw_split_frames(root, split_file, height, width)
    if dataset == "folder":
        return folder_frames(root, intrinsics_file, height, width)
    raise HrjaxError(f"unknown dataset {dataset!r} (expected one of {', '.join(DATASETS)})")


__all__ = [
    "DATASETS",
    "DataConfig",
    "FolderPairs",
    "FrameReader",
    "KittiOdometryPairs",
    "KittiRawPairs",
    "PairSource",
    "build_source",
    "folder_frames",
    "make_frame_reader",
    "make_pair_source",
    "odometry_frames",
    "raw_split_frames",
    "read_depth",
    "read_poses",
    "read_split",
    "synthetic_root",
]

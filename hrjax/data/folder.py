"""Any folder of images (one sequence, frames in name order) with an intrinsics file.

The intrinsics file may be a KITTI calib.txt, a calib_cam_to_cam.txt, a 3x3 matrix or four
normalised numbers (see ``hrjax.data.intrinsics.read_intrinsics``); it describes the images at
their size on disk, which must be the same for every frame.
"""

from __future__ import annotations

from pathlib import Path

from hrjax.data.images import image_size, list_images
from hrjax.data.intrinsics import read_intrinsics
from hrjax.data.sources import CameraGroup, FrameReader, PairSource
from hrjax.errors import HrjaxError


def _folder_group(folder, intrinsics_file) -> tuple[list[Path], CameraGroup]:
    if not intrinsics_file:
        raise HrjaxError(f"a folder of images needs an intrinsics file (none given for {folder})")
    frames = list_images(folder)
    size = image_size(frames[0])
    K = read_intrinsics(intrinsics_file, size)
    return frames, CameraGroup(K, size, str(intrinsics_file))


class FolderPairs(PairSource):
    """Training pairs (t, t+1) of consecutive images of one folder."""

    def __init__(self, folder, intrinsics_file, height: int, width: int):
        self.folder = Path(folder)
        self.frames, group = _folder_group(folder, intrinsics_file)
        pairs = [(a, b, 0) for a, b in zip(self.frames, self.frames[1:])]
        super().__init__(pairs, [group], height, width)


def folder_frames(folder, intrinsics_file, height: int, width: int) -> FrameReader:
    """All images of ``folder`` in name order, resized, with K."""
    frames, group = _folder_group(folder, intrinsics_file)
    return FrameReader(frames, [0] * len(frames), [group], height, width)

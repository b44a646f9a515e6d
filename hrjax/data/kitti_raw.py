"""KITTI raw layout: ``DATE/DATE_drive_XXXX_sync/image_0{2,3}/data/NNNNNNNNNN.{png,jpg}`` and
``DATE/calib_cam_to_cam.txt``, with split files of ``folder frame side`` lines (Monodepth2
style, e.g. ``2011_09_26/2011_09_26_drive_0002_sync 0000000069 l``; side l = image_02, r =
image_03; a missing side means l).

For training, a split line naming frame t gives the pair (reference = t, target = t + 1) of the
same drive and camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hrjax.data.images import image_size
from hrjax.data.intrinsics import kitti_raw_camera
from hrjax.data.sources import CameraGroup, FrameReader, PairSource
from hrjax.errors import HrjaxError

_SIDES = {"l": 2, "r": 3, "2": 2, "3": 3}


@dataclass(frozen=True)
class SplitEntry:
    folder: str  # relative to the raw root, e.g. 2011_09_26/2011_09_26_drive_0002_sync
    frame: int
    camera: int  # 2 (left colour) or 3 (right colour)
    line: int  # line number in the split file


def read_split(path) -> list[SplitEntry]:
    """Parse a split file of ``folder frame [side]`` lines (blank lines ignored)."""
    path = Path(path)
    if not path.is_file():
        raise HrjaxError(f"split file not found: {path}")
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (2, 3) or not fields[1].isdigit():
            raise HrjaxError(f"{path}:{number}: expected 'folder frame side', got {line.strip()!r}")
        side = fields[2] if len(fields) == 3 else "l"
        if side not in _SIDES:
            raise HrjaxError(f"{path}:{number}: side must be l or r, got {side!r}")
        entries.append(SplitEntry(fields[0].strip("/"), int(fields[1]), _SIDES[side], number))
    if not entries:
        raise HrjaxError(f"split file {path} has no entries")
    return entries


def frame_path(root: Path, folder: str, camera: int, frame: int) -> Path | None:
    """The image of ``frame`` (png, else jpg as Monodepth2's converted copies), None if neither exists."""
    base = root / folder / f"image_{camera:02d}" / "data" / f"{frame:010d}"
    for suffix in (".png", ".jpg"):
        path = base.with_suffix(suffix)
        if path.is_file():
            return path
    return None


class _Calibrations:
    """Camera groups per (date, camera), read once; checks the first image against S_rect."""

    def __init__(self, root: Path):
        self.root = root
        self.groups: list[CameraGroup] = []
        self._index: dict[tuple[str, int], int] = {}

    def group(self, folder: str, camera: int, first_image: Path) -> int:
        date = Path(folder).parts[0]
        key = (date, camera)
        if key not in self._index:
            calib = self.root / date / "calib_cam_to_cam.txt"
            K, rect_size = kitti_raw_camera(calib, camera)
            size = image_size(first_image)
            if rect_size is not None and rect_size != size:
                raise HrjaxError(
                    f"{first_image}: image is {size[1]}x{size[0]} but {calib} calibrates camera {camera:02d} "
                    f"for {rect_size[1]}x{rect_size[0]} (S_rect_{camera:02d})"
                )
            self._index[key] = len(self.groups)
            self.groups.append(CameraGroup(K, size, str(calib)))
        return self._index[key]


def _resolve(root: Path, split_file, entry: SplitEntry, frame: int) -> Path:
    path = frame_path(root, entry.folder, entry.camera, frame)
    if path is None:
        missing = root / entry.folder / f"image_{entry.camera:02d}" / "data" / f"{frame:010d}.png"
        raise HrjaxError(f"{split_file}:{entry.line}: frame not found: {missing} (nor .jpg)")
    return path


class KittiRawPairs(PairSource):
    """Training pairs (t, t+1) for the frames t named by a split file."""

    def __init__(self, root, split_file, height: int, width: int):
        root = Path(root)
        if not root.is_dir():
            raise HrjaxError(f"KITTI raw root not found: {root}")
        self.root = root
        self.entries = read_split(split_file)
        calibrations = _Calibrations(root)
        pairs = []
        for entry in self.entries:
            reference = _resolve(root, split_file, entry, entry.frame)
            target = _resolve(root, split_file, entry, entry.frame + 1)
            pairs.append((reference, target, calibrations.group(entry.folder, entry.camera, reference)))
        super().__init__(pairs, calibrations.groups, height, width)


def raw_split_frames(root, split_file, height: int, width: int) -> FrameReader:
    """The frames named by a split file (e.g. the 697 Eigen test frames), in split order, with K."""
    root = Path(root)
    if not root.is_dir():
        raise HrjaxError(f"KITTI raw root not found: {root}")
    calibrations = _Calibrations(root)
    paths, groups = [], []
    for entry in read_split(split_file):
        path = _resolve(root, split_file, entry, entry.frame)
        paths.append(path)
        groups.append(calibrations.group(entry.folder, entry.camera, path))
    return FrameReader(paths, groups, calibrations.groups, height, width)

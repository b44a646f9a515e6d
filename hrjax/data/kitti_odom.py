"""KITTI odometry layout: ``sequences/XX/image_{0,2}/NNNNNN.png``, ``sequences/XX/calib.txt``,
``poses/XX.txt`` (camera-to-world 3x4 rows of cam0). The synthetic world is written this way too.

The colour camera (image_2, P2) is used when present, else the grey one (image_0, P0), whose
images are replicated to 3 channels.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hrjax.data.images import image_size, list_images
from hrjax.data.intrinsics import kitti_camera_matrix
from hrjax.data.sources import CameraGroup, FrameReader, PairSource
from hrjax.errors import HrjaxError


def read_poses(path) -> np.ndarray:
    """(N, 4, 4) float64 poses from a KITTI poses file (12 numbers per line, row-major 3x4).

    Lines of 13 numbers (a leading frame index, as some tools write) are also accepted.
    """
    path = Path(path)
    if not path.is_file():
        raise HrjaxError(f"poses file not found: {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise HrjaxError(f"{path}:{number}: not a line of numbers") from None
        if len(values) == 13:
            values = values[1:]
        if len(values) != 12:
            raise HrjaxError(f"{path}:{number}: expected 12 numbers (a 3x4 pose), got {len(values)}")
        rows.append(values)
    if not rows:
        raise HrjaxError(f"{path}: no poses")
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def sequence_names(sequences) -> list[str]:
    """Normalise ``[0, "01", 2]`` or ``"0,1,2"`` to ``["00", "01", "02"]``."""
    if isinstance(sequences, str):
        sequences = [s for s in sequences.replace(",", " ").split() if s]
    elif isinstance(sequences, (int, np.integer)):
        sequences = [sequences]
    names = []
    for s in sequences:
        text = str(s).strip()
        names.append(f"{int(text):02d}" if text.isdigit() else text)
    return names


def _consecutive(paths: list[Path], folder: Path) -> None:
    """Frames must be numbered without gaps, or (t, t+1) pairs would skip a frame."""
    stems = [p.stem for p in paths]
    if not all(s.isdigit() for s in stems):
        return
    numbers = [int(s) for s in stems]
    for previous, current, path in zip(numbers, numbers[1:], paths[1:]):
        if current != previous + 1:
            missing = folder / f"{previous + 1:0{len(path.stem)}d}{path.suffix}"
            raise HrjaxError(f"missing frame {missing} (frames of a sequence must be consecutive)")


class OdometrySequence:
    """One sequence: its frames, calibration and (when present) poses."""

    def __init__(self, root, name: str, camera: int | None = None):
        root = Path(root)
        folder = root / "sequences" / name
        if not folder.is_dir():
            raise HrjaxError(f"KITTI odometry sequence folder not found: {folder}")
        if camera is None:
            camera = 2 if (folder / "image_2").is_dir() else 0
        if camera not in (0, 1, 2, 3):
            raise HrjaxError(f"KITTI odometry camera must be 0..3, got {camera}")
        self.name = name
        self.camera = camera
        self.folder = folder
        self.frames = list_images(folder / f"image_{camera}")
        _consecutive(self.frames, folder / f"image_{camera}")
        calib = folder / "calib.txt"
        self.K = kitti_camera_matrix(calib, camera)
        self.group = CameraGroup(self.K, image_size(self.frames[0]), str(calib))
        self.poses_path = root / "poses" / f"{name}.txt"
        self.poses = None
        if self.poses_path.is_file():
            self.poses = read_poses(self.poses_path)
            if len(self.poses) != len(self.frames):
                raise HrjaxError(
                    f"{self.poses_path}: {len(self.poses)} poses for {len(self.frames)} frames in "
                    f"{folder / f'image_{camera}'}"
                )


def _all_sequences(root: Path) -> list[str]:
    folder = root / "sequences"
    if not folder.is_dir():
        raise HrjaxError(f"KITTI odometry root has no sequences/ folder: {root}")
    names = sorted(p.name for p in folder.iterdir() if p.is_dir())
    if not names:
        raise HrjaxError(f"no sequences in {folder}")
    return names


class KittiOdometryPairs(PairSource):
    """Training pairs (t, t+1) of KITTI odometry sequences.

    Args:
      root: the folder holding ``sequences/`` and ``poses/``.
      sequences: names or numbers (``[0, 1]``, ``"00,01"``); None = every sequence under root.
      height, width: output size; K is scaled with the pixel-centre convention.
      camera: 0 (grey, P0) or 2 (colour, P2); None picks image_2 when present.
    """

    def __init__(self, root, sequences: Iterable | str | None, height: int, width: int, camera: int | None = None):
        root = Path(root)
        if not root.is_dir():
            raise HrjaxError(f"KITTI odometry root not found: {root}")
        names = _all_sequences(root) if sequences is None else sequence_names(sequences)
        if not names:
            raise HrjaxError(f"no sequences given for {root}")
        self.root = root
        self.sequences = [OdometrySequence(root, name, camera) for name in names]
        pairs = [
            (seq.frames[t], seq.frames[t + 1], group)
            for group, seq in enumerate(self.sequences)
            for t in range(len(seq.frames) - 1)
        ]
        super().__init__(pairs, [seq.group for seq in self.sequences], height, width)

    def poses(self, sequence) -> np.ndarray | None:
        """(N, 4, 4) camera-to-world poses of ``sequence`` (None when it has no poses file)."""
        name = sequence_names([sequence])[0]
        for seq in self.sequences:
            if seq.name == name:
                return seq.poses
        raise HrjaxError(f"sequence {name} is not part of this source ({', '.join(s.name for s in self.sequences)})")


def odometry_frames(root, sequence, height: int, width: int, camera: int | None = None) -> FrameReader:
    """All frames of one KITTI odometry sequence in order, resized, with K."""
    seq = OdometrySequence(root, sequence_names([sequence])[0], camera)
    return FrameReader(seq.frames, [0] * len(seq.frames), [seq.group], height, width, poses=seq.poses)


def read_depth(root, sequence, index: int) -> np.ndarray:
    """(H, W) float32 ground-truth depth ``sequences/XX/depth/NNNNNN.npy`` (synthetic datasets)."""
    path = Path(root) / "sequences" / sequence_names([sequence])[0] / "depth" / f"{int(index):06d}.npy"
    if not path.is_file():
        raise HrjaxError(f"depth file not found: {path}")
    try:
        depth = np.load(path)
    except (OSError, ValueError) as err:
        raise HrjaxError(f"cannot read depth file {path}: {err}") from err
    if depth.ndim != 2:
        raise HrjaxError(f"{path}: depth must be (H, W), got shape {depth.shape}")
    return depth.astype(np.float32)

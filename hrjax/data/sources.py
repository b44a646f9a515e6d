"""Pair sources (training) and frame readers (prediction) shared by the dataset loaders.

A pair is (reference = frame t, target = frame t + 1) of one sequence (docs/design.md notation
X^t, X^{t+1}). Every image of a camera group must have the size its calibration is for; images
are decoded, checked and resized on the calling thread, so ``load`` can run on a thread pool.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hrjax.data.images import read_image, resize_image
from hrjax.data.intrinsics import flip_intrinsics, resized_intrinsics
from hrjax.errors import HrjaxError


@dataclass(frozen=True)
class CameraGroup:
    """Frames that share one calibration: the original K and image size (H0, W0)."""

    K: np.ndarray  # (3, 3) float64, for the original image size
    size: tuple[int, int]
    source: str  # where K came from (named in errors)


def check_output_size(height: int, width: int, where: str) -> None:
    if int(height) < 1 or int(width) < 1:
        raise HrjaxError(f"{where}: height and width must be positive, got {height}x{width}")


def load_frame(path: Path, group: CameraGroup, height: int, width: int) -> np.ndarray:
    """Decode ``path``, check its size against ``group``, resize to (height, width)."""
    image = read_image(path)
    if image.shape[:2] != tuple(group.size):
        h, w = image.shape[:2]
        H0, W0 = group.size
        raise HrjaxError(
            f"{path}: image is {w}x{h}, expected {W0}x{H0} like the other frames calibrated by {group.source}"
        )
    return resize_image(image, height, width)


class PairSource:
    """Consecutive frame pairs with intrinsics; ``load(index, flip)`` returns one example.

    Args:
      pairs: (reference path, target path, group index) per example.
      groups: the camera groups the pairs refer to.
      height, width: output size.
    """

    def __init__(self, pairs: Sequence[tuple[Path, Path, int]], groups: Sequence[CameraGroup], height: int, width: int):
        check_output_size(height, width, type(self).__name__)
        if not pairs:
            raise HrjaxError(f"{type(self).__name__}: no frame pairs (each sequence needs at least 2 frames)")
        self.pairs = list(pairs)
        self.groups = list(groups)
        self.height = int(height)
        self.width = int(width)
        self._K = [resized_intrinsics(g.K, g.size, self.height, self.width) for g in self.groups]
        self._K_flipped = [flip_intrinsics(K, self.width) for K in self._K]

    def __len__(self) -> int:
        return len(self.pairs)

    def intrinsics(self, index: int, flip: bool = False) -> np.ndarray:
        """(3, 3) float32 K of example ``index`` at the output size."""
        group = self.pairs[index][2]
        return (self._K_flipped if flip else self._K)[group].copy()

    def load(self, index: int, flip: bool = False) -> dict[str, np.ndarray]:
        """{"target": (H, W, 3), "reference": (H, W, 3), "K": (3, 3)} float32; target = frame t+1.

        ``flip`` mirrors both images horizontally and sets cx' = (W - 1) - cx.
        """
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"pair index {index} out of range for {len(self.pairs)} pairs")
        reference_path, target_path, group = self.pairs[index]
        reference = load_frame(reference_path, self.groups[group], self.height, self.width)
        target = load_frame(target_path, self.groups[group], self.height, self.width)
        if flip:
            reference = reference[:, ::-1]
            target = target[:, ::-1]
        return {
            "target": np.ascontiguousarray(target, np.float32),
            "reference": np.ascontiguousarray(reference, np.float32),
            "K": self.intrinsics(index, flip),
        }


class FrameReader:
    """Frames in order at a fixed size with their intrinsics (for prediction and evaluation).

    ``reader[i]`` is (H, W, 3) float32; ``reader.K`` is (N, 3, 3) float32 (one K per frame);
    ``reader.paths`` the files; ``reader.poses`` (N, 4, 4) camera-to-world ground truth or None;
    iterate with ``batches(batch_size)`` to decode on threads.
    """

    def __init__(self, paths: Sequence[Path], group_of_frame: Sequence[int], groups: Sequence[CameraGroup],
                 height: int, width: int, poses: np.ndarray | None = None):
        check_output_size(height, width, type(self).__name__)
        if not paths:
            raise HrjaxError("FrameReader: no frames")
        self.paths = [Path(p) for p in paths]
        self._group_of_frame = list(group_of_frame)
        self.groups = list(groups)
        self.height = int(height)
        self.width = int(width)
        group_K = [resized_intrinsics(g.K, g.size, self.height, self.width) for g in self.groups]
        self.K = np.stack([group_K[g] for g in self._group_of_frame]).astype(np.float32)
        self.poses = poses  # (N, 4, 4) camera-to-world ground truth where the dataset has it

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def names(self) -> list[str]:
        return [p.stem for p in self.paths]

    def __getitem__(self, index: int) -> np.ndarray:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        index = index % len(self)
        return load_frame(self.paths[index], self.groups[self._group_of_frame[index]], self.height, self.width)

    def __iter__(self) -> Iterator[np.ndarray]:
        for images, _, _ in self.batches(1):
            yield images[0]

    def batches(self, batch_size: int, num_threads: int = 2, prefetch: int = 2, on_unreadable=None
                ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Yield (images (B, H, W, 3), K (B, 3, 3), frame indices (B,)) in order; the last batch may be short.

        ``on_unreadable(index, error)``, when given, is told of each frame that cannot be read
        or decoded (HrjaxError, OSError), which is then left out of its batch; without it the
        error propagates.
        """
        if batch_size < 1:
            raise HrjaxError(f"batch_size must be positive, got {batch_size}")
        starts = list(range(0, len(self), batch_size))
        with ThreadPoolExecutor(max(1, num_threads)) as pool:
            pending = []
            for position, start in enumerate(starts + [None] * prefetch):
                if start is not None:
                    indices = list(range(start, min(start + batch_size, len(self))))
                    pending.append((indices, [pool.submit(self.__getitem__, i) for i in indices]))
                if position >= prefetch and pending:
                    indices, futures = pending.pop(0)
                    images, kept = _readable(indices, futures, on_unreadable)
                    if kept:
                        yield np.stack(images), self.K[kept], np.asarray(kept)


def _readable(indices, futures, on_unreadable) -> tuple[list[np.ndarray], list[int]]:
    """The decoded frames of a batch and their indices, the unreadable ones reported and dropped."""
    images, kept = [], []
    for index, future in zip(indices, futures):
        try:
            images.append(future.result())
        except (HrjaxError, OSError) as err:
            if on_unreadable is None:
                raise
            on_unreadable(index, err)
            continue
        kept.append(index)
    return images, kept

"""Depth files: KITTI depth-benchmark 16-bit PNGs, Monodepth2's gt_depths.npz, saved predictions."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError

# KITTI depth benchmark: depth (m) = uint16 value / 256, value 0 = no measurement.
DEPTH_PNG_SCALE = 256.0


def read_depth_png(path: str | Path) -> np.ndarray:
    """(H, W) float32 depth in metres from a KITTI 16-bit PNG (0 where there is no measurement)."""
    import cv2

    path = str(path)
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise HrjaxError(f"{path}: cannot read as an image")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise HrjaxError(
            f"{path}: a KITTI depth PNG is one-channel 16-bit, got {image.dtype} with shape {image.shape}"
        )
    return image.astype(np.float32) / DEPTH_PNG_SCALE


def write_depth_png(path: str | Path, depth) -> None:
    """Write (H, W) depth in metres as a KITTI 16-bit PNG: round(depth * 256), 0 where invalid.

    Depths <= 0 or not finite are written as 0; depths beyond 65535 / 256 m are clipped.
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    value = np.where(valid, np.round(np.where(valid, depth, 0.0) * DEPTH_PNG_SCALE), 0.0)
    if not cv2.imwrite(str(path), np.clip(value, 0, 65535).astype(np.uint16)):
        raise HrjaxError(f"{path}: cannot write PNG")


def _npz_array(path: str, archive, keys: tuple[str, ...]):
    names = list(archive.files)
    for key in keys:
        if key in names:
            return archive[key]
    if len(names) == 1:
        return archive[names[0]]
    raise HrjaxError(f"{path}: expected an array named {' or '.join(repr(k) for k in keys)}, found {names}")


def _read_array(path: str, keys: tuple[str, ...], allow_pickle: bool):
    data = np.load(path, allow_pickle=allow_pickle, encoding="latin1")
    if isinstance(data, np.lib.npyio.NpzFile):
        with data:
            return _npz_array(path, data, keys)
    return data


def _load_array_file(path: str, keys: tuple[str, ...]):
    """An array (or object array of arrays) from .npy / .npz."""
    try:
        try:
            return _read_array(path, keys, allow_pickle=False)
        except ValueError as err:
            # Monodepth2 saves gt maps of different sizes as an object (pickled) array.
            if "allow_pickle" not in str(err):
                raise
            return _read_array(path, keys, allow_pickle=True)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as err:
        raise HrjaxError(f"{path}: cannot read as .npy / .npz ({err})") from None


def _as_image_list(path: str, array, what: str) -> list[np.ndarray]:
    if array.dtype == object:
        images = [np.asarray(a) for a in array]
    elif array.ndim == 3:
        images = list(array)
    elif array.ndim == 4 and array.shape[1] == 1:
        images = list(array[:, 0])  # (N, 1, H, W), as Monodepth2 saves disparities
    elif array.ndim == 2:
        images = [array]
    else:
        raise HrjaxError(f"{path}: expected (N, H, W) {what}, got shape {array.shape}")
    for k, image in enumerate(images):
        if image.ndim != 2:
            raise HrjaxError(f"{path}: {what} {k} has shape {image.shape}, expected (H, W)")
    return images


def load_gt_depths(path: str | Path) -> list[np.ndarray]:
    """Ground-truth depth maps: Monodepth2's gt_depths.npz (key "data") or a folder of 16-bit PNGs.

    A folder is read in sorted file-name order.
    """
    path = str(path)
    if Path(path).is_dir():
        files = sorted(Path(path).glob("*.png"))
        if not files:
            raise HrjaxError(f"{path}: no .png depth files in folder")
        return [read_depth_png(f) for f in files]
    if not Path(path).exists():
        raise HrjaxError(f"{path}: ground-truth depth file not found")
    return _as_image_list(path, _load_array_file(path, ("data",)), "ground-truth depth")


def load_predictions(path: str | Path) -> list[np.ndarray]:
    """Saved predictions: .npy or .npz of (N, H, W) (or (N, 1, H, W)) disparities or depths."""
    path = str(path)
    if not Path(path).exists():
        raise HrjaxError(f"{path}: prediction file not found")
    array = _load_array_file(path, ("data", "pred", "disp", "depth"))
    return _as_image_list(path, array, "prediction")

"""Image decoding and resizing with OpenCV (thread-safe; OpenCV releases the GIL)."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from hrjax.errors import HrjaxError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


def read_image(path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]; grey images are replicated to 3 channels, alpha dropped."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise HrjaxError(f"image not found: {path}") from None
    except OSError as err:
        raise HrjaxError(f"cannot read image {path}: {err}") from err
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise HrjaxError(f"cannot decode image (corrupt or not an image): {path}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    elif image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    else:
        raise HrjaxError(f"unsupported number of channels {image.shape[2]} in {path}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    if image.dtype == np.uint16:
        return image.astype(np.float32) * np.float32(1.0 / 65535.0)
    if image.dtype == np.float32:
        return np.clip(image, 0.0, 1.0)
    raise HrjaxError(f"unsupported pixel type {image.dtype} in {path}")


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize (H0, W0, C) to (height, width): area averaging when shrinking, bilinear otherwise.

    Both OpenCV modes place pixel centres at (u + 0.5) * scale - 0.5, matching
    ``scale_intrinsics``.
    """
    h0, w0 = image.shape[:2]
    if (h0, w0) == (height, width):
        return image
    shrink = height <= h0 and width <= w0
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    out = cv2.resize(image, (width, height), interpolation=interpolation)
    return out.reshape(height, width, image.shape[2])


def image_size(path) -> tuple[int, int]:
    """(H, W) of an image file, from the PNG header when possible (no decoding)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except FileNotFoundError:
        raise HrjaxError(f"image not found: {path}") from None
    except OSError as err:
        raise HrjaxError(f"cannot read image {path}: {err}") from err
    if len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return int(height), int(width)
    return read_image(path).shape[:2]


def list_images(folder) -> list[Path]:
    """Image files of ``folder`` sorted by name (HrjaxError if the folder is missing or empty)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise HrjaxError(f"image folder not found: {folder}")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not paths:
        raise HrjaxError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return paths

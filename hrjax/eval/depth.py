"""Single-image depth metrics of the Eigen protocol, as Monodepth2 evaluates them (float64 NumPy).

Per image: valid pixels are gt in (min_depth, max_depth) inside the crop; the prediction is
multiplied by `scale`, optionally by the median ratio median(gt) / median(pred) of the valid
pixels, clamped to [min_depth, max_depth]; then abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3.
Over images, each metric is the mean of the per-image values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np

from hrjax.errors import HrjaxError

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Garg et al. (ECCV 2016) crop, which Monodepth2 applies for its "eigen" split:
# rows top..bottom, columns left..right as fractions of the gt size.
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)

# "eigen" / "garg": Garg crop and gt in (min, max); "none": gt in (min, max) on the whole image;
# "benchmark": every gt > 0 (Monodepth2 for splits other than "eigen").
CROPS = ("eigen", "garg", "none", "benchmark")
PRED_KINDS = ("disparity", "depth")


def crop_mask(shape: tuple[int, int], crop: str = "eigen") -> np.ndarray:
    """(H, W) bool: the pixels inside the crop for a gt image of `shape`."""
    if crop not in CROPS:
        raise HrjaxError(f"unknown depth crop '{crop}'; choose one of {', '.join(CROPS)}")
    height, width = shape
    mask = np.zeros((height, width), dtype=bool)
    if crop in ("eigen", "garg"):
        top, bottom, left, right = (
            np.array([GARG_CROP[0] * height, GARG_CROP[1] * height, GARG_CROP[2] * width, GARG_CROP[3] * width])
            .astype(np.int32)
        )
        mask[top:bottom, left:right] = True
    else:
        mask[:] = True
    return mask


def valid_mask(gt: np.ndarray, crop: str = "eigen", min_depth: float = 1e-3, max_depth: float = 80.0) -> np.ndarray:
    """(H, W) bool: the ground-truth pixels the protocol evaluates."""
    inside = crop_mask(gt.shape, crop)
    if crop == "benchmark":
        return inside & (gt > 0)
    return inside & (gt > min_depth) & (gt < max_depth)


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """The seven metrics over matching 1-D arrays of valid gt and (scaled, clamped) pred depths."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def depth_metrics(
    gt,
    pred,
    *,
    crop: str = "eigen",
    median_scaling: bool = True,
    scale: float = 1.0,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> dict:
    """Metrics of one (H, W) predicted depth against (H, W) ground truth (0 = no measurement).

    Returns the seven metrics, `ratio` (median(gt) / median(pred * scale) over the valid
    pixels, applied only when median_scaling) and `num_valid`.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise HrjaxError(f"depth prediction {pred.shape} and ground truth {gt.shape} must be the same (H, W)")
    mask = valid_mask(gt, crop, min_depth, max_depth)
    if not mask.any():
        raise HrjaxError(f"no valid ground-truth pixel (crop '{crop}', depth range ({min_depth}, {max_depth}))")
    gt_valid = gt[mask]
    pred_valid = pred[mask] * scale
    ratio = float(np.median(gt_valid) / np.median(pred_valid))
    if median_scaling:
        pred_valid = pred_valid * ratio
    pred_valid = np.clip(pred_valid, min_depth, max_depth)
    metrics = compute_depth_errors(gt_valid, pred_valid)
    metrics["ratio"] = ratio
    metrics["num_valid"] = int(mask.sum())
    return metrics


def mean_depth_metrics(per_image: Sequence[dict]) -> dict:
    """Mean of each metric over images, with Monodepth2's scale summary.

    ratio_median: median of the per-image ratios; ratio_std: std of ratios / ratio_median.
    """
    if len(per_image) == 0:
        raise HrjaxError("no images to average depth metrics over")
    mean = {name: float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}
    ratios = np.array([m["ratio"] for m in per_image])
    med = float(np.median(ratios))
    mean["ratio_median"] = med
    mean["ratio_std"] = float(np.std(ratios / med))
    mean["num_images"] = len(per_image)
    return mean


def prediction_to_depth(pred, gt_shape: tuple[int, int], kind: str = "disparity") -> np.ndarray:
    """Resize one (h, w) prediction to the gt size (cv2 bilinear, as Monodepth2) and make it depth.

    kind "disparity" resizes the disparity and inverts it; "depth" resizes the depth.
    """
    import cv2

    if kind not in PRED_KINDS:
        raise HrjaxError(f"unknown prediction kind '{kind}'; choose one of {', '.join(PRED_KINDS)}")
    pred = np.asarray(pred)
    if pred.ndim != 2:
        raise HrjaxError(f"a prediction must be one (H, W) map, got shape {pred.shape}")
    if pred.dtype not in (np.float32, np.float64):
        pred = pred.astype(np.float32)
    height, width = gt_shape
    resized = cv2.resize(pred, (width, height)).astype(np.float64)
    if kind == "disparity":
        with np.errstate(divide="ignore"):
            return 1.0 / resized
    return resized


@dataclasses.dataclass(frozen=True)
class DepthEvaluation:
    """mean: averaged metrics (see mean_depth_metrics); per_image: one dict per image."""

    mean: dict
    per_image: list


def evaluate_depth_pairs(
    pairs: Iterable,
    *,
    pred_kind: str = "disparity",
    crop: str = "eigen",
    median_scaling: bool = True,
    scale: float = 1.0,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    progress: bool = False,
    total: int | None = None,
) -> DepthEvaluation:
    """Evaluate (gt (H, W), pred (h, w)) pairs: predictions are resized to their gt first.

    `pairs` may be any iterable (saved arrays, or a model run lazily image by image).
    """
    if pred_kind not in PRED_KINDS:
        raise HrjaxError(f"unknown prediction kind '{pred_kind}'; choose one of {', '.join(PRED_KINDS)}")
    if progress:
        from tqdm import tqdm

        pairs = tqdm(pairs, total=total, desc="evaluate depth", unit="image")
    per_image = []
    for gt, pred in pairs:
        gt = np.asarray(gt, dtype=np.float64)
        depth = prediction_to_depth(pred, gt.shape, pred_kind)
        try:
            per_image.append(
                depth_metrics(
                    gt,
                    depth,
                    crop=crop,
                    median_scaling=median_scaling,
                    scale=scale,
                    min_depth=min_depth,
                    max_depth=max_depth,
                )
            )
        except HrjaxError as err:
            raise HrjaxError(f"image {len(per_image)}: {err}") from None
    return DepthEvaluation(mean_depth_metrics(per_image), per_image)

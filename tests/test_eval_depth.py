"""Eigen-protocol depth metrics (Monodepth2): hand-computed values and the protocol's rules."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hrjax.errors import HrjaxError
from hrjax.eval.depth import (
    crop_mask,
    depth_metrics,
    evaluate_depth_pairs,
    mean_depth_metrics,
    prediction_to_depth,
    valid_mask,
)


def test_garg_crop_on_kitti_size():
    # 0.40810811 * 375 = 153.04, 0.99189189 * 375 = 371.96, 0.03594771 * 1242 = 44.65,
    # 0.96405229 * 1242 = 1197.35, truncated
    mask = crop_mask((375, 1242), "eigen")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)
    assert mask.sum() == (371 - 153) * (1197 - 44)
    np.testing.assert_array_equal(crop_mask((375, 1242), "garg"), mask)
    assert crop_mask((375, 1242), "none").all()


def test_hand_computed_two_pixels():
    gt = np.array([[2.0, 4.0]])
    pred = np.array([[1.0, 8.0]])
    m = depth_metrics(gt, pred, crop="none", median_scaling=False)
    assert m["abs_rel"] == pytest.approx((1 / 2 + 4 / 4) / 2)
    assert m["sq_rel"] == pytest.approx((1 / 2 + 16 / 4) / 2)
    assert m["rmse"] == pytest.approx(np.sqrt((1 + 16) / 2))
    assert m["rmse_log"] == pytest.approx(np.log(2))
    assert (m["a1"], m["a2"], m["a3"]) == (0.0, 0.0, 0.0)  # both ratios are exactly 2 > 1.25^3
    assert m["ratio"] == pytest.approx(3.0 / 4.5) and m["num_valid"] == 2
    # with median scaling: pred * 2/3 = [2/3, 16/3]
    m = depth_metrics(gt, pred, crop="none")
    p = np.array([2 / 3, 16 / 3])
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs([2, 4] - p) / [2, 4]))
    # thresholds: max(2 / (2/3), (2/3) / 2) = 3 and max(4 / (16/3), (16/3) / 4) = 4/3
    assert (m["a1"], m["a2"], m["a3"]) == (0.0, 0.5, 0.5)


def test_thresholds_hand_computed():
    gt = np.array([[10.0, 10.0, 10.0, 10.0]])
    pred = np.array([[11.0, 14.0, 18.0, 30.0]])  # ratios 1.1, 1.4, 1.8, 3.0
    m = depth_metrics(gt, pred, crop="none", median_scaling=False)
    assert (m["a1"], m["a2"], m["a3"]) == (0.25, 0.5, 0.75)


def test_pure_scale_and_median_scaling():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 39, size=(40, 60))  # 2 * gt stays below 80 m
    m = depth_metrics(gt, 2 * gt, crop="none")
    assert m["ratio"] == pytest.approx(0.5)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["a1"] == 1.0
    m = depth_metrics(gt, 2 * gt, crop="none", median_scaling=False)
    assert m["abs_rel"] == pytest.approx(1.0)
    assert m["rmse_log"] == pytest.approx(np.log(2))
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean(gt**2)))
    assert m["sq_rel"] == pytest.approx(np.mean(gt))
    m = depth_metrics(gt, 2 * gt, crop="none", median_scaling=False, scale=0.5)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    # scale is applied before the median ratio is taken
    assert depth_metrics(gt, gt, crop="none", scale=4.0)["ratio"] == pytest.approx(0.25)


def test_only_valid_pixels_inside_the_crop_count():
    rng = np.random.default_rng(1)
    gt = rng.uniform(5, 50, size=(100, 200))
    pred = gt * rng.uniform(0.9, 1.1, size=gt.shape)
    reference = depth_metrics(gt, pred)
    outside = ~crop_mask(gt.shape, "eigen")
    gt2, pred2 = gt.copy(), pred.copy()
    pred2[outside] = 1e4  # garbage outside the crop is ignored
    inside = crop_mask(gt.shape, "eigen")
    holes = inside & (rng.uniform(size=gt.shape) < 0.2)
    gt2[holes] = 0.0  # no measurement
    far = inside & ~holes & (rng.uniform(size=gt.shape) < 0.1)
    gt2[far] = 85.0  # beyond max_depth
    m = depth_metrics(gt2, pred2)
    keep = inside & ~holes & ~far
    assert m["num_valid"] == keep.sum()
    expected = depth_metrics(gt[keep][None], pred[keep][None], crop="none")
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "ratio"):
        assert m[key] == pytest.approx(expected[key], rel=1e-12), key
    assert m["num_valid"] < reference["num_valid"]
    # "benchmark" keeps every gt > 0, also beyond 80 m
    assert valid_mask(gt2, "benchmark").sum() == (gt2 > 0).sum()


def test_prediction_is_clamped_after_scaling():
    gt = np.array([[10.0, 20.0, 30.0]])
    pred = np.array([[10.0, 20.0, 1e6]])
    m = depth_metrics(gt, pred, crop="none", median_scaling=False)
    assert m["rmse"] == pytest.approx(np.sqrt((80.0 - 30.0) ** 2 / 3))
    m = depth_metrics(gt, np.array([[0.0, 20.0, 30.0]]), crop="none", median_scaling=False)
    assert m["abs_rel"] == pytest.approx((10 - 1e-3) / 10 / 3)


def test_mean_is_over_images_not_pixels():
    gt_a, pred_a = np.full((1, 2), 10.0), np.full((1, 2), 20.0)  # abs_rel 1, 2 pixels
    gt_b, pred_b = np.full((1, 8), 10.0), np.full((1, 8), 10.0)  # abs_rel 0, 8 pixels
    per_image = [depth_metrics(g, p, crop="none", median_scaling=False) for g, p in ((gt_a, pred_a), (gt_b, pred_b))]
    mean = mean_depth_metrics(per_image)
    assert mean["abs_rel"] == pytest.approx(0.5)  # pooled over pixels it would be 0.2
    assert mean["num_images"] == 2


def test_ratio_summary_as_monodepth2_prints_it():
    per_image = [{**dict.fromkeys(("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"), 0.0), "ratio": r}
                 for r in (1.0, 2.0, 4.0)]
    mean = mean_depth_metrics(per_image)
    assert mean["ratio_median"] == 2.0
    assert mean["ratio_std"] == pytest.approx(np.std([0.5, 1.0, 2.0]))


def test_prediction_resized_to_gt_then_inverted():
    disp = np.random.default_rng(0).uniform(0.05, 0.5, size=(12, 40)).astype(np.float32)
    depth = prediction_to_depth(disp, (30, 100), "disparity")
    np.testing.assert_allclose(depth, 1.0 / cv2.resize(disp, (100, 30)).astype(np.float64))
    np.testing.assert_allclose(prediction_to_depth(np.full((6, 20), 0.25), (30, 100)), 4.0)
    np.testing.assert_allclose(prediction_to_depth(np.full((6, 20), 7.0), (30, 100), "depth"), 7.0)


def test_evaluate_pairs_matches_per_image_metrics():
    rng = np.random.default_rng(3)
    gts = [rng.uniform(3, 60, size=(60, 200)) * (rng.uniform(size=(60, 200)) < 0.3) for _ in range(3)]
    disps = [rng.uniform(0.02, 0.3, size=(24, 80)).astype(np.float32) for _ in range(3)]
    result = evaluate_depth_pairs(zip(gts, disps))
    for gt, disp, got in zip(gts, disps, result.per_image):
        want = depth_metrics(gt, 1.0 / cv2.resize(disp, (200, 60)).astype(np.float64))
        assert got == pytest.approx(want, rel=1e-12)
    assert result.mean["abs_rel"] == pytest.approx(np.mean([m["abs_rel"] for m in result.per_image]))


def test_errors():
    with pytest.raises(HrjaxError, match="no valid ground-truth pixel"):
        depth_metrics(np.zeros((4, 4)), np.ones((4, 4)))
    with pytest.raises(HrjaxError, match="same"):
        depth_metrics(np.ones((4, 4)), np.ones((4, 5)))
    with pytest.raises(HrjaxError, match="unknown depth crop"):
        depth_metrics(np.ones((4, 4)), np.ones((4, 4)), crop="kitti")
    with pytest.raises(HrjaxError, match="image 1: no valid"):
        evaluate_depth_pairs([(np.ones((4, 4)), np.ones((2, 2))), (np.zeros((4, 4)), np.ones((2, 2)))], crop="none")

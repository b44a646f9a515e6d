"""KITTI odometry metrics: closed-form trajectories, invariances, and the real KITTI files."""

from __future__ import annotations

import numpy as np
import pytest

from hrjax.errors import HrjaxError
from hrjax.eval.odometry import (
    ALIGN_MODES,
    SEGMENT_LENGTHS,
    chain_relative_poses,
    evaluate_odometry,
    odometry_errors,
    segment_errors,
    snippet_ate,
    umeyama_alignment,
)
from hrjax.eval.trajectory_io import load_trajectory, match_to_ground_truth


def rot_y(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def straight_line(num_frames, step=1.0):
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, 2, 3] = step * np.arange(num_frames)
    return poses


def chain(motion, num_frames):
    """P_0 = I, P_k = P_{k-1} @ motion."""
    poses = [np.eye(4)]
    for _ in range(num_frames - 1):
        poses.append(poses[-1] @ motion)
    return np.asarray(poses)


def wiggly(num_frames, seed):
    """A curved, hilly drive with 1 m steps and a small random yaw / pitch per frame."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(num_frames - 1):
        motion = np.eye(4)
        motion[:3, :3] = rot_y(rng.normal(0, 0.01)) @ rot_x(rng.normal(0, 0.003))
        motion[:3, 3] = [rng.normal(0, 0.02), rng.normal(0, 0.01), 1.0]
        poses.append(poses[-1] @ motion)
    return np.asarray(poses)


def perturbed(poses, seed, sigma_t=0.01, sigma_r=0.002):
    """Each relative motion of `poses` disturbed a little, chained again."""
    rng = np.random.default_rng(seed)
    out = [poses[0]]
    for a, b in zip(poses[:-1], poses[1:]):
        motion = np.linalg.inv(a) @ b
        noise = np.eye(4)
        noise[:3, :3] = rot_y(rng.normal(0, sigma_r)) @ rot_x(rng.normal(0, sigma_r))
        noise[:3, 3] = rng.normal(0, sigma_t, 3)
        out.append(out[-1] @ motion @ noise)
    return np.asarray(out)


def segment_counts(num_frames):
    """Segments per length on a 1 m-step line: a length-L segment spans L + 1 frames."""
    return {L: len(range(0, num_frames - int(L) - 1, 10)) for L in SEGMENT_LENGTHS}


# ---------------------------------------------------------------- closed forms


def test_pure_scale_error_without_alignment():
    n, s = 1001, 1.1
    gt = straight_line(n)
    pred = straight_line(n, step=s)
    m = odometry_errors(gt, pred, "none")
    # The end frame is the first with distance > start + L, i.e. L + 1 m further on a 1 m grid,
    # so every segment of length L has translation error (s - 1)(L + 1).
    counts = segment_counts(n)
    per_metre = [(s - 1) * (L + 1) / L for L, c in counts.items() for _ in range(c)]
    assert m["t_rel"] == pytest.approx(100 * np.mean(per_metre), rel=1e-12)
    assert m["r_rel"] == pytest.approx(0.0, abs=1e-9)
    assert m["rpe_trans"] == pytest.approx(s - 1, rel=1e-12)
    assert m["rpe_rot"] == pytest.approx(0.0, abs=1e-9)
    assert m["ate"] == pytest.approx((s - 1) * np.sqrt(np.mean(np.arange(n) ** 2.0)), rel=1e-12)


@pytest.mark.parametrize("align", ["scale", "scale_7dof", "7dof"])
def test_scale_alignments_remove_a_pure_scale_error(align):
    gt = straight_line(901)
    m = odometry_errors(gt, straight_line(901, step=0.37), align)
    assert m["t_rel"] == pytest.approx(0.0, abs=1e-9)
    assert m["ate"] == pytest.approx(0.0, abs=1e-9)
    assert m["rpe_trans"] == pytest.approx(0.0, abs=1e-10)


def test_constant_yaw_drift_matches_the_dirichlet_sums():
    n, omega = 1001, 1e-3
    gt = straight_line(n)
    motion = np.eye(4)
    motion[:3, :3] = rot_y(omega)
    motion[2, 3] = 1.0
    pred = chain(motion, n)
    m = odometry_errors(gt, pred, "none")
    t_err, r_err = [], []
    for L, count in segment_counts(n).items():
        k = L + 1  # steps in the segment
        # translation of motion^k: sum_j R_y(j w) e_z = (S_x, 0, S_z)
        common = np.sin(k * omega / 2) / np.sin(omega / 2)
        s_x = common * np.sin((k - 1) * omega / 2)
        s_z = common * np.cos((k - 1) * omega / 2)
        t_err += [np.hypot(s_x, k - s_z) / L] * count
        r_err += [k * omega / L] * count
    assert m["t_rel"] == pytest.approx(100 * np.mean(t_err), rel=1e-9)
    assert m["r_rel"] == pytest.approx(np.degrees(np.mean(r_err)) * 100, rel=1e-9)
    assert m["rpe_rot"] == pytest.approx(np.degrees(omega), rel=1e-9)
    assert m["rpe_trans"] == pytest.approx(0.0, abs=1e-12)


def test_segment_end_is_the_first_frame_beyond_the_length():
    # 101 frames at 1 m cover exactly 100 m: no frame lies *beyond* 100 m.
    with pytest.raises(HrjaxError, match="too short"):
        odometry_errors(straight_line(101), straight_line(101))
    gt = straight_line(102)
    segs = segment_errors(gt, gt, np.arange(102))
    assert segs.first_frame.tolist() == [0] and segs.length.tolist() == [100.0]
    # starts every 10 frames
    segs = segment_errors(straight_line(400), straight_line(400), np.arange(400))
    assert sorted(set(segs.first_frame.tolist())) == list(range(0, 299, 10))  # 290 + 101 = 391 <= 399


def test_missing_frames_skip_their_segments_and_pairs():
    n, s = 301, 1.2
    gt, pred = straight_line(n), straight_line(n, step=s)
    keep = np.setdiff1d(np.arange(n), [30, 101])
    full = evaluate_odometry(gt, pred, "none")
    part = evaluate_odometry(gt, pred[keep], "none", frame_indices=keep)
    # L=100: starts 0..190 (20), minus 0->101 and 30->131; L=200: starts 0..90 (10), minus 30->231
    lengths = part.segments.length
    assert (lengths == 100).sum() == 18 and (lengths == 200).sum() == 9 and len(lengths) == 27
    dropped = np.isin(full.segments.first_frame, [0, 30]) & (full.segments.length == 100)
    dropped |= (full.segments.first_frame == 30) & (full.segments.length == 200)
    assert part.metrics["t_rel"] == pytest.approx(100 * np.mean(full.segments.t_err[~dropped]), rel=1e-12)
    # RPE over the pairs (i, i+1) that both remain: 300 pairs minus the 4 touching 30 or 101
    assert part.metrics["rpe_trans"] == pytest.approx(s - 1, rel=1e-12)
    assert np.count_nonzero(np.diff(keep) == 1) == 296


def test_umeyama_recovers_a_known_similarity():
    gt = wiggly(400, seed=0)
    R, t, c = rot_y(0.7) @ rot_x(-0.2), np.array([3.0, -1.0, 20.0]), 0.25
    pts = gt[:, :3, 3]
    source = (pts - t) @ R / c  # so that c R source + t = pts
    R_hat, t_hat, c_hat = umeyama_alignment(source, pts, with_scale=True)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-9)
    assert c_hat == pytest.approx(c, rel=1e-12)
    R6, _, c6 = umeyama_alignment(pts @ R.T + t, pts, with_scale=False)
    np.testing.assert_allclose(R6, R.T, atol=1e-12)
    assert c6 == 1.0


def test_invariances():
    gt = wiggly(1100, seed=1)
    pred = perturbed(gt, seed=2)
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = rot_y(1.1) @ rot_x(0.3), [40.0, 2.0, -7.0]
    scaled = pred.copy()
    scaled[:, :3, 3] *= 3.7

    base = {a: odometry_errors(gt, pred, a) for a in ("none", "scale", "scale_7dof", "7dof", "6dof")}
    # t_rel with a fitted scale ignores a global scale of the prediction
    for align in ("scale", "scale_7dof", "7dof"):
        moved = odometry_errors(gt, scaled, align)
        for key in ("t_rel", "r_rel", "ate", "rpe_trans", "rpe_rot"):
            assert moved[key] == pytest.approx(base[align][key], rel=1e-9), (align, key)
    # ... but not without one
    assert odometry_errors(gt, scaled, "none")["t_rel"] > 10 * base["none"]["t_rel"]
    # re-basing makes every mode blind to the prediction's world frame
    for align, metrics in base.items():
        moved = odometry_errors(gt, world @ pred, align)
        for key, value in metrics.items():
            assert moved[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (align, key)
    # rigid alignment leaves relative motions alone; a similarity only rescales them
    for key in ("t_rel", "r_rel", "rpe_trans", "rpe_rot"):
        assert base["6dof"][key] == pytest.approx(base["none"][key], rel=1e-9)
        assert base["7dof"][key] == pytest.approx(base["scale_7dof"][key], rel=1e-9)
    assert base["7dof"]["ate"] <= base["6dof"]["ate"] + 1e-12
    assert base["6dof"]["ate"] <= base["none"]["ate"] + 1e-12
    assert base["none"]["t_rel"] > 0 and base["none"]["r_rel"] > 0


def test_chaining_relative_poses_rebuilds_the_trajectory():
    gt = wiggly(50, seed=3)
    T_ref_from_tgt = np.linalg.inv(gt[:-1]) @ gt[1:]  # frame t+1 seen from frame t
    np.testing.assert_allclose(chain_relative_poses(T_ref_from_tgt, start=gt[0]), gt, atol=1e-9)
    rebuilt = chain_relative_poses(T_ref_from_tgt)
    np.testing.assert_allclose(rebuilt[0], np.eye(4))
    assert odometry_errors(gt, rebuilt, "none", lengths=(20.0,))["ate"] == pytest.approx(0.0, abs=1e-9)


def test_errors_are_clear():
    gt = straight_line(300)
    with pytest.raises(HrjaxError, match="299 predicted poses for 300"):
        odometry_errors(gt, gt[:-1])
    with pytest.raises(HrjaxError, match="unknown alignment"):
        odometry_errors(gt, gt, "sim3")
    with pytest.raises(HrjaxError, match="too short"):
        odometry_errors(straight_line(50), straight_line(50), "7dof")
    with pytest.raises(HrjaxError, match="no segment"):
        # only the first 100 frames predicted: no segment ends inside them
        odometry_errors(gt, gt[:100], frame_indices=np.arange(100))


# ---------------------------------------------------------------- snippet ATE


def test_snippet_ate_closed_form_with_lateral_drift():
    n, a = 12, 0.05
    gt = straight_line(n)
    motion = np.eye(4)
    motion[0, 3], motion[2, 3] = a, 1.0
    pred = chain(motion, n)
    # positions of a snippet: k * (-a, 0, -1) against k * (0, 0, -1), k < L frames; with the
    # fitted scale 1 / (1 + a^2) the squared residual is k^2 a^2 / (1 + a^2), and the error
    # is sqrt(sum) / L. Snippets start at frames 0..n-2, the last ones shorter.
    expected = []
    for i in range(n - 1):
        L = min(5, n - i)
        expected.append(np.sqrt(sum(k * k for k in range(L)) * a * a / (1 + a * a)) / L)
    mean, std = snippet_ate(gt, pred)
    assert mean == pytest.approx(np.mean(expected), rel=1e-12)
    assert std == pytest.approx(np.std(expected), rel=1e-9)
    # a global scale of the prediction is fitted away per snippet
    scaled = pred.copy()
    scaled[:, :3, 3] *= 0.1
    assert snippet_ate(gt, scaled)[0] == pytest.approx(mean, rel=1e-12)
    assert snippet_ate(gt, gt)[0] == pytest.approx(0.0, abs=1e-12)


def test_snippet_ate_needs_matching_trajectories():
    with pytest.raises(HrjaxError):
        snippet_ate(straight_line(10), straight_line(9))


# ---------------------------------------------------------------- real KITTI files

# kitti-odom-eval @ 4b850b08, `eval_odom.py --result result/example_0/ --align 7dof` (misc/run_eg.jpeg)
PUBLISHED_7DOF = {
    "09": dict(t_rel=2.884112511407129, r_rel=0.24905618674615418, ate=8.38661922878607,
               rpe_trans=0.34341307706920193, rpe_rot=0.0633886066529585),
    "10": dict(t_rel=3.297839536933298, r_rel=0.3045899519453301, ate=6.630158107185018,
               rpe_trans=0.04735256371856307, rpe_rot=0.06626406473816236),
}


@pytest.mark.parametrize("seq", ["09", "10"])
def test_official_poses_against_themselves(kitti_samples, seq):
    gt = load_trajectory(kitti_samples / "kitti_odometry" / "poses" / f"{seq}.txt").poses
    for align in ("none", "7dof"):
        m = odometry_errors(gt, gt, align)
        # arccos of a trace that rounds to 1 - 1e-16 is ~1e-8 rad: zero to float precision
        assert m["t_rel"] == pytest.approx(0.0, abs=1e-9)
        assert m["r_rel"] == pytest.approx(0.0, abs=1e-4)
        assert m["ate"] == pytest.approx(0.0, abs=1e-9)
        assert m["rpe_trans"] == pytest.approx(0.0, abs=1e-9)
        assert m["rpe_rot"] == pytest.approx(0.0, abs=1e-4)


@pytest.mark.parametrize("seq", ["09", "10"])
def test_df_vo_matches_published_kitti_odom_eval(kitti_samples, seq):
    gt = load_trajectory(kitti_samples / "kitti_odometry" / "poses" / f"{seq}.txt")
    pred = load_trajectory(kitti_samples / "kitti_odom_eval_examples" / "example_0" / f"{seq}.txt")
    m = odometry_errors(gt.poses, pred.poses, "7dof", frame_indices=match_to_ground_truth(gt, pred))
    for key, value in PUBLISHED_7DOF[seq].items():
        # rotation angles come from arccos near 1, which amplifies rounding: 1e-11 relative there
        assert m[key] == pytest.approx(value, rel=1e-12 if key in ("t_rel", "ate") else 1e-9), key


def test_orb_slam_matches_evo_ape(kitti_samples):
    gt = load_trajectory(kitti_samples / "kitti_odometry" / "poses" / "00.txt").poses
    pred = load_trajectory(kitti_samples / "evo_testdata" / "KITTI_00_ORB.txt").poses
    evo_rmse = 1.3034497145650266  # evo_ape, SE(3) Umeyama alignment, stats.json
    # evo aligns the trajectories as they are
    assert odometry_errors(gt, pred, "6dof", rebase_first=False)["ate"] == pytest.approx(evo_rmse, rel=1e-12)
    # kitti-odom-eval re-bases first; ORB's first rotation has 0.99999994 on its diagonal, so
    # inv(first pose) stretches the positions by ~6e-8 (3e-5 m at 500 m)
    assert odometry_errors(gt, pred, "6dof")["ate"] == pytest.approx(evo_rmse, rel=1e-5)


@pytest.mark.parametrize("align", ALIGN_MODES)
def test_a_prediction_that_does_not_move_gets_the_scale_zero_limit(align):
    """Zero motion (a collapsed PoseNet, the baseline) is scored, not turned into NaN."""
    yaw = 0.003
    motion = np.eye(4)
    motion[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    motion[2, 3] = 1.0
    gt = chain_relative_poses(np.tile(motion, (150, 1, 1)))
    still = np.tile(np.eye(4), (151, 1, 1))
    result = evaluate_odometry(gt, still, align)
    assert all(np.isfinite(v) for v in result.metrics.values())
    xyz = gt[:, :3, 3]
    if align in ("7dof", "6dof"):  # the best constant position is the mean
        expected = np.sqrt(np.mean(np.sum((xyz - xyz.mean(0)) ** 2, axis=1)))
    else:  # every position stays at the origin (frame 0's position after re-basing)
        expected = np.sqrt(np.mean(np.sum(xyz**2, axis=1)))
    assert result.metrics["ate"] == pytest.approx(expected, rel=1e-12)
    # standing still: a segment's error is its whole ground-truth motion, chord over nominal length
    assert 95.0 < result.metrics["t_rel"] < 102.0

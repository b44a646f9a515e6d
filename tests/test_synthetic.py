"""The synthetic street: exact depth and poses (checked by warping), determinism, layout, CLI."""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest

from hrjax.cli import main as cli_main
from hrjax.data import KittiOdometryPairs, read_depth, read_poses
from hrjax.data import synthetic as S
from hrjax.data.intrinsics import kitti_camera_matrix
from hrjax.errors import HrjaxError
from hrjax.geometry import inverse_warp

H, W = 128, 416
_inverse_warp = jax.jit(inverse_warp)


@pytest.fixture(scope="module")
def pair():
    return S.synthetic_pair(H, W, seed=0, frame=5)


def _warp_next_into_current(pair, T_next_from_current):
    """Synthesise frame t (the warp's target) from frame t+1 with frame t's exact depth."""
    image, valid, projected, sampled = _inverse_warp(
        pair["target"],
        pair["reference_depth"],
        np.asarray(T_next_from_current, np.float32),
        np.asarray(pair["K"], np.float32),
        ref_depth=pair["target_depth"],
    )
    return np.asarray(image), np.asarray(valid) > 0, np.asarray(projected), np.asarray(sampled)


def test_warp_with_exact_depth_and_pose_reproduces_the_frame(pair):
    T_next_from_current = np.linalg.inv(pair["T_ref_from_tgt"])
    image, valid, projected, sampled = _warp_next_into_current(pair, T_next_from_current)
    # Disocclusions: where the point seen in frame t is hidden in frame t+1, the sampled
    # reference depth is smaller than the projected one.
    visible = np.abs(projected - sampled) / (projected + sampled) < 0.01
    mask = valid & visible
    assert mask.mean() > 0.6
    error = np.abs(image - pair["reference"]).mean(-1)
    assert np.median(error[mask]) < 3e-3
    assert np.percentile(error[mask], 75) < 1e-2
    # On the visible pixels the projected depth matches the other view's exact depth.
    relative = np.abs(projected[mask] - sampled[mask]) / sampled[mask]
    assert np.median(relative) < 1e-3

    # The same warp with wrong poses is much worse: the test can tell.
    yaw = np.deg2rad(0.5)
    rotated = T_next_from_current.copy()
    rotated[:3, :3] = rotated[:3, :3] @ np.array(
        [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    )
    scaled = T_next_from_current.copy()
    scaled[:3, 3] *= 1.5
    for T_wrong in (rotated, scaled):
        wrong_image, wrong_valid, _, _ = _warp_next_into_current(pair, T_wrong)
        m = mask & wrong_valid
        wrong_error = np.abs(wrong_image - pair["reference"]).mean(-1)
        assert np.median(wrong_error[m]) > 4 * np.median(error[m])


def test_backprojected_points_lie_on_the_scene_surfaces(pair):
    """Independent float64 check of the depth: road pixels land on the road plane, every pixel
    inside the closed world."""
    scene = S.make_scene(0)
    T_ring_from_cam = scene.T_ring_from_world @ S.make_trajectory(6, 0)[5]
    depth = pair["reference_depth"].astype(np.float64)
    K_inv = np.linalg.inv(pair["K"])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ K_inv.T
    points = (rays * depth[..., None]) @ T_ring_from_cam[:3, :3].T + T_ring_from_cam[:3, 3]
    assert np.all(np.isfinite(depth)) and depth.min() > 0.5 and depth.max() < 200.0
    road = points[-8:, W // 3 : 2 * W // 3]  # ego lane right in front of the car: always free road
    np.testing.assert_allclose(road[..., 1], S.CAMERA_HEIGHT, atol=1e-4)
    radius = np.hypot(points[..., 0], points[..., 2])
    assert radius.max() <= S.RING_RADIUS + S.BACKDROP_OFFSET + 1e-3
    assert radius.min() >= S.RING_RADIUS - S.BACKDROP_OFFSET - 1e-3
    assert points[..., 1].max() <= S.CAMERA_HEIGHT + 1e-3
    assert points[..., 1].min() >= S.CAMERA_HEIGHT - S.CEILING_HEIGHT - 1e-3


def test_render_is_bit_identical_for_a_seed_and_differs_between_seeds():
    poses = S.make_trajectory(3, 7)
    K = S.kitti_like_intrinsics(48, 160)
    first = S.render(S.make_scene(7), poses[2], K, 48, 160)
    S.make_scene.cache_clear()
    second = S.render(S.make_scene(7), S.make_trajectory(3, 7)[2], K, 48, 160)
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    other = S.render(S.make_scene(8), S.make_trajectory(3, 8)[2], K, 48, 160)
    assert np.abs(other[0] - first[0]).mean() > 0.02


def test_images_have_texture_and_colour_and_do_not_alias(pair):
    image = pair["reference"]
    assert image.dtype == np.float32 and image.shape == (H, W, 3)
    assert image.min() >= 0.0 and image.max() <= 1.0
    gradient = np.abs(np.diff(image, axis=1)).max(-1)
    assert (gradient > 0.02).mean() > 0.08  # structure for the photometric loss
    chroma = image.max(-1) - image.min(-1)
    assert (chroma > 0.05).mean() > 0.2  # colours vary by surface
    # Band-limited textures: a point-sampled render is close to a 2x2 supersampled one.
    scene = S.make_scene(0)
    pose = S.make_trajectory(6, 0)[5]
    big, _ = S.render(scene, pose, S.kitti_like_intrinsics(2 * H, 2 * W), 2 * H, 2 * W)
    small = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    difference = np.abs(small - image).mean(-1)
    assert np.median(difference) < 0.01 and difference.mean() < 0.02


def test_trajectory_moves_about_a_metre_per_frame_with_gentle_turns():
    for seed in (0, 2):  # one counter-clockwise and one clockwise drive
        poses = S.make_trajectory(120, seed)
        np.testing.assert_array_equal(poses[0], np.eye(4))
        R = poses[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        relative = np.linalg.inv(poses[:-1]) @ poses[1:]
        step = np.linalg.norm(relative[:, :3, 3], axis=-1)
        assert 0.8 < step.min() and step.max() < 1.2 and abs(step.mean() - 1.0) < 0.1
        assert np.all(relative[:, 2, 3] > 0.8)  # forward along the camera's z
        angle = np.degrees(np.arccos(np.clip((np.trace(relative[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert 0.05 < angle.mean() < 1.5 and angle.max() < 2.0
        # Small pitch and roll: the camera's down axis stays near the world vertical.
        scene = S.make_scene(seed)
        down = (scene.T_ring_from_world[:3, :3] @ R)[:, :, 1]
        tilt = np.degrees(np.arccos(np.clip(down[:, 1], -1, 1)))
        assert tilt.max() < 2.0 and tilt.max() > 0.05
    assert S.trajectory_params(0).direction != S.trajectory_params(2).direction


def test_synthetic_pair_pose_maps_target_points_to_reference():
    p = S.synthetic_pair(32, 96, seed=3, frame=2)
    poses = S.make_trajectory(4, 3)
    np.testing.assert_allclose(p["T_ref_from_tgt"], np.linalg.inv(poses[2]) @ poses[3], atol=1e-12)
    assert p["target"].shape == (32, 96, 3) and p["target_depth"].shape == (32, 96)
    assert p["T_ref_from_tgt"][2, 3] > 0.8  # the target (t+1) is ahead of the reference


def test_write_dataset_layout_and_determinism(tmp_path):
    first = S.write_dataset(tmp_path / "a", 2, 3, 24, 80, seed=5, num_threads=2)
    second = S.write_dataset(tmp_path / "b", 2, 3, 24, 80, seed=5, num_threads=1)
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) == 2 * (3 + 3 + 2) + 2 + 1  # images, depths, calib, times; poses; json
    for name in files:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name

    for sequence in (0, 1):
        seq_seed = S.sequence_seed(5, sequence)
        poses = read_poses(first / "poses" / f"{sequence:02d}.txt")
        np.testing.assert_allclose(poses, S.make_trajectory(3, seq_seed), atol=1e-11)
        K = kitti_camera_matrix(first / "sequences" / f"{sequence:02d}" / "calib.txt", 2)
        np.testing.assert_allclose(K, S.kitti_like_intrinsics(24, 80), rtol=1e-12)
        image, depth = S.render(S.make_scene(seq_seed), poses[1], K, 24, 80)
        np.testing.assert_array_equal(read_depth(first, sequence, 1), depth)
        png = cv2.imread(str(first / "sequences" / f"{sequence:02d}" / "image_2" / "000001.png"))[..., ::-1]
        assert np.abs(png / 255.0 - image).max() <= 0.5 / 255 + 1e-6
    times = (first / "sequences" / "00" / "times.txt").read_text().split()
    np.testing.assert_allclose([float(t) for t in times], [0.0, 0.1, 0.2])
    assert S.sequence_seed(5, 0) != S.sequence_seed(5, 1)

    source = KittiOdometryPairs(first, None, 24, 80)
    assert len(source) == 2 * 2
    example = source.load(0)
    np.testing.assert_allclose(example["K"], S.kitti_like_intrinsics(24, 80), rtol=1e-6)


def test_write_dataset_rejects_bad_arguments(tmp_path):
    for args in ((0, 3, 8, 8), (1, 1, 8, 8), (1, 3, 0, 8), (1, 3, 8, -2)):
        with pytest.raises(HrjaxError, match="must be"):
            S.write_dataset(tmp_path / "x", *args)
    (tmp_path / "file").write_text("")
    with pytest.raises(HrjaxError, match="not a folder"):
        S.write_dataset(tmp_path / "file", 1, 2, 8, 8)


def test_make_synthetic_command(tmp_path, capsys):
    out = tmp_path / "syn"
    assert cli_main(["make-synthetic", "--out", str(out), "--sequences", "1", "--frames", "2",
                     "--height", "16", "--width", "48", "--seed", "1"]) == 0
    assert sorted(p.name for p in (out / "sequences" / "00" / "image_2").iterdir()) == ["000000.png", "000001.png"]
    assert "wrote 2 frames" in capsys.readouterr().out
    assert cli_main(["make-synthetic", "--out", str(out), "--frames", "1"]) == 2
    assert "at least 2" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["make-synthetic", "--out", str(out), "--height", "0"])
    assert exit_info.value.code == 2

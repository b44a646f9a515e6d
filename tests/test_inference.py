"""hrjax.inference: restore from a work directory, eval-mode depth and pose, chaining, short-drive metrics."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest
from conftest import TRAINED_RUN_STEPS, trained_run_config
from flax import nnx

from hrjax.errors import HrjaxError
from hrjax.eval.odometry import align_prediction, chain_relative_poses, identity_trajectory, trajectory_metrics
from hrjax.inference import (
    iterate_sequence,
    load_predictor,
    predict_sequence,
    read_run_config,
)
from hrjax.refinement import refine_poses
from hrjax.train.checkpoint import flatten_state, load_model, write_config
from hrjax.train.state import create_train_state


@pytest.fixture(scope="module")
def workdir(trained_run, synthetic_world):
    """The shared trained run (tests/conftest.py), the config it was trained with and its final
    parameters and BatchNorm statistics as training left them ({"params/...": array})."""
    with np.load(trained_run.parent / "final_state.npz") as saved:
        final_state = dict(saved)
    return trained_run, trained_run_config(f"data.root={synthetic_world}"), final_state


@pytest.fixture(scope="module")
def predictor(workdir):
    path, *_ = workdir
    return load_predictor(path, batch_size=4)


@pytest.fixture(scope="module")
def trained_model(workdir):
    """The trained HRModel in eval mode, restored by the checkpoint module (not by inference)."""
    model, _, _ = load_model(workdir[0])
    return model


@pytest.mark.integration
def test_restores_params_and_statistics_bit_identically(workdir, predictor):
    path, config, final_state = workdir
    assert predictor.step == TRAINED_RUN_STEPS and predictor.workdir == path.absolute()
    assert read_run_config(path) == config
    _, params, stats = nnx.split(predictor.model, nnx.Param, nnx.BatchStat)
    for prefix, restored in (("params/", params), ("batch_stats/", stats)):
        saved = {k[len(prefix):]: v for k, v in final_state.items() if k.startswith(prefix)}
        restored = flatten_state(restored)
        assert saved and saved.keys() == restored.keys()
        assert all(np.array_equal(saved[k], np.asarray(restored[k])) for k in saved)
    # training moved them: the restore is not of the initial state
    _, initial = create_train_state(config)
    initial = flatten_state(initial.params)
    assert any(not np.array_equal(np.asarray(initial[k]), final_state[f"params/{k}"]) for k in initial)


@pytest.mark.integration
def test_a_damaged_newest_checkpoint_falls_back_and_is_left_in_place(workdir, predictor, tmp_path, capsys):
    path, _, _ = workdir
    copy = tmp_path / "run"
    shutil.copytree(path, copy)
    newer = copy / "checkpoints" / str(TRAINED_RUN_STEPS + 1)
    shutil.copytree(copy / "checkpoints" / str(TRAINED_RUN_STEPS), newer)  # a newest one...
    (newer / "meta" / "metadata").write_bytes(b'{"step": ')  # ...whose metadata is cut short
    capsys.readouterr()
    fallback = load_predictor(copy, batch_size=4)
    err = capsys.readouterr().err
    assert fallback.step == TRAINED_RUN_STEPS
    assert f"checkpoint {TRAINED_RUN_STEPS + 1} does not restore" in err and "trying the next older one" in err
    assert (newer / "meta" / "metadata").is_file() and not (copy / "damaged_checkpoints").exists()  # a reader
    _, params, _ = nnx.split(fallback.model, nnx.Param, nnx.BatchStat)
    _, expected, _ = nnx.split(predictor.model, nnx.Param, nnx.BatchStat)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(expected)))
    with pytest.raises(HrjaxError):  # an explicit step has no fallback
        load_predictor(copy, step=TRAINED_RUN_STEPS + 1)


@pytest.mark.integration
def test_depth_is_the_finest_inverse_disparity_in_eval_mode(predictor, trained_model):
    images = np.random.default_rng(0).uniform(0, 1, (5, 32, 64, 3)).astype(np.float32)  # 5: a padded batch
    depth = predictor.predict_depth(images)
    expected = 1.0 / np.asarray(trained_model.depth_net(images)[0])
    assert depth.shape == (5, 32, 64)
    np.testing.assert_allclose(depth, expected, rtol=2e-5)
    # eval mode: one image's depth does not depend on the rest of its batch
    np.testing.assert_allclose(predictor.predict_depth(images[2:3])[0], depth[2], rtol=2e-5)
    assert np.all((depth >= 1 / 10.01 - 1e-6) & (depth <= 100.0 + 1e-3))


@pytest.mark.integration
def test_poses_are_the_whole_chain_with_the_target_depth(workdir, predictor, trained_model):
    _, config, _ = workdir
    rng = np.random.default_rng(1)
    target = rng.uniform(0, 1, (3, 32, 64, 3)).astype(np.float32)
    reference = rng.uniform(0, 1, (3, 32, 64, 3)).astype(np.float32)
    K = np.tile(np.array([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]], np.float32), (3, 1, 1))
    T = predictor.predict_poses(target, reference, K)
    depth = 1.0 / trained_model.depth_net(target)[0]
    chain = refine_poses(list(trained_model.pose_nets), target, reference, depth, K, order=config.loss.compose_order)
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T, np.asarray(chain[-1]), atol=1e-5)
    # the refined pose is not the coarse one (the second PoseNet contributes)
    assert np.abs(np.asarray(chain[0]) - np.asarray(chain[-1])).max() > 1e-7
    np.testing.assert_allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.tile(np.eye(3), (3, 1, 1)),
                               atol=1e-5)
    # Each level on request: level M is the default, level 1 the first PoseNet's pose.
    for level, expected in enumerate(chain, 1):
        np.testing.assert_allclose(predictor.predict_poses(target, reference, K, level=level),
                                   np.asarray(expected), atol=1e-5)
    with pytest.raises(HrjaxError, match="level 0 is not one of 1..2"):
        predictor.predict_poses(target, reference, K, level=0)


@pytest.mark.integration
def test_wrong_inputs_are_one_line_errors(workdir, predictor, tmp_path):
    path, config, *_ = workdir
    with pytest.raises(HrjaxError, match=r"expected \(B, 32, 64, 3\)"):
        predictor.predict_depth(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(HrjaxError, match="not found"):
        load_predictor(tmp_path / "missing")
    with pytest.raises(HrjaxError, match="no config.json"):
        load_predictor(tmp_path)
    # a checkpoint from another config: the saved arrays do not fit the model config.json names
    other = tmp_path / "other"
    shutil.copytree(path / "checkpoints", other / "checkpoints")
    wider = config.replace(model=dataclasses.replace(config.model, width=0.125))
    write_config(other, wider)
    with pytest.raises(HrjaxError, match=r"does not match the config \(model.width is 0.0625 in the checkpoint"):
        load_predictor(other)
    write_config(tmp_path / "empty", config)
    with pytest.raises(HrjaxError, match="no checkpoints/ folder"):
        load_predictor(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text(json.dumps({"model": {"depth": 3}}))
    with pytest.raises(HrjaxError, match="unknown keys in model: depth"):
        read_run_config(tmp_path / "bad")


class FrameIndexPredictor:
    """A stand-in predictor: frame i is the constant image i / 100, the 'motion' of a pair encodes
    which frames it saw, so the order of the pairs and the chaining can be checked exactly."""

    batch_size = 3

    def predict_depth(self, images):
        return images[..., 0] * 100.0 + 1.0

    def predict_poses(self, target, reference, K):
        T = np.tile(np.eye(4), (len(target), 1, 1))
        t_index, r_index = target[:, 0, 0, 0] * 100.0, reference[:, 0, 0, 0] * 100.0
        angle = 0.01 * r_index  # a rotation that differs per pair: chaining order matters
        T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = np.cos(angle), np.sin(angle), -np.sin(angle), np.cos(angle)
        T[:, 2, 3] = t_index - r_index  # 1 for a correct (t + 1, t) pair
        T[:, 0, 3] = r_index
        return T


class ListReader:
    def __init__(self, n):
        self.images = np.stack([np.full((2, 2, 3), i / 100.0, np.float32) for i in range(n)])
        self.K = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))

    def __len__(self):
        return len(self.images)

    def batches(self, batch_size):
        for start in range(0, len(self), batch_size):
            idx = np.arange(start, min(start + batch_size, len(self)))
            yield self.images[idx], self.K[idx], idx


@pytest.mark.parametrize("n, limit", [(8, None), (7, 5), (2, None)])
def test_sequence_pairs_cross_batches_and_chain_to_camera_to_world(n, limit):
    result = predict_sequence(FrameIndexPredictor(), ListReader(n), limit=limit)
    m = n if limit is None else limit
    assert result.depths.shape == (m, 2, 2)
    np.testing.assert_allclose(result.depths[:, 0, 0], np.arange(m) + 1.0, rtol=1e-6)
    assert result.T_ref_from_tgt.shape == (m - 1, 4, 4)
    # every motion saw (target t + 1, reference t), across batch boundaries
    np.testing.assert_allclose(result.T_ref_from_tgt[:, 2, 3], 1.0, atol=1e-5)
    np.testing.assert_allclose(result.T_ref_from_tgt[:, 0, 3], np.arange(m - 1), atol=1e-5)
    # pose[t + 1] = pose[t] @ T_{t <- t+1}, independent product in float64
    expected = [np.eye(4)]
    for T in result.T_ref_from_tgt:
        expected.append(expected[-1] @ T)
    np.testing.assert_allclose(result.poses, np.asarray(expected), atol=1e-9)
    assert len(list(iterate_sequence(FrameIndexPredictor(), ListReader(n), limit=limit))) == -(-m // 3)


def drive(num_frames, yaw_rate=0.02, step=1.0):
    poses = [np.eye(4)]
    c, s = np.cos(yaw_rate), np.sin(yaw_rate)
    motion = np.array([[c, 0, s, 0.1], [0, 1, 0, 0.02], [-s, 0, c, step], [0, 0, 0, 1.0]])
    for _ in range(num_frames - 1):
        poses.append(poses[-1] @ motion)
    return np.asarray(poses)


def test_trajectory_metrics_perfect_up_to_scale_and_the_zero_motion_limit():
    gt = drive(30)
    scaled = gt.copy()
    scaled[:, :3, 3] *= 0.2  # monocular: right shape, wrong scale
    for align in ("7dof", "scale"):
        m = trajectory_metrics(gt, scaled, align)
        assert m["ate"] < 1e-9 and m["rpe_trans"] < 1e-9 and m["rpe_rot"] < 1e-6
        assert m["snippet_ate"] < 1e-9 and "t_rel" not in m  # 29 m < 100 m
    zero = identity_trajectory(30)
    xyz = gt[:, :3, 3]
    m7 = trajectory_metrics(gt, zero, "7dof")
    assert m7["ate"] == pytest.approx(np.sqrt(np.mean(np.sum((xyz - xyz.mean(0)) ** 2, 1))), rel=1e-12)
    ms = trajectory_metrics(gt, zero, "scale")
    assert ms["ate"] == pytest.approx(np.sqrt(np.mean(np.sum(xyz**2, 1))), rel=1e-12)
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    assert m7["rpe_trans"] == pytest.approx(step.mean(), rel=1e-9)
    assert m7["rpe_rot"] == pytest.approx(np.degrees(0.02), rel=1e-6)
    # snippet ATE with scale 0: sqrt(sum of squared 5-frame positions) / 5, averaged
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    errors = []
    for i in range(29):
        current, pts = np.eye(4), [np.zeros(3)]
        for T in np.linalg.inv(np.linalg.inv(rel[i:i + 4])):
            current = current @ T
            pts.append(current[:3, 3])
        errors.append(np.sqrt(np.sum(np.asarray(pts) ** 2)) / len(pts))
    assert m7["snippet_ate"] == pytest.approx(np.mean(errors), rel=1e-9)
    # a noisy prediction is worse than a perfect one and better than standing still
    noisy_rel = rel.copy()
    noisy_rel[:, :3, 3] += np.random.default_rng(1).normal(0, 0.05, (29, 3))
    noisy = chain_relative_poses(noisy_rel)
    mn = trajectory_metrics(gt, noisy, "7dof")
    assert 1e-3 < mn["ate"] < m7["ate"]


def test_long_drives_get_kitti_segment_errors():
    gt = drive(130, yaw_rate=0.005)
    scaled = gt.copy()
    scaled[:, :3, 3] *= 3.0
    m = trajectory_metrics(gt, scaled, "7dof")
    assert m["path_length"] > 100 and m["t_rel"] < 1e-6 and m["r_rel"] < 1e-4
    aligned = align_prediction(gt, scaled, "7dof")
    np.testing.assert_allclose(aligned[:, :3, 3], gt[:, :3, 3], atol=1e-9)
    with pytest.raises(HrjaxError, match="unknown alignment"):
        trajectory_metrics(gt, scaled, "6dof")

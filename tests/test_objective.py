"""hrjax.objective: plumbing of both directions, levels and scales; oracle networks on the
synthetic world (evidence (2) of the model-and-training issue); total_loss with augmentation."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _stand_ins import StandInModel
from flax import nnx

from hrjax import losses, objective
from hrjax.config import AugmentConfig, Config, LossConfig
from hrjax.data.synthetic import synthetic_pair
from hrjax.geometry import invert, inverse_warp, mat_to_pose_vec, pose_vec_to_mat




def random_inputs(B=2, H=16, W=24, num_scales=4, num_levels=2, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.uniform(size=shape), jnp.float32)
    batch = {
        "target": f(B, H, W, 3),
        "reference": f(B, H, W, 3),
        "K": jnp.tile(jnp.array([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]]), (B, 1, 1)),
    }
    tgt_depths = [3.0 + 5.0 * f(B, H, W) for _ in range(num_scales)]
    ref_depths = [3.0 + 5.0 * f(B, H, W) for _ in range(num_scales)]
    vec = lambda: jnp.asarray(
        rng.normal(size=(B, 6)) * [0.02, 0.02, 0.02, 0.2, 0.1, 0.3], jnp.float32
    )
    poses_fwd = [pose_vec_to_mat(vec()) for _ in range(num_levels)]
    poses_bwd = [pose_vec_to_mat(vec()) for _ in range(num_levels)]
    return tgt_depths, ref_depths, poses_fwd, poses_bwd, batch


# ------------------------------------------------------------------------------------------
# Pieces


def np_upsample_align_corners_false(x: np.ndarray, H: int, W: int) -> np.ndarray:
    """torch.nn.functional.interpolate(mode='bilinear', align_corners=False) for (h, w) maps."""
    h, w = x.shape

    def taps(n_out, n_in):
        src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, src - i0

    r0, r1, fr = taps(H, h)
    c0, c1, fc = taps(W, w)
    top = x[r0][:, c0] * (1 - fc) + x[r0][:, c1] * fc
    bottom = x[r1][:, c0] * (1 - fc) + x[r1][:, c1] * fc
    return top * (1 - fr[:, None]) + bottom * fr[:, None]


@pytest.mark.parametrize("factor", [2, 8])
def test_upsample_matches_torch_bilinear(factor):
    x = np.random.default_rng(factor).uniform(size=(2, 3, 5))
    with jax.enable_x64(True):
        got = np.asarray(
            jax.jit(objective.upsample, static_argnums=(1, 2))(x, 3 * factor, 5 * factor)
        )
    for i in range(2):
        np.testing.assert_allclose(
            got[i], np_upsample_align_corners_false(x[i], 3 * factor, 5 * factor), atol=1e-12
        )
    same = x.astype(np.float32)
    np.testing.assert_array_equal(
        np.asarray(objective.upsample(same, 3, 5)), same
    )  # no-op at full size


def test_predict_depths_runs_one_concatenated_batch_and_inverts():
    B, H, W = 2, 16, 32
    target = jnp.full((B, H, W, 3), 0.2)
    reference = jnp.full((B, H, W, 3), 0.7)
    calls = []

    def depth_net(images):
        calls.append(images.shape)
        level = jnp.mean(images, axis=(1, 2, 3))[
            :, None, None
        ]  # 0.2 for targets, 0.7 for references
        return tuple(jnp.broadcast_to(level * (s + 1), (2 * B, H >> s, W >> s)) for s in range(4))

    tgt_depths, ref_depths = objective.predict_depths(depth_net, target, reference, num_scales=3)
    assert calls == [(2 * B, H, W, 3)]
    assert len(tgt_depths) == len(ref_depths) == 3
    for s in range(3):
        assert tgt_depths[s].shape == (B, H, W)
        np.testing.assert_allclose(np.asarray(tgt_depths[s]), 1.0 / (0.2 * (s + 1)), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(ref_depths[s]), 1.0 / (0.7 * (s + 1)), rtol=1e-6)


def test_nearest_depth_upsampling_inverts_first_and_repeats_pixels():
    """The official code's order: depth = 1 / disparity at the coarse scale, then each pixel
    repeated (torch's nearest: source floor(i * h / H)); bilinear disparity differs between pixels."""
    rng = np.random.default_rng(3)
    B, H, W = 2, 8, 16
    disps = [rng.uniform(0.1, 1.0, (2 * B, H >> s, W >> s)).astype(np.float32) for s in range(3)]
    images = jnp.zeros((B, H, W, 3))
    tgt, ref = objective.predict_depths(lambda x: tuple(map(jnp.asarray, disps)), images, images, 3,
                                        upsampling="nearest_depth")
    for s in range(3):
        expected = np.repeat(np.repeat(1.0 / disps[s], 1 << s, axis=1), 1 << s, axis=2)
        np.testing.assert_allclose(np.asarray(tgt[s]), expected[:B], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(ref[s]), expected[B:], rtol=1e-6)
    # a non-integer factor: torch's index rule
    up = np.asarray(objective.upsample_nearest(jnp.arange(3.0)[None, None, :] * jnp.ones((1, 2, 1)), 2, 7))
    np.testing.assert_array_equal(up[0, 0], [0, 0, 0, 1, 1, 2, 2])  # floor(i * 3 / 7)
    bilinear, _ = objective.predict_depths(lambda x: tuple(map(jnp.asarray, disps)), images, images, 3)
    assert not np.allclose(np.asarray(bilinear[1]), np.asarray(tgt[1]))


def test_predict_poses_runs_the_swapped_pair_with_its_own_depth():
    _, _, _, _, batch = random_inputs(seed=1)
    target, reference, K = batch["target"], batch["reference"], batch["K"]
    B = target.shape[0]
    tgt_depth = jnp.full(target.shape[:3], 4.0)
    ref_depth = jnp.full(target.shape[:3], 6.0)
    fwd = jnp.array([0.01, 0.02, 0.0, 0.1, 0.0, 0.2])
    bwd = jnp.array([-0.01, 0.0, 0.03, 0.0, -0.1, -0.2])
    seen = {}

    def coarse(t, r):  # tells the directions apart by content
        is_fwd = jnp.all(t == jnp.concatenate([target, target]), axis=(1, 2, 3))[:, None]
        seen["coarse"] = (t, r)
        return jnp.where(is_fwd, fwd, bwd)

    def residual(t, view):
        seen["view"] = view
        return jnp.zeros((t.shape[0], 6))

    @jax.jit
    def run(target, reference, tgt_depth, ref_depth, K):
        poses = objective.predict_poses(
            [coarse, residual], target, reference, tgt_depth, ref_depth, K
        )
        return poses, seen["coarse"], seen["view"]

    (poses_fwd, poses_bwd), (t, r), view = run(target, reference, tgt_depth, ref_depth, K)
    np.testing.assert_array_equal(np.asarray(t), np.concatenate([target, reference]))
    np.testing.assert_array_equal(np.asarray(r), np.concatenate([reference, target]))
    for T, vec in ((poses_fwd, fwd), (poses_bwd, bwd)):
        assert len(T) == 2 and T[0].shape == (B, 4, 4)
        np.testing.assert_allclose(
            np.asarray(T[1]),
            np.broadcast_to(np.asarray(pose_vec_to_mat(vec)), (B, 4, 4)),
            atol=1e-6,
        )
    warp = jax.vmap(lambda i, d, T, K: inverse_warp(i, d, T, K)[0])
    np.testing.assert_allclose(
        np.asarray(view[:B]), np.asarray(warp(reference, tgt_depth, poses_fwd[0], K)), atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(view[B:]), np.asarray(warp(target, ref_depth, poses_bwd[0], K)), atol=1e-6
    )


# ------------------------------------------------------------------------------------------
# losses_from_predictions


def expected_terms(tgt_depths, ref_depths, poses_fwd, poses_bwd, batch, cfg):
    """The terms computed one example, direction, level and scale at a time."""
    target, reference, K = batch["target"], batch["reference"], batch["K"]
    B = target.shape[0]
    pair = jax.jit(
        lambda *a: losses.pair_losses(
            *a, l1_weight=cfg.l1_weight, auto_mask=cfg.auto_mask, weight_mask=cfg.weight_mask
        )
    )
    terms = {}
    for m in range(len(poses_fwd)):
        for n in range(len(tgt_depths)):
            for direction, (tgt, ref, d_t, d_r, T) in {
                "fwd": (target, reference, tgt_depths[n], ref_depths[n], poses_fwd[m]),
                "bwd": (reference, target, ref_depths[n], tgt_depths[n], poses_bwd[m]),
            }.items():
                outs = [pair(tgt[b], ref[b], d_t[b], d_r[b], T[b], K[b]) for b in range(B)]
                terms[f"photo/{direction}/m{m + 1}/s{n}"] = np.mean(
                    [float(o.photometric) for o in outs]
                )
                terms[f"gc/{direction}/m{m + 1}/s{n}"] = np.mean([float(o.geometry) for o in outs])
    smooth = lambda d, x: np.mean(
        np.asarray(losses.smoothness_loss(d, x, cfg.smoothness_normalization))
    )
    terms["smooth/tgt"] = smooth(tgt_depths[0], target)
    terms["smooth/ref"] = smooth(ref_depths[0], reference)
    return terms


@pytest.mark.parametrize(
    "cfg",
    [
        LossConfig(),
        LossConfig(
            photometric_weight=2.0,
            geometry_weight=0.3,
            smoothness_weight=0.7,
            l1_weight=0.4,
            smoothness_normalization="min",
            auto_mask=False,
            weight_mask=False,
        ),
    ],
    ids=["default", "custom"],
)
def test_losses_from_predictions_terms_and_sums(cfg):
    chex.clear_trace_counter()
    inputs = random_inputs(seed=2)
    fn = jax.jit(chex.assert_max_traces(objective.losses_from_predictions, n=1), static_argnums=5)
    total, terms = fn(*inputs, cfg)
    expected = expected_terms(*inputs, cfg)
    per_level = [k for k in terms if k.startswith(("photo/", "gc/"))]
    assert len(per_level) == 2 * 2 * 2 * 4  # {photo, gc} x directions x levels x scales
    assert set(terms) == set(expected) | {"photometric", "geometry", "smooth", "total", "mask/auto_kept"}
    assert 0.0 <= float(terms["mask/auto_kept"]) <= 1.0
    for key, value in expected.items():
        np.testing.assert_allclose(float(terms[key]), value, rtol=2e-5, atol=1e-7, err_msg=key)
    photometric = sum(expected[k] for k in expected if k.startswith("photo/"))
    geometry = sum(expected[k] for k in expected if k.startswith("gc/"))
    smooth = expected["smooth/tgt"] + expected["smooth/ref"]
    np.testing.assert_allclose(float(terms["photometric"]), photometric, rtol=2e-5)
    np.testing.assert_allclose(float(terms["geometry"]), geometry, rtol=2e-5)
    np.testing.assert_allclose(float(terms["smooth"]), smooth, rtol=2e-5)
    want_total = (
        cfg.photometric_weight * photometric
        + cfg.geometry_weight * geometry
        + cfg.smoothness_weight * smooth
    )
    np.testing.assert_allclose(float(total), want_total, rtol=2e-5)
    assert float(terms["total"]) == float(total)
    # New values, same shapes: no retrace.
    fn(*random_inputs(seed=3), cfg)


def test_stop_depth_on_predictions():
    """Coarse-level terms give the depths exactly zero gradient under stop_D and a nonzero one
    without; the finest level's depth gradients and all pose gradients do not change."""
    tgt_depths, ref_depths, poses_fwd, poses_bwd, batch = random_inputs(seed=4)

    def grads(cfg):
        def split_loss(depths, poses):
            _, terms = objective.losses_from_predictions(
                depths[0], depths[1], poses[0], poses[1], batch, cfg
            )
            coarse = sum(v for k, v in terms.items() if "/m1/" in k)
            fine = sum(v for k, v in terms.items() if "/m2/" in k)
            return jnp.stack([coarse, fine, terms["total"]])

        return jax.jit(jax.jacrev(split_loss, argnums=(0, 1)))(
            (tgt_depths, ref_depths), (poses_fwd, poses_bwd)
        )

    stopped = grads(LossConfig(stop_depth_coarse=True))
    free = grads(LossConfig(stop_depth_coarse=False))
    depth_leaves = lambda g, row: [x[row] for x in jax.tree.leaves(g[0])]
    assert all(float(jnp.abs(x).max()) == 0.0 for x in depth_leaves(stopped, 0))
    assert all(float(jnp.abs(x).max()) > 0.0 for x in depth_leaves(free, 0))
    for a, b in zip(depth_leaves(stopped, 1), depth_leaves(free, 1)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-9)
    for row in range(3):
        for a, b in zip(jax.tree.leaves(stopped[1]), jax.tree.leaves(free[1])):
            np.testing.assert_allclose(np.asarray(a[row]), np.asarray(b[row]), rtol=1e-6, atol=1e-9)
        assert any(float(jnp.abs(a[row]).max()) > 0 for a in jax.tree.leaves(stopped[1]))


def test_losses_from_predictions_official_reductions_on_every_level_and_scale():
    """The official code's reductions (config official_code, with a threshold for 16 x 24
    images: 800 elements, more than a batch's L^GC mask can keep, fewer than its L^R mask keeps)
    on 2 levels x 4 scales: each term is the pooled sum of the per-example numerators over the
    pooled count, 0 where the batch's mask keeps too few elements; one trace."""
    import dataclasses

    from hrjax.config import load_config

    cfg = dataclasses.replace(load_config("official_code").loss, min_mask_elements=800)
    chex.clear_trace_counter()
    inputs = random_inputs(seed=6)
    fn = jax.jit(chex.assert_max_traces(objective.losses_from_predictions, n=1), static_argnums=5)
    total, terms = fn(*inputs, cfg)
    tgt_depths, ref_depths, poses_fwd, poses_bwd, batch = inputs
    target, reference = (losses.normalize_image(batch[k]) for k in ("target", "reference"))
    pair = jax.jit(jax.vmap(lambda *a: losses.pair_losses(
        *a, auto_mask_error="l1", mean_over="valid_and_auto_mask", clip_l1=True)))
    zeroed = kept = 0
    for m in range(2):
        for n in range(4):
            for direction, args in {
                "fwd": (target, reference, tgt_depths[n], ref_depths[n], poses_fwd[m]),
                "bwd": (reference, target, ref_depths[n], tgt_depths[n], poses_bwd[m]),
            }.items():
                out = pair(*args, batch["K"])
                count = float(jnp.sum(out.count))
                for name, total_sum, per_pixel in (("photo", out.photometric_sum, 3),
                                                   ("gc", out.geometry_sum, 1)):
                    want = float(jnp.sum(total_sum)) / count if count * per_pixel > 800 else 0.0
                    zeroed, kept = zeroed + (want == 0.0), kept + (want > 0.0)
                    np.testing.assert_allclose(float(terms[f"{name}/{direction}/m{m + 1}/s{n}"]),
                                               want, rtol=2e-5, atol=1e-7)
    assert zeroed > 0 and kept > 0  # the threshold bites on some terms only
    smooth = sum(float(jnp.mean(losses.smoothness_loss(d, x)))
                 for d, x in ((tgt_depths[0], target), (ref_depths[0], reference)))
    np.testing.assert_allclose(float(terms["smooth"]), smooth, rtol=2e-5)
    grads = jax.jit(jax.grad(lambda d: fn(d, *inputs[1:], cfg)[0]))(tgt_depths)
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)
    assert np.isfinite(float(total))


def test_losses_from_predictions_rejects_mismatched_inputs():
    tgt_depths, ref_depths, poses_fwd, poses_bwd, batch = random_inputs(seed=5)
    with pytest.raises(Exception, match="depth scales"):
        objective.losses_from_predictions(
            tgt_depths, ref_depths[:2], poses_fwd, poses_bwd, batch, LossConfig()
        )
    with pytest.raises(Exception, match="backward poses"):
        objective.losses_from_predictions(
            tgt_depths, ref_depths, poses_fwd, poses_bwd[:1], batch, LossConfig()
        )


# ------------------------------------------------------------------------------------------
# Evidence (2): oracle networks on the synthetic world

OH, OW = 128, 416


def content_match(images, reference_rows):
    """(2B,) True where a row of ``images`` is the matching row of ``reference_rows``."""
    return jnp.all(jnp.abs(images - reference_rows) < 1e-6, axis=(1, 2, 3))


class OracleModel:
    """Stands in for an HRModel: the DepthNet returns the exact disparity (at the 4 scales of
    the interface, resized down), PoseNet 1 the given pose of the direction it sees, PoseNet 2
    the identity residual. Both recognise their inputs by content, not by position."""

    def __init__(self, batch, tgt_depth, ref_depth, fwd_vec, bwd_vec):
        target = batch["target"]
        both = jnp.concatenate([target, target])

        def depth_net(images):
            is_target = content_match(images, both)[:, None, None]
            disp = jnp.where(
                is_target,
                1.0 / jnp.concatenate([tgt_depth] * 2),
                1.0 / jnp.concatenate([ref_depth] * 2),
            )
            n, H, W = disp.shape
            return tuple(jax.image.resize(disp, (n, H >> s, W >> s), "linear") for s in range(4))

        def coarse_pose(t, r):
            return jnp.where(
                content_match(t, both)[:, None],
                jnp.concatenate([fwd_vec] * 2),
                jnp.concatenate([bwd_vec] * 2),
            )

        self.depth_net = depth_net
        self.pose_nets = [coarse_pose, lambda t, view: jnp.zeros((t.shape[0], 6), t.dtype)]


@pytest.fixture(scope="module")
def oracle_world():
    pair = synthetic_pair(OH, OW, seed=0, frame=0)
    f32 = lambda k: jnp.asarray(pair[k][None], jnp.float32)
    batch = {"target": f32("target"), "reference": f32("reference"), "K": f32("K")}
    return batch, f32("target_depth"), f32("reference_depth"), f32("T_ref_from_tgt")


@pytest.mark.integration
def test_oracle_networks_make_the_photometric_term_near_zero(oracle_world):
    batch, tgt_depth, ref_depth, T_true = oracle_world

    wrong = T_true @ pose_vec_to_mat(jnp.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0]))  # 1.15 deg of yaw
    no_motion = jnp.eye(4)[None]
    results = {}
    for cfg in (LossConfig(auto_mask=False), LossConfig()):
        score_cfg = jax.jit(
            lambda b, dt, dr, T, cfg=cfg: objective.unsupervised_loss(
                OracleModel(b, dt, dr, mat_to_pose_vec(T), mat_to_pose_vec(invert(T))), b, cfg
            )[1]
        )
        for name, T in (("oracle", T_true), ("wrong", wrong), ("no_motion", no_motion)):
            if cfg.auto_mask and name == "no_motion":
                continue  # the auto-mask is built to hide a static camera: nothing to compare
            results[cfg.auto_mask, name] = jax.tree.map(
                float, score_cfg(batch, tgt_depth, ref_depth, T)
            )

    # Without the auto-mask L^R is the plain reprojection error: near zero for the oracle.
    plain = {name: results[False, name] for name in ("oracle", "wrong", "no_motion")}
    assert plain["oracle"]["photometric"] < plain["wrong"]["photometric"] / 3, plain
    assert plain["oracle"]["photometric"] < plain["no_motion"]["photometric"] / 3, plain
    assert plain["oracle"]["geometry"] < plain["wrong"]["geometry"] / 2, plain
    # Per level and scale: every oracle term is small in absolute terms too (mean sigma).
    assert max(v for k, v in plain["oracle"].items() if k.startswith("photo/")) < 0.06
    # With the default masks the oracle still wins against the wrong pose.
    assert results[True, "oracle"]["photometric"] < 0.7 * results[True, "wrong"]["photometric"]


# ------------------------------------------------------------------------------------------
# total_loss with a small NNX stand-in for the HRModel (BatchNorm, nnx.List, w_t / w_q Params)

B, H, W = 2, 32, 64
# The augmentation's plumbing does not depend on the photometric terms' scales: one compiles
# in a fraction of the time of four.
ONE_SCALE = LossConfig(num_scales=1)


@pytest.fixture(scope="module")
def small_batch():
    pairs = [synthetic_pair(H, W, seed=1, frame=f) for f in (0, 4)]
    return {
        k: jnp.asarray(np.stack([p[k] for p in pairs]), jnp.float32)
        for k in ("target", "reference", "K")
    }


def run_total_loss(graphdef, state, batch, config, key, step):
    model = nnx.merge(graphdef, state, copy=True)
    loss, terms = objective.total_loss(model, batch, config, key, step)
    unsupervised, _ = objective.unsupervised_loss(
        nnx.merge(graphdef, state, copy=True), batch, config.loss
    )
    return loss, terms, unsupervised, nnx.state(model, nnx.BatchStat)


def test_total_loss_without_augmentation_is_the_unsupervised_loss(small_batch):
    model = StandInModel(nnx.Rngs(0))
    model.train()
    graphdef, state = nnx.split(model)
    config = Config(augment=AugmentConfig(enabled=False))
    loss, terms, unsupervised, _ = jax.jit(run_total_loss, static_argnums=(0, 3))(
        graphdef, state, small_batch, config, jax.random.key(0), 0
    )
    assert np.isfinite(float(loss))
    assert float(loss) == pytest.approx(float(unsupervised), rel=1e-6)
    assert float(terms["total"]) == float(loss) == float(terms["unsupervised"])
    assert not any(k.startswith("aug") for k in terms)
    assert len([k for k in terms if k.startswith("photo/")]) == 2 * 2 * 4


def test_total_loss_gates_the_augmentation_by_step(small_batch):
    """start_step = 5 with a traced step: skipped (lax.cond) at 4, added at 5 with alpha_4; only
    the active branch moves the PoseNets' BatchNorm statistics. (Telea runs on the host.)"""
    chex.clear_trace_counter()
    model = StandInModel(nnx.Rngs(1))
    model.train()
    graphdef, state = nnx.split(model)
    config = Config(augment=AugmentConfig(start_step=5, probability=1.0, filler="telea"), loss=ONE_SCALE)
    fn = jax.jit(chex.assert_max_traces(run_total_loss, n=1), static_argnums=(0, 3))
    key = jax.random.key(3)
    off = fn(graphdef, state, small_batch, config, key, jnp.asarray(4))
    on = fn(graphdef, state, small_batch, config, key, jnp.asarray(5))
    for loss, terms, unsupervised, _ in (off, on):
        assert float(terms["unsupervised"]) == pytest.approx(float(unsupervised), rel=1e-6)
        want = float(unsupervised) + config.loss.augment_weight * float(terms["augment"])
        np.testing.assert_allclose(float(loss), want, rtol=1e-6)
    assert float(off[1]["augment/active"]) == 0.0 and float(off[1]["augment"]) == 0.0
    assert (
        float(on[1]["augment/active"]) == 1.0 and float(on[1]["augment"]) != 0.0
    )  # w < 0: any sign
    assert float(on[1]["augment"]) == pytest.approx(float(on[1]["aug/total"]))
    assert set(on[1]) == set(off[1])
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), off[3], on[3])
    assert any(jax.tree.leaves(changed["pose_nets"]))


@pytest.mark.integration
def test_total_loss_gradients_reach_the_pose_nets_through_the_gate(small_batch):
    model = StandInModel(nnx.Rngs(2))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    config = Config(augment=AugmentConfig(start_step=5, probability=1.0, filler="diffuse"))

    @jax.jit
    def grads(params, rest, batch, key, step):
        def loss(params):
            return objective.total_loss(
                nnx.merge(graphdef, params, rest, copy=True), batch, config, key, step
            )[0]

        return jax.grad(loss)(params)

    key = jax.random.key(4)
    g_off = grads(params, rest, small_batch, key, jnp.asarray(0))
    g_on = grads(params, rest, small_batch, key, jnp.asarray(9))
    # w_t and w_q only enter L_aug: zero gradient when skipped, nonzero when on.
    assert float(g_off["w_t"][...]) == 0.0 and float(g_off["w_q"][...]) == 0.0
    assert float(g_on["w_t"][...]) != 0.0 and float(g_on["w_q"][...]) != 0.0
    # ... and L_aug adds its own gradient to the PoseNets.
    pose_off, pose_on = jax.tree.leaves(g_off["pose_nets"]), jax.tree.leaves(g_on["pose_nets"])
    assert any(bool(jnp.any(a != b)) for a, b in zip(pose_off, pose_on))
    for leaf in jax.tree.leaves(g_on):
        assert np.isfinite(np.asarray(leaf)).all()


def test_diagnostics_show_a_flat_depth_and_the_relative_motion():
    """depth/spread is std / mean of each depth map (0 for a constant map); pose/translation is
    |t| over the median depth, averaged over the batch; neither carries a gradient."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (2, 6, 8)).astype(np.float32)
    depth[1] = 2.0  # the second map is flat
    T = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    T[:, :3, 3] = [[0.3, 0.0, 0.4], [0.0, 0.0, 1.0]]
    out = jax.jit(objective.diagnostics)(depth, T)
    spread_0 = depth[0].std() / depth[0].mean()
    np.testing.assert_allclose(float(out["depth/spread"]), spread_0 / 2, rtol=1e-5)
    np.testing.assert_allclose(float(out["pose/translation"]),
                               (0.5 / np.median(depth[0]) + 1.0 / 2.0) / 2, rtol=1e-5)
    grads = jax.grad(lambda d, T: sum(objective.diagnostics(d, T).values()), argnums=(0, 1))(depth, T)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in grads)


def test_augmented_pairs_can_leave_the_posenet_statistics_alone(small_batch):
    """augment.posenet_batchnorm="running": the augmented chain normalises with the running
    statistics and leaves them as the real pairs left them; "batch" updates them once more;
    "batch_no_update" normalises with the batch's statistics (another loss than "running") and
    leaves the running ones alone."""
    model = StandInModel(nnx.Rngs(5))
    model.train()
    graphdef, state = nnx.split(model)
    fn = jax.jit(run_total_loss, static_argnums=(0, 3))
    key = jax.random.key(6)
    stats, terms = {}, {}
    for name, augment in (("off", AugmentConfig(enabled=False)),
                          ("running", AugmentConfig(filler="diffuse", posenet_batchnorm="running")),
                          ("batch", AugmentConfig(filler="diffuse", posenet_batchnorm="batch")),
                          ("no_update", AugmentConfig(filler="diffuse", posenet_batchnorm="batch_no_update"))):
        _, terms[name], _, stats[name] = fn(graphdef, state, small_batch, Config(augment=augment, loss=ONE_SCALE),
                                            key, 0)
    for name in ("running", "no_update"):
        same = jax.tree.map(lambda a, b: bool(jnp.all(a == b)), stats["off"]["pose_nets"], stats[name]["pose_nets"])
        assert all(jax.tree.leaves(same)), name
    assert float(terms["no_update"]["aug/total"]) == float(terms["batch"]["aug/total"])
    assert float(terms["no_update"]["aug/total"]) != float(terms["running"]["aug/total"])
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), stats["off"]["pose_nets"], stats["batch"]["pose_nets"])
    assert any(jax.tree.leaves(moved))


def test_fixed_augmentation_weights_get_no_gradient(small_batch):
    model = StandInModel(nnx.Rngs(7))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def grads(config):
        def loss(params):
            model = nnx.merge(graphdef, params, rest, copy=True)
            return objective.total_loss(model, small_batch, config, jax.random.key(8), 0)[0]

        return jax.jit(jax.grad(loss))(params)

    augment = AugmentConfig(filler="diffuse")
    learnt = grads(Config(augment=augment, loss=ONE_SCALE))
    fixed = grads(Config(augment=augment, loss=dataclasses.replace(ONE_SCALE, learn_augment_weights=False)))
    assert float(learnt["w_t"][...]) != 0.0 and float(learnt["w_q"][...]) != 0.0
    assert float(fixed["w_t"][...]) == 0.0 and float(fixed["w_q"][...]) == 0.0
    # The PoseNets still learn from L_aug, with the weights at their initial values.
    for a, b in zip(jax.tree.leaves(learnt["pose_nets"]), jax.tree.leaves(fixed["pose_nets"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)

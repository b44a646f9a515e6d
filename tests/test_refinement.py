"""The PoseNet chain (design.md 2.1): composition, virtual views, gradients, and which order is right.

The last tests are the evidence for the order design.md 2.1 states: on the synthetic world, with a known
T_true and a perturbed coarse pose T_1, which composition order reconstructs the target better.
The residual is estimated from the images alone by a Gauss-Newton photometric search on
(target, X^w_1), the input a perfect PoseNet would see; then both orders compose it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hrjax import losses
from hrjax.data.synthetic import synthetic_pair
from hrjax.errors import HrjaxError
from hrjax.geometry import (
    backproject,
    bilinear_sample,
    invert,
    inverse_warp,
    mat_to_pose_vec,
    pose_vec_to_mat,
    project,
    scale_intrinsics,
    transform_points,
)
from hrjax.refinement import compose_residual, refine_poses




_warp = jax.vmap(lambda image, depth, T, K: inverse_warp(image, depth, T, K)[0])


def constant_net(vec):
    """A 'PoseNet' that returns the same (B, 6) vector whatever it sees."""
    return lambda target, reference: jnp.broadcast_to(jnp.asarray(vec), (target.shape[0], 6))


def small_pair(B=2, H=6, W=8, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    target = rng.uniform(size=(B, H, W, 3)).astype(dtype)
    reference = rng.uniform(size=(B, H, W, 3)).astype(dtype)
    depth = rng.uniform(3.0, 8.0, size=(B, H, W)).astype(dtype)
    K = np.tile(np.array([[6.0, 0, W / 2], [0, 6.0, H / 2], [0, 0, 1]], dtype), (B, 1, 1))
    return target, reference, depth, K


# ------------------------------------------------------------------------------------------
# Algebra and plumbing


def test_compose_residual_orders():
    rng = np.random.default_rng(1)
    T_m = np.asarray(pose_vec_to_mat(rng.normal(size=6) * 0.3))
    T_r = np.asarray(pose_vec_to_mat(rng.normal(size=6) * 0.3))
    np.testing.assert_allclose(np.asarray(compose_residual(T_m, T_r)), T_m @ T_r, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(compose_residual(T_m, T_r, "paper")), T_r @ T_m, atol=1e-6
    )
    assert np.abs(T_m @ T_r - T_r @ T_m).max() > 1e-2  # the two orders really differ here
    with pytest.raises(HrjaxError, match="compose_order"):
        compose_residual(T_m, T_r, "left")


def test_refine_poses_chain_matches_manual_composition():
    target, reference, depth, K = small_pair()
    vecs = [
        np.array([0.01, -0.02, 0.015, 0.1, -0.05, 0.3]),
        np.array([0.03, 0.01, -0.02, -0.1, 0.02, 0.05]),
        np.array([-0.02, 0.02, 0.01, 0.05, 0.05, -0.1]),
    ]
    nets = [constant_net(v.astype(np.float32)) for v in vecs]
    T1, R1, R2 = (np.asarray(pose_vec_to_mat(v)) for v in vecs)
    for order, expected in (
        ("consistent", [T1, T1 @ R1, T1 @ R1 @ R2]),
        ("paper", [T1, R1 @ T1, R2 @ R1 @ T1]),
    ):
        poses = jax.jit(lambda *a: refine_poses(nets, *a, order=order))(target, reference, depth, K)
        assert len(poses) == 3
        for got, want in zip(poses, expected):
            assert got.shape == (2, 4, 4)
            np.testing.assert_allclose(np.asarray(got), np.broadcast_to(want, (2, 4, 4)), atol=1e-5)
    single = refine_poses(nets[:1], target, reference, depth, K)
    assert len(single) == 1
    with pytest.raises(HrjaxError, match="compose_order"):
        refine_poses(nets, target, reference, depth, K, order="reverse")
    with pytest.raises(HrjaxError, match="at least one"):
        refine_poses([], target, reference, depth, K)


def test_refine_poses_feeds_the_virtual_view_to_the_next_net():
    target, reference, depth, K = small_pair(seed=2)
    v1 = np.array([0.02, -0.01, 0.01, 0.2, 0.1, 0.3], np.float32)
    seen = {}

    def recording_net(tgt, view):
        seen["target"], seen["view"] = tgt, view
        return jnp.zeros((tgt.shape[0], 6), tgt.dtype)

    refine_poses([constant_net(v1), recording_net], target, reference, depth, K)
    T1 = pose_vec_to_mat(jnp.broadcast_to(v1, (2, 6)))
    np.testing.assert_array_equal(np.asarray(seen["target"]), target)
    np.testing.assert_allclose(
        np.asarray(seen["view"]), np.asarray(_warp(reference, depth, T1, K)), atol=1e-6
    )


def test_gradients_flow_through_the_chain_but_not_into_the_depth():
    """d T_2 / d theta_1 includes the path through X^w_1 (checked against finite differences);
    d T_2 / d depth is exactly zero although the depth changes X^w_1 (stop_gradient)."""
    with jax.enable_x64(True):
        target, reference, depth, K = map(jnp.asarray, small_pair(seed=3, dtype=np.float64))
        direction1 = jnp.array([0.01, 0.02, -0.01, 0.3, -0.2, 0.4])
        direction2 = jnp.array([0.2, -0.1, 0.3, 1.0, 0.5, -0.7])

        @jax.jit
        def chain(theta1, depth, target=target, reference=reference, K=K):
            nets = [
                lambda t, r: jnp.broadcast_to(theta1 * direction1, (t.shape[0], 6)),
                # depends on its input image, so T_2 depends on T_1 through the virtual view
                lambda t, v: jnp.mean(v, axis=(1, 2, 3))[:, None] * direction2,
            ]
            return refine_poses(nets, target, reference, depth, K)[-1]

        @jax.jit
        def compose_only(theta1, R):
            return pose_vec_to_mat(jnp.broadcast_to(theta1 * direction1, (2, 6))) @ R

        theta1 = jnp.asarray(0.9)
        check_grads(lambda th: chain(th, depth), (theta1,), order=1, modes=["rev"], eps=1e-6)
        # Dropping the view path would change the gradient: compare with the compose-only path.
        frozen_view = _warp(
            reference, depth, pose_vec_to_mat(jnp.broadcast_to(theta1 * direction1, (2, 6))), K
        )
        R = pose_vec_to_mat(jnp.mean(frozen_view, axis=(1, 2, 3))[:, None] * direction2)
        full, depth_grad = jax.jit(jax.jacrev(chain, argnums=(0, 1)))(theta1, depth)
        assert float(jnp.abs(full - jax.jacrev(compose_only)(theta1, R)).max()) > 1e-4

        assert float(jnp.abs(depth_grad).max()) == 0.0
        moved = chain(theta1, depth * 1.3)  # yet the depth does change T_2's value
        assert float(jnp.abs(moved - chain(theta1, depth)).max()) > 1e-4


# ------------------------------------------------------------------------------------------
# Evidence for the composition order (design.md 2.1) on the synthetic world

H, W = 64, 192


@pytest.fixture(scope="module")
def world():
    pair = synthetic_pair(H, W, seed=0, frame=0)
    return {k: np.asarray(v, np.float64) for k, v in pair.items()}


def perturbations():
    """Residuals E of the coarse pose, T_1 = T_true inv(E): rotation errors of 5-8 degrees with
    small translation errors. The two orders differ by conjugation, E T_true inv(E) vs T_true,
    i.e. by about (R_E - I) t_true: rotation errors are what tell them apart (a translation-only
    error commutes with T_true up to its small rotation)."""
    deg = np.pi / 180
    return np.array(
        [
            [1.5 * deg, 5.0 * deg, 1.0 * deg, 0.03, 0.02, 0.05],
            [-2.0 * deg, -6.0 * deg, 0.5 * deg, -0.03, 0.02, -0.04],
            [0.0, 8.0 * deg, 0.0, 0.0, 0.0, 0.0],
            [5.0 * deg, 0.0, 0.0, 0.0, 0.0, 0.0],
            [3.0 * deg, -4.0 * deg, 2.0 * deg, 0.0, 0.05, 0.0],
        ]
    )


def image_gradients(x):
    """Central differences (H, W, C) -> (d/du, d/dv), zero on the border."""
    gx = jnp.zeros_like(x).at[:, 1:-1].set(0.5 * (x[:, 2:] - x[:, :-2]))
    gy = jnp.zeros_like(x).at[1:-1].set(0.5 * (x[2:] - x[:-2]))
    return gx, gy


def photometric_residual_search(target, view, depth, K, factors=(4, 2, 1), iterations=15):
    """The pose T_view_from_target that best explains ``view`` from ``target`` (one example).

    Gauss-Newton on sum |view(pi(T X_tgt)) - target|^2 over the 6-vector of T, coarse to fine
    on resized images: what a perfect PoseNet, reading (target, view) and knowing the target's
    depth, would output. Black (empty) pixels of ``view`` are ignored.
    """
    h0, w0 = target.shape[:2]
    xi = jnp.zeros(6, target.dtype)
    filled = (jnp.sum(view, -1, keepdims=True) > 0).astype(view.dtype)
    for f in factors:
        h, w = h0 // f, w0 // f
        tgt = jax.image.resize(target, (h, w, 3), "linear")
        vw = jax.image.resize(jnp.concatenate([view, filled], -1), (h, w, 4), "linear")
        stack = jnp.concatenate([vw, *image_gradients(vw[..., :3])], -1)
        Kf = scale_intrinsics(K, w / w0, h / h0)
        points = backproject(jax.image.resize(depth, (h, w), "linear"), Kf)

        def coords(xi):
            return project(transform_points(pose_vec_to_mat(xi), points), Kf)

        def step(_, xi):
            c, z = coords(xi)
            dc = jax.jacfwd(lambda x: coords(x)[0])(xi)  # (h, w, 2, 6)
            s = bilinear_sample(stack, c)
            inside = (
                (c[..., 0] >= 0) & (c[..., 0] <= w - 1) & (c[..., 1] >= 0) & (c[..., 1] <= h - 1)
            )
            weight = (inside & (z > 0) & (s[..., 3] > 0.999)).astype(xi.dtype)[..., None]
            r = (weight * (s[..., :3] - tgt)).reshape(-1)
            J = weight[..., None] * (
                s[..., 4:7, None] * dc[..., None, 0, :] + s[..., 7:10, None] * dc[..., None, 1, :]
            )
            J = J.reshape(-1, 6)
            A = J.T @ J
            return xi - jnp.linalg.solve(A + 1e-4 * jnp.diag(jnp.diag(A)), J.T @ r)

        xi = jax.lax.fori_loop(0, iterations, step, xi)
    return xi


def reconstruction_error(reference, target, depth, T, K, valid):
    warped = _warp(reference, depth, T, K)
    return losses.masked_mean(losses.photometric_error(warped, target), valid)


def pose_error(T, T_true):
    """(translation error, rotation error in rad) of T against T_true, per example."""
    delta = invert(T_true) @ T
    vec = mat_to_pose_vec(delta)
    return jnp.linalg.norm(vec[..., 3:], axis=-1), jnp.linalg.norm(vec[..., :3], axis=-1)


def batch_of(world, E):
    B = E.shape[0]
    tile = lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + x.shape)
    T_true = tile(world["T_ref_from_tgt"])
    T_1 = T_true @ invert(pose_vec_to_mat(jnp.asarray(E)))
    return (
        tile(world["target"]),
        tile(world["reference"]),
        tile(world["target_depth"]),
        tile(world["K"]),
        T_true,
        T_1,
    )


def common_valid(depth, Ts, K):
    valid = 1.0
    for T in Ts:
        valid = valid * jax.vmap(lambda d, T, K: inverse_warp(d[..., None], d, T, K)[1])(
            depth, T, K
        )
    return valid


def test_exact_residual_consistent_order_recovers_the_truth(world):
    """Algebra: with the residual a perfect estimator sees, inv(T_1) T_true, the consistent
    order gives T_true exactly and reconstructs the target as well as T_true; the paper's
    order gives inv(T_1) T_true T_1 != T_true and reconstructs it worse."""
    with jax.enable_x64(True):
        target, reference, depth, K, T_true, T_1 = batch_of(world, perturbations())
        residual = mat_to_pose_vec(invert(T_1) @ T_true)

        @jax.jit
        def chains(target, reference, depth, K, T_1, residual):
            nets = [lambda t, r: mat_to_pose_vec(T_1), lambda t, v: residual]
            return {
                order: refine_poses(nets, target, reference, depth, K, order=order)[-1]
                for order in ("consistent", "paper")
            }

        T2 = chains(target, reference, depth, K, T_1, residual)
        np.testing.assert_allclose(np.asarray(T2["consistent"]), np.asarray(T_true), atol=1e-12)
        assert float(jnp.abs(T2["paper"] - T_true).max()) > 0.03
        valid = common_valid(depth, (T_true, T2["paper"]), K)
        err_true = reconstruction_error(reference, target, depth, T_true, K, valid)
        err_cons = reconstruction_error(reference, target, depth, T2["consistent"], K, valid)
        err_paper = reconstruction_error(reference, target, depth, T2["paper"], K, valid)
        np.testing.assert_allclose(np.asarray(err_cons), np.asarray(err_true), rtol=1e-9)
        assert bool(jnp.all(err_paper > 1.2 * err_cons)), (err_paper, err_cons)


@pytest.mark.integration
def test_residual_estimated_from_images_favours_the_consistent_order(world):
    """From the images alone: a photometric search on (target, X^w_1) finds a residual close to
    inv(T_1) T_true (consistent reading), far from T_true inv(T_1) (the residual the paper's
    order would need); composed with the consistent order it lands nearer T_true and
    reconstructs the target better than the paper's order, for every perturbation."""
    with jax.enable_x64(True):
        target, reference, depth, K, T_true, T_1 = batch_of(world, perturbations())
        search = jax.vmap(photometric_residual_search)

        @jax.jit
        def chains(target, reference, depth, K, T_1):
            seen = {}

            def estimator(t, view):
                seen["residual"] = search(t, view, depth, K)
                return seen["residual"]

            nets = [lambda t, r: mat_to_pose_vec(T_1), estimator]
            out = {
                order: refine_poses(nets, target, reference, depth, K, order=order)[-1]
                for order in ("consistent", "paper")
            }
            return out, seen["residual"]

        T2, residual = chains(target, reference, depth, K, T_1)
        R_est = pose_vec_to_mat(residual)
        R_consistent = invert(T_1) @ T_true
        R_paper = T_true @ invert(T_1)
        # The two readings share their rotation and nearly their forward translation; they differ
        # by ~ (R_E - I) t_true, perpendicular to the forward motion: compare x and y there.
        gap_consistent = mat_to_pose_vec(invert(R_consistent) @ R_est)
        gap_paper = mat_to_pose_vec(invert(R_paper) @ R_est)
        lateral_consistent = jnp.linalg.norm(gap_consistent[:, 3:5], axis=-1)
        lateral_paper = jnp.linalg.norm(gap_paper[:, 3:5], axis=-1)
        assert bool(jnp.all(lateral_consistent < 0.75 * lateral_paper)), (
            lateral_consistent,
            lateral_paper,
        )
        assert float(jnp.linalg.norm(gap_consistent[:, :3], axis=-1).max()) < 0.01  # rad

        t_cons, r_cons = pose_error(T2["consistent"], T_true)
        t_paper, _ = pose_error(T2["paper"], T_true)
        t_coarse, r_coarse = pose_error(T_1, T_true)
        assert bool(jnp.all(t_cons < t_paper)), (t_cons, t_paper)
        assert bool(jnp.all(r_cons < 0.2 * r_coarse)), (r_cons, r_coarse)  # the search works

        valid = common_valid(depth, (T_true, T2["consistent"], T2["paper"]), K)
        err_true = reconstruction_error(reference, target, depth, T_true, K, valid)
        err_cons = reconstruction_error(reference, target, depth, T2["consistent"], K, valid)
        err_paper = reconstruction_error(reference, target, depth, T2["paper"], K, valid)
        err_coarse = reconstruction_error(reference, target, depth, T_1, K, valid)
        assert bool(jnp.all(err_cons < err_paper)), (err_cons, err_paper)
        assert bool(jnp.all(err_cons < err_coarse)), (err_cons, err_coarse)
        # The consistent order closes most of the gap between T_1 and the truth.
        assert bool(jnp.all(err_cons - err_true < 0.5 * (err_paper - err_true))), (
            err_true,
            err_cons,
            err_paper,
        )

"""SE(3) kernels against float64 NumPy references, closed forms and group properties."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from hrjax.geometry import (
    axis_angle_to_matrix,
    compose,
    invert,
    make_transform,
    mat_to_pose_vec,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    pose_vec_to_mat,
    quaternion_to_matrix,
    skew,
)


# ----------------------------------------------------------------------------- references


def np_expm_so3(w: np.ndarray) -> np.ndarray:
    """Matrix exponential of skew(w) by its power series (float64): independent of Rodrigues."""
    x, y, z = w
    W = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], np.float64)
    R = np.eye(3)
    term = np.eye(3)
    for k in range(1, 40):
        term = term @ W / k
        R = R + term
    return R


def np_quaternion(w: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of the rotation by angle |w| about w / |w| (closed form, w component >= 0)."""
    theta = np.linalg.norm(w)
    if theta == 0:
        return np.array([1.0, 0, 0, 0])
    q = np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * w / theta])
    return q if q[0] >= 0 else -q


def random_rotvecs(rng, n, max_angle=3.0):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0, max_angle, size=(n, 1))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# ----------------------------------------------------------------------------- variants


class SE3VariantsTest(chex.TestCase):
    """Every SE(3) kernel with and without jit."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_axis_angle_matches_series_exponential(self):
        rng = np.random.default_rng(1)
        w = random_rotvecs(rng, 16).astype(np.float32)
        R = self.variant(axis_angle_to_matrix)(w)
        expected = np.stack([np_expm_so3(x.astype(np.float64)) for x in w])
        chex.assert_shape(R, (16, 3, 3))
        np.testing.assert_allclose(R, expected, atol=2e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_pose_vec_layout(self):
        vec = np.array([0.1, -0.2, 0.3, 1.0, 2.0, -3.0], np.float32)
        T = self.variant(pose_vec_to_mat)(vec)
        np.testing.assert_allclose(T[:3, :3], np_expm_so3(vec[:3].astype(np.float64)), atol=2e-6)
        np.testing.assert_allclose(T[:3, 3], vec[3:])
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        # X' = R X + t
        X = np.array([0.5, -1.0, 4.0], np.float32)
        np.testing.assert_allclose(T[:3, :3] @ X + T[:3, 3], (T @ np.append(X, 1.0))[:3], atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_quaternion_closed_form_and_sign(self):
        rng = np.random.default_rng(2)
        w = random_rotvecs(rng, 32, max_angle=3.1)
        q = self.variant(matrix_to_quaternion)(axis_angle_to_matrix(w.astype(np.float32)))
        expected = np.stack([np_quaternion(x) for x in w])
        np.testing.assert_allclose(q, expected, atol=2e-6)
        assert np.all(np.asarray(q[:, 0]) >= 0)
        np.testing.assert_allclose(jnp.linalg.norm(q, axis=-1), 1.0, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_quaternion_to_matrix_normalises(self):
        rng = np.random.default_rng(3)
        w = random_rotvecs(rng, 8)
        q = np.stack([np_quaternion(x) for x in w])
        R = self.variant(quaternion_to_matrix)((3.0 * q).astype(np.float32))
        np.testing.assert_allclose(R, np.stack([np_expm_so3(x) for x in w]), atol=2e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_compose_and_invert(self):
        rng = np.random.default_rng(4)
        vecs = np.concatenate([random_rotvecs(rng, 5), rng.normal(size=(5, 3))], 1).astype(np.float32)
        T = pose_vec_to_mat(vecs)
        T_np = np.asarray(T, np.float64)
        composed = self.variant(compose)(T[:-1], T[1:])
        np.testing.assert_allclose(composed, T_np[:-1] @ T_np[1:], atol=1e-5)
        T_inv = self.variant(invert)(T)
        np.testing.assert_allclose(T_inv, np.linalg.inv(T_np), atol=1e-5)
        np.testing.assert_allclose(compose(T, T_inv), np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-6)
        np.testing.assert_allclose(compose(T_inv, T), np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_mat_to_pose_vec_round_trip(self):
        rng = np.random.default_rng(5)
        vecs = np.concatenate([random_rotvecs(rng, 16, 3.0), rng.normal(size=(16, 3))], 1)
        vecs[0, :3] = 0.0  # identity rotation
        vecs[1, :3] = [1e-5, -2e-5, 1e-5]  # Taylor branch
        back = self.variant(lambda v: mat_to_pose_vec(pose_vec_to_mat(v)))(vecs.astype(np.float32))
        np.testing.assert_allclose(back, vecs, atol=2e-5)


# ----------------------------------------------------------------------------- properties


def test_vmap_matches_broadcasting(rng):
    vecs = np.concatenate([random_rotvecs(rng, 6), rng.normal(size=(6, 3))], 1).astype(np.float32)
    T = pose_vec_to_mat(vecs)

    @jax.jit
    def batched(vecs, T):
        return (
            jax.vmap(pose_vec_to_mat)(vecs),
            jax.vmap(invert)(T),
            jax.vmap(matrix_to_quaternion)(T),
            jax.vmap(compose)(T, T),
        )

    for got, want in zip(batched(vecs, T), (T, invert(T), matrix_to_quaternion(T), compose(T, T))):
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_rotations_are_orthonormal(rng):
    R = np.asarray(axis_angle_to_matrix(random_rotvecs(rng, 64, 3.14).astype(np.float32)), np.float64)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=2e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-5, 9.99e-4, 1.001e-3, 1e-2])
def test_near_identity_rotations(angle):
    """Both sides of the Taylor switch (|w| = 1e-3) agree with the series exponential, in float64
    to ~1e-15 and in float32 to its precision."""
    axis = np.array([0.48, -0.6, 0.64])
    w = angle * axis
    expected = np_expm_so3(w)
    with jax.enable_x64(True):
        np.testing.assert_allclose(axis_angle_to_matrix(w), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(axis_angle_to_matrix(w.astype(np.float32)), expected, rtol=0, atol=2e-7)
    # The rotation's small entries (which carry the angle) are accurate relative to the angle.
    R32 = np.asarray(axis_angle_to_matrix(w.astype(np.float32)), np.float64)
    np.testing.assert_allclose(R32[2, 1], expected[2, 1], rtol=1e-6, atol=1e-30)


def test_gradient_at_zero_rotation_is_finite_and_exact():
    """At w = 0, dR/dw_k = skew(e_k) and the second-order term is 0."""
    for jac in (jax.jacfwd, jax.jacrev):
        J = jax.jit(jac(axis_angle_to_matrix))(jnp.zeros(3))
        assert np.all(np.isfinite(J))
        np.testing.assert_allclose(np.moveaxis(np.asarray(J), -1, 0), skew(jnp.eye(3)), atol=1e-7)
    g = jax.jit(jax.grad(lambda v: jnp.sum(pose_vec_to_mat(v) ** 2)))(jnp.zeros(6))
    assert np.all(np.isfinite(g))
    hess = jax.jit(jax.hessian(lambda w: axis_angle_to_matrix(w)[0, 0]))(jnp.zeros(3))
    # R00 = 1 - (y^2 + z^2) / 2 + O(4): Hessian diag(0, -1, -1).
    np.testing.assert_allclose(hess, np.diag([0.0, -1.0, -1.0]), atol=1e-6)


def test_gradient_check_float64():
    rng = np.random.default_rng(6)
    with jax.enable_x64(True):
        rodrigues = jax.jit(axis_angle_to_matrix)
        # A batch covers the exact branch, the Taylor branch and a near half turn in one call.
        w = np.stack([rng.normal(size=3), 1e-4 * rng.normal(size=3), np.array([2.9, 0.5, -0.4])])
        check_grads(rodrigues, (jnp.asarray(w),), order=2, modes=("rev",))
        vec = jnp.asarray(rng.normal(size=6))
        check_grads(jax.jit(pose_vec_to_mat), (vec,), order=1, modes=("fwd", "rev"))
        T = pose_vec_to_mat(vec)
        check_grads(jax.jit(invert), (T,), order=1, modes=("rev",))
        R = axis_angle_to_matrix(jnp.asarray(rng.normal(size=3)))
        check_grads(jax.jit(matrix_to_quaternion), (R,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5)


def test_quaternion_near_half_turn_and_identity():
    for w in ([np.pi - 1e-4, 0, 0], [0, 0, np.pi - 1e-6], [1e-7, 0, 0], [0.0, 0.0, 0.0]):
        w = np.asarray(w)
        with jax.enable_x64(True):
            R = axis_angle_to_matrix(w)
            q = matrix_to_quaternion(R)
            np.testing.assert_allclose(q, np_quaternion(w), atol=1e-9)
            np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)


def test_make_transform_and_invert_broadcast(rng):
    R = axis_angle_to_matrix(random_rotvecs(rng, 6).reshape(2, 3, 3).astype(np.float32))
    t = rng.normal(size=(2, 3, 3)).astype(np.float32)
    T = make_transform(R, t)
    chex.assert_shape(T, (2, 3, 4, 4))
    np.testing.assert_allclose(invert(invert(T)), T, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.floats(0.0, 3.1),
    st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
)
def test_property_round_trips(axis, angle, translation):
    axis = np.asarray(axis)
    norm = np.linalg.norm(axis)
    w = axis / norm * angle if norm > 1e-3 else np.zeros(3)
    vec = np.concatenate([w, translation])
    with jax.enable_x64(True):
        T = pose_vec_to_mat(vec)
        np.testing.assert_allclose(mat_to_pose_vec(T), vec, atol=1e-9)
        np.testing.assert_allclose(compose(T, invert(T)), np.eye(4), atol=1e-12)
        q = matrix_to_quaternion(T)
        assert q[0] >= 0
        np.testing.assert_allclose(quaternion_to_matrix(q), T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(matrix_to_axis_angle(T), w, atol=1e-9)

"""The C++ CPU kernels of the warps against the pure-JAX implementation and float64 NumPy.

On CPU the public warps call the kernels by default, so test_inverse_warp.py and
test_forward_warp.py check them against their references; here both implementations are
compared with each other on the same inputs (border, outside and integer coordinates, several
channel counts, nested vmaps, float32 and float64), the pure-JAX one also against NumPy, and
the dispatch itself (what the compiled HLO calls, the switches, the build errors).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from hrjax import kernels
from hrjax.geometry import MIN_DEPTH, bilinear_sample, forward_warp, inverse_warp, pose_vec_to_mat, reproject
from _references import np_bilinear

pytestmark = pytest.mark.skipif(
    kernels.compiler() is None, reason="no C++ compiler: the kernels cannot be built"
)

K = np.array([[14.0, 0.0, 8.3], [0.0, 13.0, 5.7], [0.0, 0.0, 1.0]])


def coords_everywhere(rng, n, Hh, Ww):
    """Random coordinates inside, on and beyond the border, plus exact integers and half-pixels."""
    random = rng.uniform([-2.5, -2.5], [Ww + 1.5, Hh + 1.5], (n, 2))
    grid = np.stack(np.meshgrid(np.arange(-1.0, Ww + 0.5, 0.5), np.arange(-1.0, Hh + 0.5, 0.5)), -1)
    edges = np.array([[-1.0, 0.0], [0.0, -1.0], [Ww - 1, Hh - 1], [Ww - 1e-4, 0.0], [-1 + 1e-6, 2.0]])
    return np.concatenate([random, grid.reshape(-1, 2), edges])


def test_kernels_build_and_register():
    assert kernels.available()
    assert kernels.use_cpu_kernels(None, jnp.float32)
    assert kernels.use_cpu_kernels("cpu_kernels", jnp.float64)
    assert not kernels.use_cpu_kernels("xla", jnp.float32)
    assert not kernels.use_cpu_kernels(None, jnp.bfloat16)  # not compiled: pure JAX


@pytest.mark.parametrize("channels", [1, 2, 3, 5])  # 1 and 3 are specialised, 2 and 5 generic
def test_bilinear_sample_values_and_gradients_agree(channels):
    rng = np.random.default_rng(channels)
    Hh, Ww = 6, 9
    with jax.enable_x64(True):
        image = jnp.asarray(rng.normal(size=(Hh, Ww, channels)))
        coords = jnp.asarray(coords_everywhere(rng, 300, Hh, Ww))
        ct = jnp.asarray(rng.normal(size=(coords.shape[0], channels)))
        expected = np_bilinear(np.asarray(image), np.asarray(coords[:, 0]), np.asarray(coords[:, 1]))
        results = {}
        for impl in ("xla", "cpu_kernels"):
            sample = lambda i, c: bilinear_sample(i, c, implementation=impl)  # noqa: E731
            values = jax.jit(sample)(image, coords)
            grads = jax.jit(jax.grad(lambda i, c: jnp.sum(sample(i, c) * ct), argnums=(0, 1)))(image, coords)
            np.testing.assert_allclose(values, expected, atol=1e-13)
            results[impl] = grads
        for a, b in zip(results["xla"], results["cpu_kernels"]):
            np.testing.assert_allclose(a, b, atol=1e-12)


def random_batch(seed, batch_shape, Hh=10, Ww=13, dtype=np.float32):
    rng = np.random.default_rng(seed)
    n = int(np.prod(batch_shape))
    image = rng.uniform(0, 1, (n, Hh, Ww, 3))
    depth = rng.uniform(2.0, 6.0, (n, Hh, Ww))
    ref_depth = rng.uniform(2.0, 6.0, (n, Hh, Ww))
    # Large motions: many projections leave the image or land on its border.
    pose = np.concatenate([rng.normal(0, 0.05, (n, 3)), rng.normal(0, 0.4, (n, 3))], 1)
    Ks = np.broadcast_to(K, (n, 3, 3))
    cast = lambda x: jnp.asarray(x.reshape(batch_shape + x.shape[1:]), dtype)  # noqa: E731
    return tuple(cast(x) for x in (image, depth, ref_depth, pose, Ks))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_inverse_warp_nested_vmap_values_and_gradients_agree(dtype):
    """Under two nested vmaps (the objective's batch x scales), the kernels give the pure-JAX
    values and gradients with respect to everything training differentiates."""
    with jax.enable_x64(dtype == np.float64):
        image, depth, ref_depth, pose, Ks = random_batch(0, (2, 3), dtype=dtype)
        rng = np.random.default_rng(1)
        cts = [jnp.asarray(rng.normal(size=s), dtype) for s in (image.shape, depth.shape, depth.shape)]

        def loss(impl):
            def warp(i, d, p, k, r):
                return inverse_warp(i, d, pose_vec_to_mat(p), k, r, implementation=impl)

            def f(image, depth, pose, ref_depth):
                warped, valid, proj, sampled = jax.vmap(jax.vmap(warp))(image, depth, pose, Ks, ref_depth)
                total = jnp.sum(warped * cts[0]) + jnp.sum(proj * cts[1]) + jnp.sum(sampled * cts[2])
                return total, (warped, valid, proj, sampled)

            return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3), has_aux=True))

        (l_x, out_x), g_x = loss("xla")(image, depth, pose, ref_depth)
        (l_k, out_k), g_k = loss("cpu_kernels")(image, depth, pose, ref_depth)
        valid = np.asarray(out_x[1])
        assert 0.2 < valid.mean() < 0.9  # both sides of the border are exercised
        np.testing.assert_array_equal(out_x[1], out_k[1])
        tol = dict(rtol=1e-5, atol=1e-5) if dtype == np.float32 else dict(rtol=1e-12, atol=1e-12)
        for a, b in zip(out_x, out_k):
            np.testing.assert_allclose(a, b, **tol)
        for a, b in zip(g_x, g_k):
            assert a.dtype == dtype
            np.testing.assert_allclose(a, b, rtol=tol["rtol"], atol=tol["atol"] * float(np.abs(a).max()))


def reprojection_inputs(dtype):
    """Depths, poses and skewed intrinsics for a (2, 3) batch; the first example has the
    identity pose and depths exactly at, below and above MIN_DEPTH (the kink of the projection)."""
    rng = np.random.default_rng(6)
    depth = rng.uniform(0.5, 8.0, (6, 7, 9))
    depth[0, 0, :4] = [MIN_DEPTH, 0.5 * MIN_DEPTH, 0.0, -1.0]
    pose = np.concatenate([rng.normal(0, 0.1, (6, 3)), rng.normal(0, 0.5, (6, 3))], 1)
    T = np.array(jax.vmap(pose_vec_to_mat)(jnp.asarray(pose)), np.float64)
    T[0] = np.eye(4)
    Ks = np.broadcast_to(K, (6, 3, 3)).copy()
    Ks[:, 0, 1] = rng.normal(0, 0.5, 6)  # skew
    return tuple(jnp.asarray(x.reshape((2, 3) + x.shape[1:]), dtype) for x in (depth, T, Ks))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_reproject_values_and_gradients_agree(dtype):
    """The reprojection kernel and its VJP give the pure-JAX values and the cotangents of depth,
    every entry of T and of K, under nested vmaps, at the MIN_DEPTH kink included."""
    with jax.enable_x64(dtype == np.float64):
        depth, T, Ks = reprojection_inputs(dtype)
        rng = np.random.default_rng(7)
        cts = [jnp.asarray(rng.normal(size=depth.shape), dtype) for _ in range(3)]

        def run(impl):
            f = jax.vmap(jax.vmap(lambda d, t, k: reproject(d, t, k, implementation=impl)))
            outs, vjp = jax.vjp(f, depth, T, Ks)
            return outs, vjp(tuple(cts))

        run_x, run_k = jax.jit(lambda: run("xla")), jax.jit(lambda: run("cpu_kernels"))
        (out_x, grads_x), (out_k, grads_k) = run_x(), run_k()
        tol = dict(rtol=2e-5, atol=2e-5) if dtype == np.float32 else dict(rtol=1e-12, atol=1e-12)
        for a, b in zip(out_x, out_k):
            np.testing.assert_allclose(a, b, rtol=tol["rtol"], atol=tol["atol"] * float(np.abs(a).max()))
        for a, b in zip(grads_x, grads_k):
            assert b.dtype == dtype
            np.testing.assert_allclose(a, b, rtol=tol["rtol"], atol=tol["atol"] * float(np.abs(a).max()))
        # The kink is exercised: z exactly MIN_DEPTH (JAX gives half the slope there) and below.
        z = np.asarray(out_x[2])
        assert np.any(z == dtype(MIN_DEPTH)) and np.any((z < MIN_DEPTH) & (z > 0))


def test_check_grads_of_the_reprojection_kernel_float64():
    with jax.enable_x64(True):
        depth, T, Ks = reprojection_inputs(np.float64)
        f = jax.jit(lambda d, t, k: reproject(d, t, k, implementation="cpu_kernels"))
        check_grads(f, (depth[1, 2], T[1, 2], Ks[1, 2]), order=1, modes=("rev",), eps=1e-6)


def test_check_grads_of_the_kernels_float64():
    """Finite differences through the kernel path (coordinates away from integers)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        image = jnp.asarray(rng.normal(size=(5, 7, 3)))
        coords = jnp.asarray(rng.uniform(-0.9, 6.9, (40, 2)))
        coords = jnp.where(jnp.abs(coords - jnp.round(coords)) < 0.05, coords + 0.1, coords)
        sample = jax.jit(lambda i, c: bilinear_sample(i, c, implementation="cpu_kernels"))
        check_grads(sample, (image, coords), order=1, modes=("rev",), eps=1e-6)


def test_forward_warp_agrees_exactly_with_ties_and_drops():
    """The C++ z-buffer picks the same winners as the two scatter-mins: forced ties in depth (a
    fronto-parallel plane squeezed onto fewer columns), points behind the camera and outside."""
    rng = np.random.default_rng(3)
    Hh, Ww = 11, 16
    image = jnp.asarray(rng.uniform(0, 1, (4, Hh, Ww, 3)), jnp.float32)
    depth = np.full((4, Hh, Ww), 4.0, np.float32)
    depth[1] = rng.uniform(1.0, 9.0, (Hh, Ww))
    depth[2, :, :5] = 0.5  # behind the camera after the translation below
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (4, 4, 4)).copy()
    T[0, 2, 3] = 4.0  # zoom out: many sources per target pixel, all at one depth
    T[1, :3, 3] = [0.3, -0.2, 0.1]
    T[2, 2, 3] = -1.0
    T[3, 0, 3] = 2.5  # most points leave the image
    Ks = jnp.asarray(np.broadcast_to(K, (4, 3, 3)), jnp.float32)
    outs = {
        impl: jax.jit(jax.vmap(lambda i, d, t, k: forward_warp(i, d, t, k, implementation=impl)))(
            image, jnp.asarray(depth), jnp.asarray(T), Ks
        )
        for impl in ("xla", "cpu_kernels")
    }
    hit = np.asarray(outs["xla"][2])
    assert 0.05 < hit[0].mean() < 0.6 and hit[3].mean() < 0.9
    np.testing.assert_array_equal(outs["xla"][0], outs["cpu_kernels"][0])
    np.testing.assert_array_equal(outs["xla"][2], outs["cpu_kernels"][2])
    np.testing.assert_allclose(outs["xla"][1], outs["cpu_kernels"][1], rtol=1e-6)


def _compiled_text(fn, *args):
    return jax.jit(fn).lower(*args).compile().as_text()


def test_dispatch_in_the_compiled_program():
    image, depth, ref_depth, pose, Ks = random_batch(4, (1,))
    args = (image[0], depth[0], pose_vec_to_mat(pose[0]), Ks[0], ref_depth[0])

    def grad_depths(impl):
        def loss(depth, ref_depth):
            warped, _, _, sampled = inverse_warp(args[0], depth, args[2], args[3], ref_depth, implementation=impl)
            return jnp.sum(warped) + jnp.sum(sampled)

        return jax.value_and_grad(loss, argnums=(0, 1))

    default = _compiled_text(grad_depths(None), args[1], args[4])
    assert "hrjax_bilinear_forward_f32" in default
    assert "hrjax_bilinear_backward_coords_f32" in default
    assert "hrjax_reproject_f32" in default and "hrjax_reproject_grad_f32" in default
    # The reference image is data: its gradient kernel is dropped, the depth's is kept.
    assert default.count("hrjax_bilinear_backward_image_f32") == 1
    assert "hrjax_" not in _compiled_text(grad_depths("xla"), args[1], args[4])
    splat = _compiled_text(lambda i, d: forward_warp(i, d, args[2], args[3]), args[0], args[1])
    assert "hrjax_splat_zbuffer_f32" in splat


def test_switches_and_errors(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="implementation must be one of"):
        inverse_warp(np.zeros((2, 2, 3), np.float32), np.ones((2, 2), np.float32), np.eye(4), np.eye(3),
                     implementation="cuda")
    with pytest.raises(ValueError, match="float32 and float64"):
        kernels.use_cpu_kernels("cpu_kernels", jnp.float16)
    monkeypatch.setenv(kernels.ENV_SWITCH, "0")
    assert not kernels.use_cpu_kernels(None, jnp.float32)
    with pytest.raises(kernels.KernelBuildError, match=kernels.ENV_SWITCH):
        kernels.use_cpu_kernels("cpu_kernels", jnp.float32)
    monkeypatch.delenv(kernels.ENV_SWITCH)
    # A compiler that fails: the error names the command and carries its message.
    monkeypatch.setenv("HRJAX_CACHE_DIR", str(tmp_path))
    broken = tmp_path / "broken-c++"
    broken.write_text("#!/bin/sh\necho 'broken-c++: no such compiler' >&2\nexit 3\n")
    broken.chmod(0o755)
    with pytest.raises(kernels.KernelBuildError, match="no such compiler"):
        kernels.build(str(broken))
    assert not list(tmp_path.glob("*.so"))  # nothing half-written is left to be loaded


def test_build_is_cached():
    """Building again with the same source, jaxlib and compiler returns the cached library."""
    first = kernels.build()
    mtime = os.stat(first).st_mtime_ns
    assert kernels.build() == first and os.stat(first).st_mtime_ns == mtime
    assert first.name.startswith("hrjax_kernels-") and first.suffix == ".so"


def test_a_process_waiting_for_the_build_lock_says_which_process_holds_it(tmp_path, capfd):
    """flock conflicts between two open files even in one process: the thread plays the second."""
    import threading

    from hrjax.kernels import loader

    lock_path = tmp_path / "hrjax_kernels-test.lock"
    entered = threading.Event()

    def second_process():
        with loader._exclusive(lock_path):
            entered.set()

    with loader._exclusive(lock_path):
        assert lock_path.read_text() == str(os.getpid())
        waiter = threading.Thread(target=second_process)
        waiter.start()
        said = ""
        for _ in range(500):  # until the waiter has printed (and blocked), at most 5 s
            said += capfd.readouterr().err
            if "waiting for process" in said or entered.wait(0.01):
                break
        assert not entered.is_set(), "the lock did not exclude the second holder"
        assert f"waiting for process {os.getpid()}, which holds {lock_path}" in said
    waiter.join(timeout=10)
    assert entered.is_set() and lock_path.read_text() == str(os.getpid())

"""Every function with a custom VJP accepts NumPy inputs vmapped under jit (jax_util.jax_values)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from hrjax.geometry import bilinear_sample, forward_warp, inverse_warp, reproject
from hrjax.losses import photometric_error


@pytest.mark.parametrize("implementation", ["xla", None])
def test_vmap_over_numpy_inputs_under_jit(implementation):
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (2, 5, 6, 3)).astype(np.float32)
    depth = rng.uniform(1, 3, (2, 5, 6)).astype(np.float32)
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4))
    K = np.broadcast_to(np.array([[4.0, 0, 3], [0, 4, 2.5], [0, 0, 1]], np.float32), (2, 3, 3))
    coords = rng.uniform(0, 4, (2, 7, 2)).astype(np.float32)
    impl = dict(implementation=implementation)
    calls = {
        "reproject": lambda: jax.vmap(lambda d, t, k: reproject(d, t, k, **impl))(depth, T, K),
        "inverse_warp": lambda: jax.vmap(
            lambda i, d, t, k: inverse_warp(i, d, t, k, ref_depth=d, **impl))(image, depth, T, K),
        "bilinear_sample": lambda: jax.vmap(lambda i, c: bilinear_sample(i, c, **impl))(image, coords),
        "photometric_error": lambda: jax.vmap(lambda a: photometric_error(a, a, **impl))(image),
        "forward_warp": lambda: jax.vmap(lambda i, d, t, k: forward_warp(i, d, t, k, **impl))(
            image, depth, T, K),
    }
    for name, call in calls.items():
        eager = call()
        jitted = jax.jit(call)()
        for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6, err_msg=name)
    # With the identity pose, the warp reproduces the image away from the border.
    warped = jax.jit(calls["inverse_warp"])()[0]
    np.testing.assert_allclose(warped[:, 1:-1, 1:-1], image[:, 1:-1, 1:-1], atol=1e-5)

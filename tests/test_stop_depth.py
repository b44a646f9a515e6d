"""stop_D (design.md 2.2, Table III(a)) end to end through a tiny HRModel (evidence (1)).

With ``stop_depth_coarse`` the terms of the coarse level m < M give every DepthNet parameter
exactly zero gradient; without it ("A-depth <-> A-pose") they do not. stop_gradient changes no
value and no pose path, so the PoseNet gradients of the full loss are the same in both.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hrjax import objective
from hrjax.config import LossConfig, load_config
from hrjax.data.synthetic import synthetic_pair
from hrjax.models.model import HRModel

B, H, W = 2, 64, 64




def coarse_terms(terms: dict, num_levels: int) -> jax.Array:
    """Sum of the L^R and L^GC terms of the levels m < M (names "photo/<dir>/m<m>/s<n>")."""
    coarse = [f"/m{m}/" for m in range(1, num_levels)]
    return sum(v for k, v in terms.items() if any(tag in k for tag in coarse))


@pytest.fixture(scope="module")
def gradients():
    """For both settings: the loss, d(total)/d params and d(coarse terms)/d params."""
    model = HRModel(2, width=1 / 16, rngs=nnx.Rngs(0))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    pairs = [synthetic_pair(H, W, seed=2, frame=f) for f in (0, 6)]
    batch = {
        k: jnp.asarray(np.stack([p[k] for p in pairs]), jnp.float32)
        for k in ("target", "reference", "K")
    }

    def grads(params, rest, batch, loss_config):
        def losses(params):
            model = nnx.merge(graphdef, params, rest, copy=True)
            total, terms = objective.unsupervised_loss(model, batch, loss_config)
            return jnp.stack([total, coarse_terms(terms, len(model.pose_nets))])

        values, vjp = jax.vjp(losses, params)
        (per_output,) = jax.vmap(vjp)(
            jnp.eye(2, dtype=values.dtype)
        )  # one backward pass for both rows
        return (
            values,
            jax.tree.map(lambda g: g[0], per_output),
            jax.tree.map(lambda g: g[1], per_output),
        )

    fn = jax.jit(grads, static_argnums=3)
    # NumPy leaves: the checks below then cost no per-leaf dispatch.
    return {
        stop: jax.tree.map(np.asarray, fn(params, rest, batch, LossConfig(stop_depth_coarse=stop)))
        for stop in (True, False)
    }


@pytest.mark.integration
def test_coarse_levels_give_the_depth_net_exactly_zero_gradient(gradients):
    values, _, coarse = gradients[True]
    assert float(values[1]) > 0.0  # the coarse terms exist and are not trivially zero
    leaves = jax.tree.leaves(coarse["depth_net"])
    assert len(leaves) > 50  # every kernel, bias and BatchNorm scale of the DepthNet
    assert all(bool(np.all(leaf == 0)) for leaf in leaves)
    # The coarse PoseNet still learns from them.
    assert float(sum(np.abs(g).sum() for g in jax.tree.leaves(coarse["pose_nets"][0]))) > 0.0


@pytest.mark.integration
def test_without_stop_depth_the_coarse_levels_reach_every_depth_parameter(gradients):
    _, _, coarse = gradients[False]
    leaves = jax.tree.leaves(coarse["depth_net"])
    assert all(bool(np.any(leaf != 0)) for leaf in leaves)


@pytest.mark.integration
def test_pose_gradients_and_values_do_not_depend_on_stop_depth(gradients):
    values_stop, total_stop, _ = gradients[True]
    values_free, total_free, _ = gradients[False]
    np.testing.assert_allclose(np.asarray(values_stop), np.asarray(values_free), rtol=1e-6)
    for name in ("pose_nets", "w_t", "w_q"):
        a = jax.tree.leaves(total_stop[name])
        b = jax.tree.leaves(total_free[name])
        norm = np.sqrt(sum(float(np.sum(x * x)) for x in a))
        diff = np.sqrt(sum(float(np.sum((x - y) ** 2)) for x, y in zip(a, b)))
        assert diff <= 1e-6 * max(norm, 1e-30), (name, diff, norm)
    pose_norm = np.sqrt(sum(float(np.sum(x * x)) for x in jax.tree.leaves(total_stop["pose_nets"])))
    assert pose_norm > 0.0
    # ... while the DepthNet gradient of the full loss does change (the coarse terms drop out).
    a = jax.tree.leaves(total_stop["depth_net"])
    b = jax.tree.leaves(total_free["depth_net"])
    diff = np.sqrt(sum(float(np.sum((x - y) ** 2)) for x, y in zip(a, b)))
    assert diff > 1e-3 * np.sqrt(sum(float(np.sum(x * x)) for x in a))


def test_table3a_configs_switch_stop_depth():
    assert load_config("paper_table3a_stop_depth").loss.stop_depth_coarse is True
    assert load_config("paper_table3a_all_depth_all_pose").loss.stop_depth_coarse is False

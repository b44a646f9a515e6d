"""The Telea callback inside jax.shard_map over a mesh axis "data" (2 fake CPU devices).

Runs in a subprocess: the device count must be fixed before JAX initialises.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

WORKER = textwrap.dedent(
    """
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    sys.path.insert(0, sys.argv[1])
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from hrjax.augment import augmentation_loss
    from hrjax.config import AugmentConfig
    from _augment_fixtures import bind, init_pose_net, synthetic_batch

    assert len(jax.devices()) == 2
    config = AugmentConfig(filler="telea")
    image, depth, K = synthetic_batch(4, 24, 40)
    params = [init_pose_net(s) for s in range(2)]
    key = jax.random.key(5)

    def loss_fn(params, w_t, image, depth, K, key):
        return augmentation_loss(bind(params), w_t, -2.0, image, depth, K, key, config)

    def global_loss(params, w_t, image, depth, K, key):
        # With check_vma the replicated parameters' cotangents are summed over "data" by the
        # transpose of their implicit broadcast; differentiating the pmean'd loss makes that sum
        # the mean gradient.
        loss, terms = loss_fn(params, w_t, image, depth, K, key)
        return jax.lax.pmean(loss, "data"), terms

    def step(params, w_t, image, depth, K, key):
        (loss, terms), grads = jax.value_and_grad(global_loss, argnums=(0, 1), has_aux=True)(
            params, w_t, image, depth, K, key)
        return loss, jax.lax.psum(terms["aug/telea_ms"], "data"), grads

    mesh = jax.make_mesh((2,), ("data",))
    sharded = jax.jit(jax.shard_map(
        step, mesh=mesh,
        in_specs=(P(), P(), P("data"), P("data"), P("data"), P()),
        out_specs=(P(), P(), P()),
    ))
    put = lambda x: jax.device_put(x, NamedSharding(mesh, P("data")))
    loss, telea_ms, (g_params, g_wt) = sharded(params, jnp.float32(0.3), put(image), put(depth), put(K), key)

    # Reference: each half on its own (every shard draws its poses from the same key), averaged.
    single = jax.jit(jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True))
    halves = [single(params, jnp.float32(0.3), image[i:i + 2], depth[i:i + 2], K[i:i + 2], key) for i in (0, 2)]
    ref_loss = np.mean([float(h[0][0]) for h in halves])
    ref_wt = np.mean([float(h[1][1]) for h in halves])
    ref_A = np.mean([np.asarray(h[1][0][0]["A"]) for h in halves], axis=0)
    print(json.dumps(dict(
        loss=float(loss), ref_loss=float(ref_loss), telea_ms=float(telea_ms),
        g_wt=float(g_wt), ref_wt=float(ref_wt),
        g_A_err=float(np.abs(np.asarray(g_params[0]["A"]) - ref_A).max()),
        g_A_max=float(np.abs(ref_A).max()),
    )))
    """
)


@pytest.mark.integration
def test_telea_augmentation_under_shard_map(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    tests_dir = Path(__file__).resolve().parent
    result = subprocess.run(
        [sys.executable, str(script), str(tests_dir)], capture_output=True, text=True, env=env, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert abs(out["loss"] - out["ref_loss"]) < 1e-5 * max(1.0, abs(out["ref_loss"]))
    assert abs(out["g_wt"] - out["ref_wt"]) < 1e-5
    assert out["g_A_max"] > 0 and out["g_A_err"] < 1e-5 * max(1.0, out["g_A_max"])
    assert out["telea_ms"] > 0  # both shards' host time, summed

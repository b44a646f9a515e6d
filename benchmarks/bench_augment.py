"""Benchmark the pose augmentation: augmented views (Telea / diffuse) and where Telea runs.

Rows, per image size, batch of 4 synthetic-street frames with their exact depth and T_aug drawn
from the default (6-DoF) config:

  views telea (callback in jit)  batched ``augment_view`` with Telea through the host callback
  views telea host part          ``telea_inpaint_host`` alone: the host share of the row above
  views diffuse (jit)            the pure-JAX filler
      reference for these three: the NumPy/OpenCV-only path (NumPy z-buffer splat, cv2.dilate,
      cv2.inpaint).
  step (a) telea callback in jit  one jitted value_and_grad: DepthNet depth -> augmented views
                                  (Telea inside through the callback) -> PoseNet chain -> L_aug
  step (b) telea two stages       jitted depth + splat + masks -> host Telea -> jitted loss+grad
                                  (which runs the DepthNet again, as a train step does anyway)
  step diffuse in jit             (a) with the diffuse filler
      reference for the steps: the loss+grad stage alone on a precomputed augmented view, so
      the ratio is the cost of making the view in each arrangement.

The steps use an ``HRModel`` with 2 PoseNets at ``--width`` (1.0 = ResNet18). Medians after
warm-up, the variants of one table block timed interleaved (``benchmarks.timing.interleaved``).

    python -m benchmarks.bench_augment [--shapes 128x416 256x832] [--width 0.25] [--stat min] [--json FILE]
"""

from __future__ import annotations

import argparse
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Row, report
from benchmarks.timing import interleaved, machine
from hrjax.augment import (
    augmented_views,
    compose_fill,
    hole_masks,
    sample_poses,
    supervised_pose_loss,
    telea_inpaint_host,
)
from hrjax.config import AugmentConfig
from hrjax.data import synthetic
from hrjax.geometry import forward_warp
from hrjax.refinement import refine_poses

BATCH = 4


def time_variants(fns: dict, repeats: int, stat: str = "median") -> dict[str, float]:
    """Milliseconds per call of each ``fns[name]()``, timed interleaved so that every variant sees
    the same machine load (this machine's cores are shared); ``stat`` is median or min."""
    return {name: t.stat(stat) for name, t in interleaved(fns, warmup=2, repeats=repeats).items()}


def make_inputs(height: int, width: int, config: AugmentConfig, seed: int = 0):
    """Four frames of the synthetic street with exact depth, K, and T_aug from ``config``."""
    scene = synthetic.make_scene(seed)
    poses = synthetic.make_trajectory(4 * BATCH, seed)
    K = synthetic.kitti_like_intrinsics(height, width).astype(np.float32)
    frames = [synthetic.render(scene, poses[4 * i], K, height, width) for i in range(BATCH)]
    image = np.stack([f[0] for f in frames])
    depth = np.stack([f[1] for f in frames])
    key = jax.random.key(seed)
    T_aug = np.asarray(sample_poses(key, BATCH, config))
    return image, depth, np.repeat(K[None], BATCH, 0), T_aug, key


def numpy_splat(image: np.ndarray, depth: np.ndarray, T: np.ndarray, K: np.ndarray):
    """NumPy forward warp: nearest pixel, smallest depth wins (ties: first source pixel)."""
    H, W, C = image.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W, np.float32)])
    points = T[:3, :3] @ (rays * depth.ravel()) + T[:3, 3:4]
    z = points[2]
    safe = np.maximum(z, 1e-3)
    pu = np.round(K[0, 0] * points[0] / safe + K[0, 1] * points[1] / safe + K[0, 2])
    pv = np.round(K[1, 1] * points[1] / safe + K[1, 2])
    keep = (z > 1e-3) & (pu >= 0) & (pu <= W - 1) & (pv >= 0) & (pv <= H - 1)
    source = np.flatnonzero(keep)
    target = (pv[keep] * W + pu[keep]).astype(np.int64)
    order = np.lexsort((source, z[keep], target))
    first = np.ones(order.size, bool)
    first[1:] = target[order][1:] != target[order][:-1]
    winners = order[first]
    out = np.zeros((H * W, C), np.float32)
    out[target[winners]] = image.reshape(-1, C)[source[winners]]
    hit = np.zeros(H * W, np.float32)
    hit[target[winners]] = 1.0
    return out.reshape(H, W, C), hit.reshape(H, W)


def numpy_views(image, depth, T_aug, K, dilation: int = 3, radius: int = 3) -> np.ndarray:
    """The NumPy/OpenCV-only path for a batch: splat, cv2.dilate, cv2.inpaint, compose."""
    out = np.empty_like(image)
    kernel = np.ones((dilation, dilation), np.uint8)
    for b in range(image.shape[0]):
        splat, hit = numpy_splat(image[b], depth[b], T_aug[b], K[b])
        hit8 = hit.astype(np.uint8)
        fill = cv2.dilate(hit8, kernel) - hit8
        quantised = np.round(splat * 255).astype(np.uint8)
        painted = cv2.inpaint(quantised, 1 - hit8, radius, cv2.INPAINT_TELEA) / np.float32(255)
        out[b] = np.where(hit[..., None] > 0, splat, np.where(fill[..., None] > 0, painted, 0))
    return out


def view_rows(shape_name, image, depth, K, T_aug, repeats, stat) -> list[Row]:
    fns = {"reference": lambda: numpy_views(image, depth, T_aug, K)}
    for filler in ("telea", "diffuse"):
        config = AugmentConfig(filler=filler)
        fn = jax.jit(lambda i, d, T, k, c=config: augmented_views(i, d, T, k, c).image)
        fns[filler] = functools.partial(fn, image, depth, T_aug, K)
    splat, _, hit = jax.jit(jax.vmap(forward_warp))(image, depth, T_aug, K)
    _, _, fill = jax.vmap(hole_masks)(hit)
    splat, hit, fill = (np.asarray(x) for x in (splat, hit, fill))
    fns["host"] = lambda: telea_inpaint_host(splat, hit, fill, 3)
    ms = time_variants(fns, repeats, stat)
    ref = ms["reference"]
    return [
        Row("views telea (callback in jit)", shape_name, ms["telea"], ref, reference="numpy+cv2"),
        Row("views telea host part", shape_name, ms["host"], ref, reference="numpy+cv2"),
        Row("views diffuse (jit)", shape_name, ms["diffuse"], ref, reference="numpy+cv2"),
    ]


def step_rows(shape_name, image, depth, K, key, width, repeats, stat) -> list[Row]:
    from flax import nnx

    from hrjax.models import HRModel

    model = HRModel(num_pose_nets=2, width=width, rngs=nnx.Rngs(0))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    image = jnp.asarray(image)
    K = jnp.asarray(K)

    def predicted_depth(model, image):
        return jax.lax.stop_gradient(1.0 / model.depth_net(image)[0])

    def loss_on_view(params, image, augmented, T_aug, K):
        model = nnx.merge(graphdef, params, rest, copy=True)
        depth = predicted_depth(model, image)
        poses = refine_poses(model.pose_nets, image, augmented, depth, K)
        return supervised_pose_loss(poses, T_aug, model.w_t[...], model.w_q[...])[0]

    def one_jit_loss(params, image, K, key, config):
        model = nnx.merge(graphdef, params, rest, copy=True)
        depth = predicted_depth(model, image)
        T_aug = sample_poses(key, image.shape[0], config)
        augmented = augmented_views(image, depth, T_aug, K, config).image
        poses = refine_poses(model.pose_nets, image, augmented, depth, K)
        return supervised_pose_loss(poses, T_aug, model.w_t[...], model.w_q[...])[0]

    stage_loss = jax.jit(jax.value_and_grad(loss_on_view))

    @jax.jit
    def stage_views(params, image, K, key):
        model = nnx.merge(graphdef, params, rest, copy=True)
        depth = predicted_depth(model, image)
        T_aug = sample_poses(key, image.shape[0], AugmentConfig())
        splat, _, hit = jax.vmap(forward_warp)(image, depth, T_aug, K)
        _, _, fill = jax.vmap(hole_masks)(hit)
        return splat, hit, fill, T_aug

    def two_stages():
        splat, hit, fill, T_aug = (np.asarray(x) for x in stage_views(params, image, K, key))
        painted, _ = telea_inpaint_host(splat, hit, fill, 3)
        augmented = np.asarray(jax.vmap(compose_fill)(splat, hit, fill, painted))
        return stage_loss(params, image, augmented, T_aug, K)

    splat, hit, fill, T_aug = stage_views(params, image, K, key)
    precomputed = jnp.asarray(jax.vmap(compose_fill)(splat, hit, fill, splat))
    fns = {"reference": lambda: stage_loss(params, image, precomputed, T_aug, K), "two": two_stages}
    for name, config in (("telea", AugmentConfig(filler="telea")), ("diffuse", AugmentConfig(filler="diffuse"))):
        fn = jax.jit(jax.value_and_grad(functools.partial(one_jit_loss, config=config)))
        fns[name] = functools.partial(fn, params, image, K, key)
    ms = time_variants(fns, repeats, stat)
    ref = ms["reference"]
    return [
        Row("step (a) telea callback in jit", shape_name, ms["telea"], ref, reference="loss stage alone"),
        Row("step (b) telea two stages", shape_name, ms["two"], ref, reference="loss stage alone"),
        Row("step diffuse in jit", shape_name, ms["diffuse"], ref, reference="loss stage alone"),
    ]


def run(shapes, repeats: int, width: float, steps: bool, stat: str = "median") -> list[Row]:
    print(machine())
    rows = []
    for height, width_px in shapes:
        shape_name = f"{BATCH}x{height}x{width_px}"
        image, depth, K, T_aug, key = make_inputs(height, width_px, AugmentConfig())
        new = view_rows(shape_name, image, depth, K, T_aug, repeats, stat)
        if steps:
            new += step_rows(shape_name, image, depth, K, key, width, repeats, stat)
        for row in new:
            print(f"{row.name:34s} {row.shape:14s} {row.hrjax_ms:9.1f} ms  (ref {row.reference_ms:9.1f} ms)")
        rows += new
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["128x416", "256x832"], help="HxW")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--width", type=float, default=0.25, help="network width of the step rows")
    parser.add_argument("--no-steps", action="store_true", help="only the view rows")
    parser.add_argument("--stat", choices=("median", "min"), default="median",
                        help="statistic of the interleaved runs (min on a shared, noisy machine)")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    shapes = [tuple(int(s) for s in shape.lower().split("x")) for shape in args.shapes]
    rows = run(shapes, args.repeats, args.width, not args.no_steps, args.stat)
    return report(rows, args.json)


if __name__ == "__main__":
    raise SystemExit(main())

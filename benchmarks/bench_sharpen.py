"""Step cost of the official depth sharpening (``augment.sharpen_depth``) in the augmented views.

Times the jitted batched ``augmented_views`` (diffuse filler, pure JAX, the official collision
mask and 4x4 dilation) with and without ``sharpen_depth``, and the sharpening alone, timed
interleaved (``benchmarks.timing.interleaved``), on a batch of smooth images with box-shaped
depth edges.

    python -m benchmarks.bench_sharpen [--shape 64x192] [--batch 4] [--repeats 30]
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np
from scipy import ndimage

from benchmarks.timing import interleaved, machine
from hrjax.augment import augmentation_poses, augmented_views, sharpen_depth
from hrjax.config import AugmentConfig


def inputs(B, H, W, seed=0):
    rng = np.random.default_rng(seed)
    v, u = np.arange(H)[:, None, None], np.arange(W)[None, :, None]
    images, depths = [], []
    for b in range(B):
        images.append(0.5 + 0.3 * np.sin(0.31 * u + 0.17 * v + rng.uniform(0, 6, 3)) * np.cos(0.23 * v))
        depth = 20.0 - 8.0 * v[..., 0] / H + np.zeros((H, W))
        for _ in range(6):
            r, c = rng.integers(0, H - H // 4), rng.integers(0, W - W // 8)
            depth[r : r + H // 4, c : c + W // 8] = rng.uniform(3.0, 6.0)
        depths.append(1.0 / ndimage.uniform_filter(1.0 / depth, size=3, mode="nearest"))
    K = np.array([[0.58 * W, 0, W / 2 - 0.5], [0, 0.58 * W, H / 2 - 0.5], [0, 0, 1.0]])
    return (np.asarray(images, np.float32), np.asarray(depths, np.float32),
            np.repeat(K[None], B, 0).astype(np.float32))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="64x192", help="HxW")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args(argv)
    print(machine())
    H, W = (int(x) for x in args.shape.split("x"))
    image, depth, K = inputs(args.batch, H, W)
    base = AugmentConfig(filler="diffuse", collision_mask=True, dilation_4x4=True, translation=False)
    T_aug = augmentation_poses(jax.random.key(0), depth, base)
    fns = {}
    for name, sharpen in (("views", False), ("views + sharpen", True)):
        config = dataclasses.replace(base, sharpen_depth=sharpen)
        fns[name] = jax.jit(lambda i, d, T, k, c=config: augmented_views(i, d, T, k, c).image)
    fns["sharpen alone"] = jax.jit(jax.vmap(sharpen_depth))
    calls = {
        "views": lambda: fns["views"](image, depth, T_aug, K),
        "views + sharpen": lambda: fns["views + sharpen"](image, depth, T_aug, K),
        "sharpen alone": lambda: fns["sharpen alone"](depth),
    }
    times = interleaved(calls, warmup=3, repeats=args.repeats)
    print(f"{jax.devices()[0].platform} x{jax.device_count()}, batch {args.batch} at {H}x{W}, "
          f"{args.repeats} interleaved repeats, ms (median, min):")
    for name, t in times.items():
        print(f"  {name:16s} {t.median_ms:8.3f} {t.min_ms:8.3f}")
    extra = times["views + sharpen"].median_ms - times["views"].median_ms
    print(f"  sharpening adds {extra:.3f} ms a batch (median difference)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark the warp kernels: inverse warp forward, forward+backward, and the forward warp (splat).

References: a PyTorch Monodepth2-style warp (backproject / project + ``grid_sample``) with the
same gradients, when torch is installed (it is not a dependency), and NumPy's ``minimum.at``
z-buffer for the splat. Batch of 4 in float32; medians after warm-up, each hrjax row timed
interleaved with its references (``benchmarks.timing.interleaved``).

    python -m benchmarks.bench_warp [--shapes 256x832 128x416] [--repeats 30] [--json FILE] [--xla]

On CPU the hrjax rows run the C++ kernels of ``hrjax.kernels``; ``--xla`` adds "<name>[xla]" rows
for the pure-JAX implementation, which is what GPU and TPU run.

The forward+backward rows differentiate what training differentiates: the target depth, the
pose vector and the reference depth (through the sampled reference depth); the reference image
is data, so neither side computes an image gradient.
"""

from __future__ import annotations

import argparse
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Row, bandwidth_floor_ms, copy_bandwidth_gbs, report
from benchmarks.timing import interleaved, machine
from hrjax.geometry import forward_warp, inverse_warp, pose_vec_to_mat

BATCH = 4
F32 = 4  # bytes


def make_inputs(batch: int, height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A KITTI-like batch: random images, smooth positive depths, small forward motions."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(0, 1, (batch, height, width, 3)).astype(np.float32)
    v = np.linspace(0, 1, height)[:, None]
    u = np.linspace(0, 1, width)[None, :]
    base = 3.0 + 40.0 * (1.0 - v) ** 2 + 5.0 * np.sin(6 * u) ** 2
    tgt_depth = (base[None] * rng.uniform(0.9, 1.1, (batch, height, width))).astype(np.float32)
    ref_depth = (base[None] * rng.uniform(0.9, 1.1, (batch, height, width))).astype(np.float32)
    K = np.array(
        [[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1]], np.float32
    )
    K = np.broadcast_to(K, (batch, 3, 3)).copy()
    pose_vec = np.concatenate(
        [rng.normal(0, 0.01, (batch, 3)), rng.normal(0, 0.05, (batch, 3)) + [0, 0, 0.5]], axis=1
    ).astype(np.float32)
    cot_image = rng.normal(size=image.shape).astype(np.float32)
    cot_proj = rng.normal(size=tgt_depth.shape).astype(np.float32)
    cot_sampled = rng.normal(size=tgt_depth.shape).astype(np.float32)
    return dict(
        image=image, tgt_depth=tgt_depth, ref_depth=ref_depth, K=K, pose_vec=pose_vec,
        cot_image=cot_image, cot_proj=cot_proj, cot_sampled=cot_sampled,
    )


# ----------------------------------------------------------------------------- hrjax


def _warp_batch(image, tgt_depth, pose_vec, K, ref_depth, implementation=None):
    def warp(i, d, p, k, r):
        return inverse_warp(i, d, pose_vec_to_mat(p), k, ref_depth=r, implementation=implementation)

    return jax.vmap(warp)(image, tgt_depth, pose_vec, K, ref_depth)


def _linear_loss(tgt_depth, pose_vec, ref_depth, image, K, cot_image, cot_proj, cot_sampled,
                 implementation=None):
    warped, _, proj, sampled = _warp_batch(image, tgt_depth, pose_vec, K, ref_depth, implementation)
    return jnp.sum(warped * cot_image) + jnp.sum(proj * cot_proj) + jnp.sum(sampled * cot_sampled)


def hrjax_fns(x, implementation=None):
    """The timed hrjax functions; implementation "xla" is the pure-JAX path (GPU and TPU's)."""
    args = {k: jnp.asarray(v) for k, v in x.items()}
    fwd = jax.jit(functools.partial(_warp_batch, implementation=implementation))
    grad = jax.jit(jax.value_and_grad(
        functools.partial(_linear_loss, implementation=implementation), argnums=(0, 1, 2)))
    splat = jax.jit(jax.vmap(functools.partial(forward_warp, implementation=implementation)))
    T = jax.vmap(pose_vec_to_mat)(args["pose_vec"])
    return {
        "inverse_warp/forward": lambda: fwd(
            args["image"], args["tgt_depth"], args["pose_vec"], args["K"], args["ref_depth"]
        ),
        "inverse_warp/forward+backward": lambda: grad(
            args["tgt_depth"], args["pose_vec"], args["ref_depth"], args["image"], args["K"],
            args["cot_image"], args["cot_proj"], args["cot_sampled"],
        ),
        "forward_warp": lambda: splat(args["image"], args["tgt_depth"], T, args["K"]),
    }


# ----------------------------------------------------------------------------- PyTorch


def torch_fns(x):
    """Monodepth2-style reference: BackprojectDepth, Project3D, grid_sample (align_corners=True,
    which is this project's pixel convention), Rodrigues for the pose. Returns {} without torch."""
    try:
        import torch
        import torch.nn.functional as F
    except ImportError:
        return {}
    torch.set_num_threads(os.cpu_count() or 1)
    B, H, W, _ = x["image"].shape
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in x.items()}
    image = t["image"].permute(0, 3, 1, 2).contiguous()
    cot_image = t["cot_image"].permute(0, 3, 1, 2).contiguous()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W)], 0)[None].expand(B, 3, H * W)
    inv_K = torch.linalg.inv(t["K"])

    def rodrigues(pv):
        r, trans = pv[:, :3], pv[:, 3:]
        theta = torch.linalg.norm(r, dim=1, keepdim=True).clamp_min(1e-7)
        axis = r / theta
        c, s = torch.cos(theta)[..., None], torch.sin(theta)[..., None]
        ax, ay, az = axis[:, 0], axis[:, 1], axis[:, 2]
        zero = torch.zeros_like(ax)
        Kx = torch.stack([zero, -az, ay, az, zero, -ax, -ay, ax, zero], 1).view(-1, 3, 3)
        R = torch.eye(3)[None] + s * Kx + (1 - c) * (Kx @ Kx)
        return R, trans

    def warp(tgt_depth, pose_vec, ref_depth, separate: bool):
        R, trans = rodrigues(pose_vec)
        cam = (inv_K @ pix) * tgt_depth.view(B, 1, -1)
        P = t["K"] @ torch.cat([R, trans[..., None]], 2)
        cam_h = torch.cat([cam, torch.ones(B, 1, H * W)], 1)
        proj = P @ cam_h
        z = proj[:, 2]
        pix_uv = proj[:, :2] / z.clamp_min(1e-3)[:, None]
        grid = torch.stack([pix_uv[:, 0] / (W - 1) * 2 - 1, pix_uv[:, 1] / (H - 1) * 2 - 1], -1)
        grid = grid.view(B, H, W, 2)
        if separate:
            warped = F.grid_sample(image, grid, padding_mode="zeros", align_corners=True)
            sampled = F.grid_sample(ref_depth[:, None], grid, padding_mode="zeros", align_corners=True)[:, 0]
        else:
            both = F.grid_sample(torch.cat([image, ref_depth[:, None]], 1), grid, padding_mode="zeros", align_corners=True)
            warped, sampled = both[:, :3], both[:, 3]
        valid = (z > 1e-3) & (pix_uv[:, 0] >= 0) & (pix_uv[:, 0] <= W - 1) & (pix_uv[:, 1] >= 0) & (pix_uv[:, 1] <= H - 1)
        return warped, valid, z.view(B, H, W), sampled

    def fwd(separate):
        with torch.no_grad():
            return warp(t["tgt_depth"], t["pose_vec"], t["ref_depth"], separate)

    def fwd_bwd(separate):
        d = t["tgt_depth"].clone().requires_grad_(True)
        p = t["pose_vec"].clone().requires_grad_(True)
        r = t["ref_depth"].clone().requires_grad_(True)
        warped, _, proj, sampled = warp(d, p, r, separate)
        loss = (warped * cot_image).sum() + (proj * t["cot_proj"]).sum() + (sampled * t["cot_sampled"]).sum()
        return torch.autograd.grad(loss, (d, p, r))

    # Both ways of sampling the depth (one 4-channel grid_sample or two); the faster one is used.
    return {
        "inverse_warp/forward": [lambda: fwd(False), lambda: fwd(True)],
        "inverse_warp/forward+backward": [lambda: fwd_bwd(False), lambda: fwd_bwd(True)],
    }


# ----------------------------------------------------------------------------- NumPy splat


def numpy_forward_warp(image, depth, T, K):
    """Per-example NumPy z-buffer: project, ``np.minimum.at`` on depth, then on the source index
    among the depth winners (smallest index wins ties), gather the colours."""
    H, W, C = image.shape
    n = H * W
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    pts = np.stack([x, y, depth], -1).reshape(n, 3) @ T[:3, :3].T + T[:3, 3]
    z = pts[:, 2]
    zs = np.maximum(z, 1e-3)
    pu = np.round(K[0, 0] * pts[:, 0] / zs + K[0, 2])
    pv = np.round(K[1, 1] * pts[:, 1] / zs + K[1, 2])
    keep = (z > 1e-3) & (pu >= 0) & (pu <= W - 1) & (pv >= 0) & (pv <= H - 1)
    idx = (pv[keep] * W + pu[keep]).astype(np.int64)
    zk = z[keep]
    zbuf = np.full(n, np.inf, np.float32)
    np.minimum.at(zbuf, idx, zk)
    win = zk == zbuf[idx]
    src = np.full(n, n, np.int64)
    np.minimum.at(src, idx[win], np.flatnonzero(keep)[win])
    hit = src < n
    out = np.zeros((n, C), np.float32)
    out[hit] = image.reshape(n, C)[src[hit]]
    return out.reshape(H, W, C), np.where(hit, zbuf, 0).reshape(H, W), hit.reshape(H, W)


def numpy_fns(x):
    T = np.asarray(jax.vmap(pose_vec_to_mat)(jnp.asarray(x["pose_vec"])))
    return {
        "forward_warp": lambda: [
            numpy_forward_warp(x["image"][b], x["tgt_depth"][b], T[b], x["K"][b])
            for b in range(x["image"].shape[0])
        ]
    }


# ----------------------------------------------------------------------------- main

# Floats per pixel that a kernel must at least read and write (the bandwidth floor).
FLOATS_PER_PIXEL = {
    # in: image 3, target depth 1, reference depth 1; out: image 3, valid, z, sampled depth
    "inverse_warp/forward": 5 + 6,
    # in: the same 5 plus cotangents 3 + 1 + 1; out: gradients of both depths
    "inverse_warp/forward+backward": 10 + 2,
    # in: image 3, depth 1; out: image 3, depth, hit mask
    "forward_warp": 4 + 5,
}


def run(shapes, repeats: int, min_time_s: float, with_xla: bool = False) -> list[Row]:
    bandwidth = copy_bandwidth_gbs()
    print(f"# {machine()}; measured copy bandwidth {bandwidth:.1f} GB/s")
    rows = []
    for shape in shapes:
        H, W = shape
        x = make_inputs(BATCH, H, W)
        ours = hrjax_fns(x)
        if with_xla:  # the same kernels without hrjax.kernels: "<name>[xla]" rows
            ours.update({f"{k}[xla]": fn for k, fn in hrjax_fns(x, "xla").items()})
        refs = {**torch_fns(x), **numpy_fns(x)}
        refs.update({f"{k}[xla]": fn for k, fn in refs.items()})
        for name, fn in ours.items():
            ref = refs.get(name, [])
            candidates = ref if isinstance(ref, list) else [ref]
            t_ours, *t_refs = interleaved([fn, *candidates], warmup=3, repeats=repeats, min_time_s=min_time_s)
            ref_ms, ref_name = math.nan, ""
            if t_refs:  # the fastest of the reference's variants
                ref_ms = min(t.median_ms for t in t_refs)
                ref_name = "numpy minimum.at" if name.startswith("forward_warp") else "torch grid_sample"
            nbytes = FLOATS_PER_PIXEL[name.removesuffix("[xla]")] * F32 * BATCH * H * W
            row = Row(
                name=name, shape=f"{BATCH}x{H}x{W}", hrjax_ms=t_ours.median_ms,
                reference_ms=ref_ms, floor_ms=bandwidth_floor_ms(nbytes, bandwidth),
                reference=ref_name,
            )
            rows.append(row)
            print(f"  {row.name:30s} {row.shape:10s} hrjax {row.hrjax_ms:8.2f} ms   ref {ref_ms:8.2f} ms", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["256x832", "128x416"], help="HxW")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--min-time", type=float, default=1.0,
                        help="seconds of timed rounds per row (hrjax and its references together)")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    parser.add_argument("--xla", action="store_true",
                        help="also time the pure-JAX warps (implementation='xla', as on GPU/TPU)")
    args = parser.parse_args(argv)
    shapes = [tuple(int(s) for s in shape.lower().split("x")) for shape in args.shapes]
    rows = run(shapes, args.repeats, args.min_time, args.xla)
    return report(rows, args.json)


if __name__ == "__main__":
    raise SystemExit(main())

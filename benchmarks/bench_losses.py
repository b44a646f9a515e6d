"""The photometric error (L1 + 3x3 SSIM, design.md 2.2) at the objective's shapes, against PyTorch.

The objective evaluates it on batch x 8 warped images (2 directions x 4 scales, all at full
resolution) against the target images. Rows, hrjax against torch (Monodepth2's formulation:
``ReflectionPad2d(1)`` + ``AvgPool2d(3, 1)``, eager, when torch is installed):

* ``photometric_error/forward``: the (B, 8, H, W) error;
* ``photometric_error/forward+backward``: the error and the gradient of a linear function of it
  with respect to the warped images (the target is data);
* ``<name>[xla]``: hrjax's pure-JAX error (``implementation="xla"``, what GPU and TPU run).

The floor is the bytes that must move (both images read, the error or the gradient written)
over the measured copy bandwidth. Each hrjax row is timed interleaved with its torch reference
(``benchmarks.timing.interleaved``).

    python -m benchmarks.bench_losses [--shapes 128x416 256x832] [--json FILE]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from benchmarks.common import Row, bandwidth_floor_ms, copy_bandwidth_gbs, report
from benchmarks.timing import interleaved, machine
from hrjax import xla_options
from hrjax.losses import photometric_error

try:  # torch is optional
    import torch
    import torch.nn.functional as F
except ImportError:  # pragma: no cover - depends on the machine
    torch = None

BATCH, VIEWS, L1_WEIGHT = 4, 8, 0.15
F32 = 4


def hrjax_fns(warped, target, cotangent, implementation=None):
    def error(warped):
        return photometric_error(warped, target, L1_WEIGHT, implementation=implementation)

    forward = xla_options.jit(error)
    backward = xla_options.jit(lambda w: jax.vjp(error, w)[1](cotangent)[0])
    return {
        "photometric_error/forward": lambda: forward(warped),
        "photometric_error/forward+backward": lambda: (forward(warped), backward(warped)),
    }


def torch_fns(warped, target, cotangent):
    # NCHW, the target broadcast over the views as the objective does.
    n, v, h, w, c = warped.shape
    warped_t = torch.from_numpy(np.ascontiguousarray(warped.reshape(n * v, h, w, c).transpose(0, 3, 1, 2)))
    target_t = torch.from_numpy(np.ascontiguousarray(
        np.broadcast_to(target, warped.shape).reshape(n * v, h, w, c).transpose(0, 3, 1, 2)))
    cotangent_t = torch.from_numpy(np.ascontiguousarray(cotangent.reshape(n * v, h, w)))

    def error(x, y):
        x_p, y_p = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
        mu_x, mu_y = F.avg_pool2d(x_p, 3, 1), F.avg_pool2d(y_p, 3, 1)
        sigma_x = F.avg_pool2d(x_p * x_p, 3, 1) - mu_x * mu_x
        sigma_y = F.avg_pool2d(y_p * y_p, 3, 1) - mu_y * mu_y
        sigma_xy = F.avg_pool2d(x_p * y_p, 3, 1) - mu_x * mu_y
        c1, c2 = 0.01**2, 0.03**2
        ssim = ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / (
            (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2))
        structure = torch.clamp((1 - ssim) / 2, 0, 1).mean(1)
        return L1_WEIGHT * (x - y).abs().mean(1) + (1 - L1_WEIGHT) * structure

    def forward():
        with torch.no_grad():
            return error(warped_t, target_t)

    def forward_backward():
        x = warped_t.clone().requires_grad_(True)
        value = error(x, target_t)
        return torch.autograd.grad(value, x, cotangent_t)[0]

    return {"photometric_error/forward": forward, "photometric_error/forward+backward": forward_backward}


def run(shapes, repeats: int, min_time_s: float) -> list[Row]:
    bandwidth = copy_bandwidth_gbs()
    print(f"# {machine()}; measured copy bandwidth {bandwidth:.1f} GB/s")
    rows = []
    for h, w in shapes:
        rng = np.random.default_rng(0)
        warped = rng.random((BATCH, VIEWS, h, w, 3), np.float32)
        target = rng.random((BATCH, 1, h, w, 3), np.float32)
        cotangent = rng.standard_normal((BATCH, VIEWS, h, w)).astype(np.float32)
        args = [jax.device_put(x) for x in (warped, target, cotangent)]
        ours = hrjax_fns(*args)
        ours.update({f"{k}[xla]": fn for k, fn in hrjax_fns(*args, implementation="xla").items()})
        refs = torch_fns(warped, target, cotangent) if torch is not None else {}
        pixels = BATCH * VIEWS * h * w
        for name, fn in ours.items():
            base = name.removesuffix("[xla]")
            hrjax_t, ref_t = interleaved([fn, refs.get(base)], warmup=2, repeats=repeats, min_time_s=min_time_s)
            # forward: both images in, the error out; backward adds the gradient out
            floats = 3 + 3 + 1 + (4 if base.endswith("backward") else 0)
            row = Row(name=name, shape=f"{BATCH}x{VIEWS}x{h}x{w}",
                      hrjax_ms=hrjax_t.median_ms, reference_ms=ref_t.median_ms,
                      floor_ms=bandwidth_floor_ms(floats * F32 * pixels, bandwidth),
                      reference="torch eager" if base in refs else "")
            rows.append(row)
            print(f"  {row.name:40s} {row.shape:14s} hrjax {row.hrjax_ms:8.2f} ms   ref {row.reference_ms:8.2f} ms",
                  flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["128x416"], help="HxW")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--min-time", type=float, default=0.5,
                        help="seconds of timed rounds per row (hrjax and torch)")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    shapes = [tuple(int(s) for s in shape.lower().split("x")) for shape in args.shapes]
    return report(run(shapes, args.repeats, args.min_time), args.json)


if __name__ == "__main__":
    raise SystemExit(main())

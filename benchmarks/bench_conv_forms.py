"""Each convolution of the train step's networks in the forms hrjax can run it in on CPU:
lax's convolution (XLA's Eigen kernels) against ``patches_conv`` (patches times a matrix).

For each convolution of ``bench_convs.network_convs`` at the given size and network width, one
jitted function computes the value and both gradients (``jax.vjp``, as a train step does),
compiled with ``hrjax.xla_options``; the forms are timed interleaved, one call of each per
round, and the table gives their medians, patches / lax, and the form ``use_patches`` picks.
The totals weight each convolution by how often the networks use it.

    python benchmarks/bench_conv_forms.py [--height 64 --width 96 --net-width 1.0 --batch 4]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import numpy as np
from jax import lax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_convs import network_convs  # noqa: E402
from bench_networks import time_interleaved  # noqa: E402
from common import Row, machine_summary, report  # noqa: E402

from hrjax import xla_options  # noqa: E402
from hrjax.models.layers import patches_conv, use_patches  # noqa: E402


def _lax(x, w, strides, padding):
    return lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))


def value_and_grads(conv, strides, padding):
    """Jitted (x, w, dy) -> (y, dx, dw) of ``conv``."""
    def run(x, w, dy):
        y, vjp = jax.vjp(lambda x, w: conv(x, w, strides, padding), x, w)
        return (y, *vjp(dy))

    return xla_options.jit(run)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=96)
    parser.add_argument("--net-width", type=float, default=1.0, help="the networks' width factor")
    parser.add_argument("--batch", type=int, default=4, help="train batch B (the networks see 2B)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    print(machine_summary(), f"| {args.height}x{args.width}, width {args.net_width}, batch {args.batch}")
    rng = np.random.default_rng(0)
    rows, total = [], {"lax": 0.0, "patches": 0.0, "picked": 0.0}
    print(f"{'convolution':26s} {'n':>2s} {'input':>20s} {'Co':>4s} {'k':>2s} {'s':>2s} | "
          f"{'lax ms':>8s} {'patches':>8s} {'ratio':>6s} picked")
    for name, count, shape, cout, k, stride, pad in network_convs(args.batch, args.height, args.width,
                                                                 args.net_width):
        strides, padding = (stride, stride), ((pad, pad), (pad, pad))
        x = rng.standard_normal(shape, np.float32)
        w = rng.standard_normal((k, k, shape[-1], cout), np.float32) * 0.1
        dy = rng.standard_normal(_lax(x, w, strides, padding).shape).astype(np.float32)
        forms = [value_and_grads(conv, strides, padding) for conv in (_lax, patches_conv)]
        ms = time_interleaved([lambda f=f: f(x, w, dy) for f in forms], warmup=2, repeats=args.repeats)
        picked = use_patches(shape, w.shape, strides, padding)
        total["lax"] += count * ms[0]
        total["patches"] += count * ms[1]
        total["picked"] += count * ms[int(picked)]
        shape_text = "x".join(map(str, shape)) + f"->{cout} k{k} s{stride}"
        rows.append(Row(f"conv_forms/{name}", shape_text, ms[1], ms[0], reference="lax",
                        extra={"picked": "patches" if picked else "lax", "count": count}))
        print(f"{name:26s} {count:2d} {str(shape):>20s} {cout:4d} {k:2d} {stride:2d} | {ms[0]:8.2f} "
              f"{ms[1]:8.2f} {ms[1] / ms[0]:6.2f} {'patches' if picked else 'lax'}", flush=True)
    print(f"\ntotals (ms, weighted by use): lax {total['lax']:.0f}, patches {total['patches']:.0f}, "
          f"as picked {total['picked']:.0f}")
    rows.append(Row("conv_forms/total/patches", f"{args.height}x{args.width} w{args.net_width}",
                    total["patches"], total["lax"], reference="lax"))
    rows.append(Row("conv_forms/total/picked", f"{args.height}x{args.width} w{args.net_width}",
                    total["picked"], total["lax"], reference="lax"))
    return report(rows, args.json, shown=rows[-2:])


if __name__ == "__main__":
    sys.exit(main())

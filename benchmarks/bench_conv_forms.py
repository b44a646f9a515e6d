"""Each convolution of the train step's networks in the forms hrjax can run it in on CPU:
lax's convolution (XLA's Eigen kernels) against ``patches_conv`` (patches times a matrix) and,
with ``--ynn``, lax's convolution in XLA's YNNPACK fusion (XLA's default, which hrjax turns off).

For each convolution of ``bench_convs.network_convs`` at the given size and network width, one
jitted function computes the value and both gradients (``jax.vjp``, as a train step does),
compiled with ``hrjax.xla_options``; the forms are timed interleaved, one call of each per
round (``benchmarks.timing.interleaved``), and the table gives their medians, patches / lax,
and the form ``use_patches`` picks. The totals weight each convolution by how often the
networks use it.

    python -m benchmarks.bench_conv_forms [--height 64 --width 96 --net-width 1.0 --batch 4] [--ynn] [--taps]
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks.bench_convs import network_convs
from benchmarks.common import Row, report
from benchmarks.timing import interleaved, machine
from hrjax import xla_options
from hrjax.models.layers import patches_conv, use_patches


def _lax(x, w, strides, padding):
    return lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))


# hrjax's options with the convolutions in XLA's YNNPACK fusion too (XLA's default for them).
YNN_CONVS = {xla_options.YNN_FUSION_OPTION:
             xla_options.CPU_YNN_FUSION_TYPES + ",LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"}


def taps_conv(x, w, strides, padding):
    """A candidate: the sum over the kernel's taps of a strided window of the padded input times
    that tap's (C, O) matrix (no patches array; kh kw products with C-long sums)."""
    (sh, sw), ((top, bottom), (left, right)) = strides, padding
    kh, kw = w.shape[:2]
    x = jnp.pad(x, ((0, 0), (top, bottom), (left, right), (0, 0)))
    out_h, out_w = (x.shape[1] - kh) // sh + 1, (x.shape[2] - kw) // sw + 1
    y = 0.0
    for i in range(kh):
        for j in range(kw):
            window = x[:, i:i + (out_h - 1) * sh + 1:sh, j:j + (out_w - 1) * sw + 1:sw]
            y = y + lax.dot_general(window, w[i, j], (((3,), (0,)), ((), ())))
    return y


def value_and_grads(conv, strides, padding, options=None):
    """Jitted (x, w, dy) -> (y, dx, dw) of ``conv``, with hrjax's compiler options unless given."""
    def run(x, w, dy):
        y, vjp = jax.vjp(lambda x, w: conv(x, w, strides, padding), x, w)
        return (y, *vjp(dy))

    return xla_options.jit(run) if options is None else jax.jit(run, compiler_options=options)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=96)
    parser.add_argument("--net-width", type=float, default=1.0, help="the networks' width factor")
    parser.add_argument("--batch", type=int, default=4, help="train batch B (the networks see 2B)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--ynn", action="store_true",
                        help="a third form: lax's convolution compiled into XLA's YNNPACK fusion")
    parser.add_argument("--taps", action="store_true", help="a fourth form: taps_conv")
    parser.add_argument("--only", help="only the convolutions whose name contains this")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    print(machine(), f"| {args.height}x{args.width}, width {args.net_width}, batch {args.batch}")
    rng = np.random.default_rng(0)
    rows, total = [], {"lax": 0.0, "patches": 0.0, "picked": 0.0, "ynn": 0.0, "taps": 0.0}
    print(f"{'convolution':26s} {'n':>2s} {'input':>20s} {'Co':>4s} {'k':>2s} {'s':>2s} | "
          f"{'lax ms':>8s} {'patches':>8s} {'ratio':>6s} {'ynn':>8s} {'ratio':>6s} {'taps':>8s} {'ratio':>6s} picked")
    for name, count, shape, cout, k, stride, pad in network_convs(args.batch, args.height, args.width,
                                                                 args.net_width):
        if args.only and args.only not in name:
            continue
        strides, padding = (stride, stride), ((pad, pad), (pad, pad))
        x = rng.standard_normal(shape, np.float32)
        w = rng.standard_normal((k, k, shape[-1], cout), np.float32) * 0.1
        dy = rng.standard_normal(_lax(x, w, strides, padding).shape).astype(np.float32)
        forms = [value_and_grads(conv, strides, padding) for conv in (_lax, patches_conv)]
        if args.ynn:
            forms.append(value_and_grads(_lax, strides, padding, YNN_CONVS))
        if args.taps:
            forms.append(value_and_grads(taps_conv, strides, padding))
        ms = [t.median_ms for t in interleaved([lambda f=f: f(x, w, dy) for f in forms], warmup=2,
                                               repeats=args.repeats)]
        picked = use_patches(shape, w.shape, strides, padding)
        total["lax"] += count * ms[0]
        total["patches"] += count * ms[1]
        total["picked"] += count * ms[int(picked)]
        ynn = ms[2] if args.ynn else float("nan")
        taps = ms[-1] if args.taps else float("nan")
        total["ynn"] += count * ynn
        total["taps"] += count * taps
        shape_text = "x".join(map(str, shape)) + f"->{cout} k{k} s{stride}"
        rows.append(Row(f"conv_forms/{name}", shape_text, ms[1], ms[0], reference="lax",
                        extra={"picked": "patches" if picked else "lax", "count": count, "ynn_ms": ynn,
                                                                       "taps_ms": taps}))
        print(f"{name:26s} {count:2d} {str(shape):>20s} {cout:4d} {k:2d} {stride:2d} | {ms[0]:8.2f} "
              f"{ms[1]:8.2f} {ms[1] / ms[0]:6.2f} {ynn:8.2f} {ynn / ms[0]:6.2f} {taps:8.2f} {taps / ms[0]:6.2f} "
              f"{'patches' if picked else 'lax'}", flush=True)
    print(f"\ntotals (ms, weighted by use): lax {total['lax']:.0f}, patches {total['patches']:.0f}, "
          f"as picked {total['picked']:.0f}, lax in YNNPACK {total['ynn']:.0f}, taps {total['taps']:.0f}")
    rows.append(Row("conv_forms/total/patches", f"{args.height}x{args.width} w{args.net_width}",
                    total["patches"], total["lax"], reference="lax"))
    rows.append(Row("conv_forms/total/picked", f"{args.height}x{args.width} w{args.net_width}",
                    total["picked"], total["lax"], reference="lax"))
    return report(rows, args.json, shown=rows[-2:])


if __name__ == "__main__":
    sys.exit(main())

"""Every convolution of the paper's networks, one by one: forward, input gradient, kernel gradient.

For each convolution of the DepthNet (ResNet18 encoder + Monodepth2 decoder on the 2B images)
and of one PoseNet (encoder on the 2B 6-channel pairs + pose decoder) at the train step's
shapes, the three parts are timed separately with

* hrjax: ``lax.conv_general_dilated`` jitted with ``hrjax.xla_options`` (convolutions on XLA's
  Eigen kernels),
* xla-default: the same jitted without options (convolutions in XLA's YNNPACK fusion),
* torch: ``F.conv2d`` and ``torch.nn.grad.conv2d_input`` / ``conv2d_weight`` when installed.

Rows ``convs/<layer>/<part>`` have hrjax against torch; rows ``convs/ynn/<layer>/<part>`` the
XLA default against torch. Per convolution and part, the three are timed interleaved
(``benchmarks.timing.interleaved``). The totals weight each convolution by how often the
networks use it. The stem's input gradient is never needed in training (its input is the image)
but is listed.

    python -m benchmarks.bench_convs [--height 128 --width 416 --batch 4] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks.common import Row, report
from benchmarks.timing import interleaved, machine
from hrjax import xla_options

try:  # torch is optional
    import torch
    import torch.nn.functional as F
except ImportError:  # pragma: no cover - depends on the machine
    torch = None

ENCODER_CHANNELS = (64, 64, 128, 256, 512)
DECODER_CHANNELS = (16, 32, 64, 128, 256)


def _scaled(channels, width: float) -> tuple[int, ...]:
    return tuple(max(1, round(c * width)) for c in channels)


def encoder_convs(prefix: str, n: int, h: int, w: int, cin: int, width: float = 1.0) -> list[tuple]:
    """(name, count, (N, H, W, Cin), Cout, k, stride, pad) of torchvision's ResNet18 (channels
    times ``width``)."""
    enc = _scaled(ENCODER_CHANNELS, width)
    convs = [(f"{prefix}.conv1", 1, (n, h, w, cin), enc[0], 7, 2, 3)]
    h, w, c = h // 4, w // 4, enc[0]
    convs.append((f"{prefix}.layer1", 4, (n, h, w, c), enc[1], 3, 1, 1))
    for i, cout in enumerate(enc[2:]):
        convs.append((f"{prefix}.layer{i + 2}.stride2", 1, (n, h, w, c), cout, 3, 2, 1))
        convs.append((f"{prefix}.layer{i + 2}.downsample", 1, (n, h, w, c), cout, 1, 2, 0))
        h, w, c = h // 2, w // 2, cout
        convs.append((f"{prefix}.layer{i + 2}", 3, (n, h, w, c), cout, 3, 1, 1))
    return convs


def network_convs(batch: int, height: int, width: int, net_width: float = 1.0) -> list[tuple]:
    """All convolutions of a train step with one PoseNet (both directions: 2B examples), the
    networks' channels times ``net_width``."""
    n = 2 * batch
    enc, dec = _scaled(ENCODER_CHANNELS, net_width), _scaled(DECODER_CHANNELS, net_width)
    convs = encoder_convs("depth.encoder", n, height, width, 3, net_width)
    for i in range(4, -1, -1):  # Monodepth2's decoder; its reflect-padded 3x3s timed with zero padding
        h, w = height >> (i + 1), width >> (i + 1)
        cin = enc[4] if i == 4 else dec[i + 1]
        convs.append((f"depth.upconv{i}_0", 1, (n, h, w, cin), dec[i], 3, 1, 1))
        skip = enc[i - 1] if i > 0 else 0
        convs.append((f"depth.upconv{i}_1", 1, (n, 2 * h, 2 * w, dec[i] + skip), dec[i], 3, 1, 1))
        if i < 4:
            convs.append((f"depth.dispconv{i}", 1, (n, 2 * h, 2 * w, dec[i]), 1, 3, 1, 1))
    convs += encoder_convs("pose.encoder", n, height, width, 6, net_width)
    h, w = height // 32, width // 32
    pose = max(1, round(256 * net_width))
    convs += [
        ("pose.squeeze", 1, (n, h, w, enc[4]), pose, 1, 1, 0),
        ("pose.pose0_1", 2, (n, h, w, pose), pose, 3, 1, 1),
        ("pose.pose2", 1, (n, h, w, pose), 6, 1, 1, 0),
    ]
    return convs


def _conv(x, w, stride, pad):
    return lax.conv_general_dilated(
        x, w, (stride, stride), [(pad, pad), (pad, pad)], dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


PARTS = ("fwd", "dx", "dw")


def jax_parts(x, w, dy, stride, pad, options) -> dict:
    """{part: callable} of the forward, input gradient and kernel gradient, jitted with ``options``."""
    jit = lambda f: jax.jit(f, compiler_options=options or None)  # noqa: E731
    fwd = jit(lambda x, w: _conv(x, w, stride, pad))
    dx = jit(lambda x, w, dy: jax.vjp(lambda x: _conv(x, w, stride, pad), x)[1](dy)[0])
    dw = jit(lambda x, w, dy: jax.vjp(lambda w: _conv(x, w, stride, pad), w)[1](dy)[0])
    return {"fwd": lambda: fwd(x, w), "dx": lambda: dx(x, w, dy), "dw": lambda: dw(x, w, dy)}


def torch_parts(x, w, dy, stride, pad) -> dict:
    """{part: callable} of torch's ``F.conv2d`` and its two gradients; {part: None} without torch."""
    if torch is None:
        return dict.fromkeys(PARTS)
    xt = torch.from_numpy(np.asarray(x).transpose(0, 3, 1, 2).copy())
    wt = torch.from_numpy(np.asarray(w).transpose(3, 2, 0, 1).copy())
    dyt = torch.from_numpy(np.asarray(dy).transpose(0, 3, 1, 2).copy())

    def fwd():
        with torch.no_grad():
            return F.conv2d(xt, wt, stride=stride, padding=pad)

    return {
        "fwd": fwd,
        "dx": lambda: torch.nn.grad.conv2d_input(xt.shape, wt, dyt, stride=stride, padding=pad),
        "dw": lambda: torch.nn.grad.conv2d_weight(xt, wt.shape, dyt, stride=stride, padding=pad),
    }


def time_parts(*columns: dict | None) -> list[dict[str, float]]:
    """Median ms of each part of each column ({part: callable or None}), the columns of one part
    timed interleaved; a None column (or part) gives NaN."""
    out = [{} for _ in columns]
    for part in PARTS:
        timings = interleaved([c[part] if c is not None else None for c in columns], warmup=2, repeats=5)
        for column, timing in zip(out, timings):
            column[part] = timing.median_ms
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--batch", type=int, default=4, help="train batch B (the networks see 2B)")
    parser.add_argument("--no-default", action="store_true", help="skip the XLA-default (YNNPACK) column")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    options = xla_options.compiler_options()
    print(machine(), f"| hrjax compiler options {options}")
    rng = np.random.default_rng(0)
    rows, totals = [], {}
    print(f"{'convolution':26s} {'n':>2s} {'input':>20s} {'Co':>4s} {'k':>2s} {'s':>2s} | part:"
          "  hrjax  xla-default  torch (ms)")
    for name, count, shape, cout, k, stride, pad in network_convs(args.batch, args.height, args.width):
        x = jnp.asarray(rng.standard_normal(shape, np.float32))
        w = jnp.asarray(rng.standard_normal((k, k, shape[-1], cout), np.float32) * 0.1)
        dy = jnp.asarray(rng.standard_normal(_conv(x, w, stride, pad).shape, np.float32))
        ours, default, ref = time_parts(jax_parts(x, w, dy, stride, pad, options),
                                        None if args.no_default else jax_parts(x, w, dy, stride, pad, {}),
                                        torch_parts(x, w, dy, stride, pad))
        if args.no_default:
            default = ours
        shape_text = "x".join(map(str, shape)) + f"->{cout} k{k} s{stride}"
        for part in ("fwd", "dx", "dw"):
            rows.append(Row(f"convs/{name}/{part}", shape_text, ours[part], ref[part], reference="torch"))
            if not args.no_default:
                rows.append(Row(f"convs/ynn/{name}/{part}", shape_text, default[part], ref[part], reference="torch"))
            for column, value in (("hrjax", ours[part]), ("xla-default", default[part]), ("torch", ref[part])):
                key = (column, part)
                totals[key] = totals.get(key, 0.0) + count * value
        print(f"{name:26s} {count:2d} {str(shape):>20s} {cout:4d} {k:2d} {stride:2d} | " + "  ".join(
            f"{p} {ours[p]:6.1f} {default[p]:6.1f} {ref[p]:6.1f}" for p in ("fwd", "dx", "dw")), flush=True)
    print("\ntotals over the networks' convolutions (ms, weighted by use):")
    for column in ("hrjax", "xla-default", "torch"):
        parts = [totals[(column, p)] for p in PARTS]
        print(f"  {column:12s} fwd {parts[0]:7.0f}  dx {parts[1]:7.0f}  dw {parts[2]:7.0f}  all {sum(parts):7.0f}")
    shape = f"2x{args.batch}x{args.height}x{args.width}"
    for column in ("hrjax", "xla-default"):
        for part in ("fwd", "dx", "dw"):
            rows.append(Row(f"convs/total/{column}/{part}", shape, totals[(column, part)], totals[("torch", part)],
                            reference="torch"))
    return report(rows, args.json, shown=[r for r in rows if r.name.startswith("convs/total/")])


if __name__ == "__main__":
    sys.exit(main())

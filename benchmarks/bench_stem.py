"""The encoders' stem with and without its space-to-depth input gradient, in one process.

The 7x7 stride-2 stem's input gradient is needed wherever a PoseNet's input carries a gradient:
every PoseNet after the first takes a view warped with the earlier levels' pose and the depth.
``hrjax.models.layers.stem_conv_general_dilated`` computes it as the gradient of a stride-1
convolution on 2x2 pixel blocks; the direct form is a convolution of a zero-dilated cotangent.

Rows, each timed interleaved against the direct form in the same process (ratio = with the
lever / without):

* ``stem/input_grad``: the input gradient alone, (2B, H, W, 6) pairs -> 64 channels, jitted as
  hrjax jits (``hrjax.xla_options``), beside torch's ``conv2d_input`` when torch is installed;
* ``stem/step/<row>``: the whole train step (``benchmarks.train_steps.HrjaxStep``) built twice,
  once with the encoders' stems on ``lax.conv_general_dilated``.

Timed with ``benchmarks.timing.interleaved``.

    python -m benchmarks.bench_stem [--rows M1 M2 M2+aug] [--shape 128x416] [--repeats 5] [--json FILE]
"""

from __future__ import annotations

import argparse
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Row, report
from benchmarks.timing import interleaved, machine
from benchmarks.train_steps import BATCH, HrjaxStep
from hrjax import xla_options
from hrjax.models import layers

try:  # torch is optional
    import torch
except ImportError:  # pragma: no cover - depends on the machine
    torch = None

PADDING = ((3, 3), (3, 3))


def input_grad_row(height: int, width: int, repeats: int) -> Row:
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2 * BATCH, height, width, 6)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((7, 7, 6, 64)) * 0.05, jnp.float32)
    cotangent = jnp.asarray(rng.standard_normal((2 * BATCH, height // 2, width // 2, 64)), jnp.float32)

    def input_grad(conv):
        return xla_options.jit(lambda x, k, g: jax.vjp(lambda x: conv(x, k, PADDING), x)[1](g)[0])

    def direct_conv(x, kernel, padding):
        return jax.lax.conv_general_dilated(x, kernel, (2, 2), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

    blocks, direct = input_grad(layers.space_to_depth_conv), input_grad(direct_conv)
    np.testing.assert_allclose(blocks(x, kernel, cotangent), direct(x, kernel, cotangent), rtol=1e-4, atol=1e-3)
    fns = [lambda: blocks(x, kernel, cotangent), lambda: direct(x, kernel, cotangent)]
    if torch is not None:
        weight = torch.from_numpy(np.asarray(kernel).transpose(3, 2, 0, 1).copy())
        grad_out = torch.from_numpy(np.asarray(cotangent).transpose(0, 3, 1, 2).copy())
        shape = (2 * BATCH, 6, height, width)
        fns.append(lambda: torch.nn.grad.conv2d_input(shape, weight, grad_out, stride=2, padding=3))
    times = [t.median_ms for t in interleaved(fns, warmup=2, repeats=3 * repeats)]
    torch_ms = times[2] if torch is not None else float("nan")
    print(f"stem input gradient {2 * BATCH}x{height}x{width}x6 -> 64: space-to-depth {times[0]:.1f} ms, "
          f"direct {times[1]:.1f} ms, torch conv2d_input {torch_ms:.1f} ms")
    return Row("stem/input_grad", f"{2 * BATCH}x{height}x{width}x6", times[0], times[1],
               reference="direct (lax)", extra={"torch_ms": torch_ms})


def step_row(spec: str, height: int, width: int, repeats: int) -> Row:
    num_pose_nets, augment = int(spec[1]), spec.endswith("+aug")
    with_lever = HrjaxStep(num_pose_nets, augment, height, width)
    with mock.patch("hrjax.models.resnet.stem_conv_general_dilated", jax.lax.conv_general_dilated):
        without = HrjaxStep(num_pose_nets, augment, height, width)
    ms_with, ms_without = (t.median_ms for t in interleaved([with_lever, without], warmup=1, repeats=repeats))
    return Row(f"stem/step/{spec}", f"{BATCH}x{height}x{width}", ms_with, ms_without,
               reference="stems on lax")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="+", default=["M1", "M2", "M2+aug"], choices=("M1", "M2", "M3", "M2+aug", "M3+aug"))
    parser.add_argument("--shape", default="128x416", help="HxW")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.shape.split("x"))
    print(machine())
    rows = [input_grad_row(height, width, args.repeats)]
    for spec in args.rows:
        rows.append(step_row(spec, height, width, args.repeats))
    return report(rows, args.json)


if __name__ == "__main__":
    raise SystemExit(main())

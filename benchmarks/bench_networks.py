"""Benchmark the networks: ResNet18 encoder, DepthNet and PoseNet forward+backward against PyTorch.

The PyTorch side is ``benchmarks/torch_reference.py`` (hand-written equivalents, NCHW, eager),
run when torch is installed. Both sides run in training mode (BatchNorm batch statistics) and
differentiate a fixed linear functional of every output with respect to all parameters; the
input is data.
hrjax and the reference are timed interleaved (one call of each per round), so the load of a
shared machine hits both alike (``benchmarks.timing.interleaved``); medians after warm-up,
compile time reported separately.

    python -m benchmarks.bench_networks [--shapes 128x416 256x832] [--batch 4] [--quick] [--json FILE]

Each row also reports FLOPs and bytes from XLA's cost analysis (convolutions counted again from
the graph's shapes) and the achieved FLOP/s as a fraction of this machine's jitted matmul rate.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from benchmarks.common import (
    Row,
    compiled_cost,
    count_conv_flops,
    format_table,
    jax_copy_bandwidth_gbs,
    load_average,
    matmul_gflops,
    report,
)
from benchmarks.timing import interleaved, machine, once
from hrjax import xla_options
from hrjax.models import DepthNet, PoseNet, ResNet18Encoder, count_params

try:  # torch is optional: without it only the hrjax columns are filled
    import torch

    from benchmarks import torch_reference
except ImportError:  # pragma: no cover - depends on the machine
    torch = None
    torch_reference = None


def _functional(outputs) -> jax.Array:
    """A fixed linear functional of the outputs (each weighted by 1/sqrt(size))."""
    outs = outputs if isinstance(outputs, (tuple, list)) else (outputs,)
    return sum(jnp.sum(o) * (1.0 / math.sqrt(o.size)) for o in outs)


def jax_forward_backward(net: nnx.Module, *inputs: jax.Array) -> Callable[[], object]:
    """Jitted as hrjax jits (``hrjax.xla_options``): training-mode forward, gradient of ``_functional``
    w.r.t. all Params."""
    net.train()
    graphdef, params, rest = nnx.split(net, nnx.Param, ...)

    def loss(params, rest, *inputs):
        model = nnx.merge(graphdef, params, rest, copy=True)
        return _functional(model(*inputs)), nnx.state(model, nnx.BatchStat)

    grad_fn = xla_options.jit(jax.grad(loss, has_aux=True))
    return _with_cost(lambda: grad_fn(params, rest, *inputs), grad_fn, params, rest, *inputs)


def jax_forward(net: nnx.Module, *inputs: jax.Array) -> Callable[[], object]:
    """A jitted closure: evaluation-mode forward (running statistics)."""
    net.eval()
    graphdef, state = nnx.split(net)
    apply = xla_options.jit(lambda state, *inputs: nnx.merge(graphdef, state)(*inputs))
    return _with_cost(lambda: apply(state, *inputs), apply, state, *inputs)


def _with_cost(run: Callable[[], object], jitted, *args) -> Callable[[], object]:
    """``run`` with ``run.cost()``: (FLOPs, bytes) of ``jitted(*args)`` from XLA's cost analysis and
    ``run.conv_flops()``: its convolutions' FLOPs counted from the traced graph."""
    run.cost = lambda: compiled_cost(jitted.lower(*args).compile())
    run.conv_flops = lambda: count_conv_flops(jitted.trace(*args).jaxpr.jaxpr)
    return run


def torch_forward(net, *inputs):
    net.eval()

    def run():
        with torch.no_grad():
            return net(*inputs)

    return run


NETWORKS = {
    # name: (hrjax constructor, torch constructor, number of image inputs, channels per input)
    "encoder": (lambda: ResNet18Encoder(3, rngs=nnx.Rngs(0)), lambda: torch_reference.ResNet18Encoder(3), 1),
    "depth_net": (lambda: DepthNet(rngs=nnx.Rngs(0)), lambda: torch_reference.DepthNet(), 1),
    "pose_net": (lambda: PoseNet(rngs=nnx.Rngs(0)), lambda: torch_reference.PoseNet(), 2),
}


def bench_network(name: str, batch: int, height: int, width: int, args, peaks=None) -> list[Row]:
    make_jax, make_torch, num_inputs = NETWORKS[name]
    rng = np.random.default_rng(0)
    images = [rng.uniform(0, 1, (batch, height, width, 3)).astype(np.float32) for _ in range(num_inputs)]
    shape = f"{batch}x{height}x{width}"
    net = make_jax()
    jax_inputs = [jnp.asarray(x) for x in images]
    fb = jax_forward_backward(net, *jax_inputs)
    _, compile_fb = once(fb)
    fwd = jax_forward(nnx.clone(net), *jax_inputs)
    jax.block_until_ready(fwd())
    torch_fb = torch_fwd = None
    if torch is not None:
        tnet = make_torch()
        t_inputs = [torch.from_numpy(x.transpose(0, 3, 1, 2).copy()) for x in images]
        if args.channels_last:
            tnet = tnet.to(memory_format=torch.channels_last)
            t_inputs = [x.contiguous(memory_format=torch.channels_last) for x in t_inputs]
        tnet.train()
        torch_fb = torch_reference.forward_backward(tnet, *t_inputs)
        torch_fwd = torch_forward(make_torch(), *t_inputs)
    load = load_average()
    # At most 10 x --repeats rounds however short the calls, as --min-time allows.
    j_fb, t_fb = (t.median_ms for t in interleaved([fb, torch_fb], warmup=2, repeats=args.repeats,
                                                    min_time_s=args.min_time, max_rounds=10 * args.repeats))
    j_fwd, t_fwd = (t.median_ms for t in interleaved([fwd, torch_fwd], warmup=2, repeats=args.repeats,
                                                      min_time_s=args.min_time / 2, max_rounds=10 * args.repeats))
    params = count_params(net)
    note = f"load {load}, compile {compile_fb:.1f} s, {params / 1e6:.2f} M params"
    rows = []
    for kind, fn, ms, ref_ms in (("fwd+bwd", fb, j_fb, t_fb), ("fwd", fwd, j_fwd, t_fwd)):
        flops, nbytes = fn.cost()
        extra = {"gflop": flops / 1e9, "gbytes": nbytes / 1e9, "conv_gflop_counted": fn.conv_flops() / 1e9}
        if peaks is not None:
            achieved = flops / (ms * 1e6)
            extra.update(achieved_gflops=achieved, fraction_of_matmul=achieved / peaks[0],
                         compute_floor_ms=flops / (peaks[0] * 1e6), memory_floor_ms=nbytes / (peaks[1] * 1e6))
            note += (f"; {kind}: {flops / 1e9:.1f} GFLOP (convolutions counted: {extra['conv_gflop_counted']:.1f}), "
                     f"{nbytes / 1e9:.2f} GB, {achieved:.0f} GFLOP/s = {achieved / peaks[0]:.0%} of the matmul rate")
        rows.append(Row(f"networks/{name}/{kind}", shape, ms, ref_ms, reference="torch eager" if torch else "",
                        extra=extra))
    return rows, note


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["128x416", "256x832"], help="HxW")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--networks", nargs="+", default=list(NETWORKS), choices=list(NETWORKS))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--min-time", type=float, default=5.0, help="seconds of timed rounds per entry")
    parser.add_argument("--quick", action="store_true", help="128x416 only, few repeats")
    parser.add_argument("--channels-last", action="store_true", help="torch in channels_last memory format")
    parser.add_argument("--torch-threads", type=int, default=0,
                        help="torch.set_num_threads (0: torch's default); for a 1-core comparison that a "
                        "loaded machine disturbs less, run under `taskset -c 0` with --torch-threads 1")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    if torch is not None and args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    if args.quick:
        args.shapes, args.repeats, args.min_time = ["128x416"], 4, 0.0
    print(machine(), f"| torch {torch.__version__ if torch else 'not installed'}"
          f" ({torch.get_num_threads() if torch else 0} threads)")
    peaks = (matmul_gflops(), jax_copy_bandwidth_gbs())
    print(f"this machine: {peaks[0]:.0f} GFLOP/s on a 2048x2048 float32 matmul, {peaks[1]:.1f} GB/s copy bandwidth")
    rows, notes = [], []
    for shape in args.shapes:
        height, width = (int(v) for v in shape.split("x"))
        for name in args.networks:
            new_rows, note = bench_network(name, args.batch, height, width, args, peaks)
            rows += new_rows
            notes.append(f"{name} {shape}: {note}")
            print(format_table(new_rows), flush=True)
    return report(rows, args.json, notes=notes)


if __name__ == "__main__":
    sys.exit(main())

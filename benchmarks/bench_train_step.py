"""Benchmark the hrjax train step against a PyTorch eager step of the same networks and loss.

hrjax: ``hrjax.train.step.make_train_step`` with the paper's config (DepthNet ResNet18 + M
PoseNets, Adam), wrapped by ``make_global_step`` on a one-device mesh with the state donated,
as the train loop runs it. Reference: ``benchmarks.torch_reference.TrainStep`` (same
architecture, both directions, M levels, 4 scales, L1 + SSIM through the inverse warp, geometric
consistency, smoothness, Adam), when torch is installed. The +aug rows add the 6-DoF pose augmentation
(forward warp, hole filling, supervised pose loss), which has no torch counterpart: their
reference column is empty.

Timing: hrjax and torch steps interleaved (``benchmarks.timing.interleaved``, one of each per
round; ``--separate``: each framework in its own block), medians after warm-up, the first hrjax
call (compile + run) reported separately. Peak memory (``--memory``): the high-water mark of
resident memory (VmHWM) of a fresh subprocess per configuration and framework that imports only
that framework (``benchmarks.peak_memory_worker``; 3 steps); not ``ru_maxrss``, which Linux
carries over from the parent at fork and exec. Batch 4, random images. The compiler's freed heap is returned after
compiling, before the first step (``xla_options.release_host_heap``), as the train loop does;
the memory worker also sets ``xla_options.map_large_allocations`` as the loop does, but the
timed rows do not, since that setting would apply to the torch step in the same process too.

    python -m benchmarks.bench_train_step [--quick] [--memory] [--scaling] [--json FILE]

Rows by name have their own config and size, whatever ``--shapes`` says: ``demo`` is the demo's
step (``cpu_tiny``: quarter-width networks, 64x192, M = 2 + augmentation), ``M1@64x96`` and
``M1@128x416`` the paper's networks with one PoseNet at those sizes. A ``/no_patches`` suffix
traces the step with ``HRJAX_CONV_PATCHES=0`` (no convolution as patches times a matrix);
``--compare VARIANT`` (``no_patches``, ``no_kernels``) times each row against that variant of
itself instead of torch,
both steps built in this process and interleaved, so the ratio is the lever's payoff. The
small-scale summary at the end gives the demo's GFLOP/s against the paper networks' at 128x416
and the paper networks' time at 64x96 against 128x416, where those rows ran.

Each row also reports the step's FLOPs and bytes (XLA's cost analysis of the compiled step; the
convolutions' FLOPs counted again from the traced graph's shapes as a cross-check), the achieved
FLOP/s as a fraction of this machine's jitted matmul rate, and the compute and memory floors
from that rate and the copy bandwidth, both measured at the start of the run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys

from benchmarks.common import (
    REPO_ROOT,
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
from benchmarks.train_steps import BATCH, CONFIG, EXTRA_OVERRIDES_ENV, HrjaxStep, TorchStep
from hrjax import xla_options
from hrjax.kernels import ENV_SWITCH
from hrjax.models.layers import CONV_PATCHES_ENV

try:  # torch is optional
    import torch
except ImportError:  # pragma: no cover - depends on the machine
    torch = None


def row_name(num_pose_nets: int, augment: bool) -> str:
    return f"train_step/M{num_pose_nets}" + ("+aug" if augment else "")


# name: (config, M, augmentation, height, width)
NAMED_ROWS = {
    "demo": ("cpu_tiny", 2, True, 64, 192),  # the full method at the demo's scale (issue 30's targets)
    "demo_default": ("cpu_demo", 2, False, 64, 192),  # what `hrjax demo` trains since the augmentation study
    "M1@64x96": (CONFIG, 1, False, 64, 96),
    "M1@128x416": (CONFIG, 1, False, 128, 416),
}
# variant suffix: (environment switch, value), read when the step is traced
VARIANTS = {"no_kernels": {ENV_SWITCH: "0"}, "no_patches": {CONV_PATCHES_ENV: "0"}}


@contextlib.contextmanager
def _env(settings: dict[str, str]):
    """The environment variables set for the steps traced inside (the switches are read at trace time)."""
    old = {name: os.environ.get(name) for name in settings}
    os.environ.update(settings)
    try:
        yield
    finally:
        for name, value in old.items():
            if value is None:
                os.environ.pop(name)
            else:
                os.environ[name] = value


def _switches(kernels: bool, variant: str | None) -> dict[str, str]:
    settings = {ENV_SWITCH: "1" if kernels else "0"}
    if variant:
        settings.update(VARIANTS[variant])
    return settings


def build_step(num_pose_nets: int, augment: bool, height: int, width: int, config: str, settings: dict[str, str]):
    """(HrjaxStep, compiled, seconds to compile and run the first step, conv FLOPs counted) with the
    switches ``settings`` set while it is traced and compiled."""
    with _env(settings):
        hr = HrjaxStep(num_pose_nets, augment, height, width, config=config)

        def first_call():
            compiled = hr.step.lower(hr.state, hr.batch).compile()  # the calls reuse it
            xla_options.release_host_heap()  # as the train loop does before its first step
            return compiled, hr()

        (compiled, _), first_s = once(first_call)
        conv_flops = count_conv_flops(hr.step.trace(hr.state, hr.batch).jaxpr.jaxpr)
    return hr, compiled, first_s, conv_flops


def measure(num_pose_nets: int, augment: bool, height: int, width: int, repeats: int, min_time: float,
            reference: bool = True, separate: bool = False, kernels: bool = True, peaks=None,
            config: str = CONFIG, variant: str | None = None, compare: str | None = None, name: str | None = None):
    """(Row, note): interleaved medians of the hrjax and torch steps (torch only with ``reference``);
    with ``separate``, all hrjax steps first and then all torch steps. ``kernels=False`` traces the
    hrjax step with ``HRJAX_CPU_KERNELS=0`` (the pure-JAX warps and losses), ``variant`` (a key of
    VARIANTS) with that switch off; ``compare`` (a key of VARIANTS) times the step against its
    variant with that switch off instead of torch. ``peaks`` = (matmul GFLOP/s, copy GB/s) of this
    machine adds the step's fractions of them."""
    hr, compiled, first_s, conv_flops = build_step(num_pose_nets, augment, height, width, config,
                                                   _switches(kernels, variant))
    flops, nbytes = compiled_cost(compiled)
    if compare:
        ref, _, ref_first_s, _ = build_step(num_pose_nets, augment, height, width, config,
                                            _switches(kernels, compare))
        ref.num_params = hr.num_params
    else:
        ref = (TorchStep(num_pose_nets, height, width)
               if (torch is not None and reference and not augment and config == CONFIG) else None)
    load_before = load_average()
    cpu_before = os.times()

    def timed():
        if separate:  # one block per framework
            return [interleaved([fn], warmup=1, repeats=repeats, min_time_s=min_time)[0].median_ms
                    for fn in (hr, ref)]
        return [t.median_ms for t in interleaved([hr, ref], warmup=1, repeats=repeats, min_time_s=min_time)]

    (hr_ms, ref_ms), wall = once(timed)
    cpu = os.times()
    busy = (cpu.user - cpu_before.user + cpu.system - cpu_before.system) / wall
    name = (f"train_step/{name}" if name else row_name(num_pose_nets, augment)) + (
        "" if kernels else "/no_kernels") + (f"/{variant}" if variant else "")
    note = (
        f"{name} {height}x{width}: first call {first_s:.1f} s, "
        f"{hr.num_params / 1e6:.2f} M params (torch {ref.num_params / 1e6:.2f} M)" if ref else
        f"{name} {height}x{width}: first call {first_s:.1f} s, {hr.num_params / 1e6:.2f} M params"
    )
    note += f", load {load_before}, process cores busy {busy:.2f} (both steps together)"
    if compare:
        note += f"; reference: the step with /{compare}, first call {ref_first_s:.1f} s"
    extra = {"gflop": flops / 1e9, "gbytes": nbytes / 1e9, "conv_gflop_counted": conv_flops / 1e9,
             "kernels": kernels}
    if peaks is not None and hr_ms > 0:
        peak_gflops, peak_gbs = peaks
        achieved = flops / (hr_ms * 1e6)
        extra.update(achieved_gflops=achieved, fraction_of_matmul=achieved / peak_gflops,
                     compute_floor_ms=flops / (peak_gflops * 1e6), memory_floor_ms=nbytes / (peak_gbs * 1e6))
        note += (f"\n  cost analysis {flops / 1e9:.1f} GFLOP (convolutions counted from the graph: "
                 f"{conv_flops / 1e9:.1f}), {nbytes / 1e9:.2f} GB; {achieved:.0f} GFLOP/s = "
                 f"{achieved / peak_gflops:.0%} of the matmul rate ({peak_gflops:.0f}); floors: compute "
                 f"{extra['compute_floor_ms']:.0f} ms, memory {extra['memory_floor_ms']:.0f} ms")
    if compare and ref_ms > 0:
        # The same work at both speeds: XLA counts a matrix product's FLOPs differently from a
        # convolution's, so both rates use this step's count.
        extra["reference_gflops"] = flops / (ref_ms * 1e6)
    row = Row(name, f"{BATCH}x{height}x{width}", hr_ms, ref_ms,
              reference=(f"/{compare}" if compare else "torch eager") if ref else "", extra=extra)
    return row, note


def parse_rows(specs, shapes) -> list[tuple]:
    """(M, augmentation, H, W, kernels, config, variant, name) per row: the M-rows at each of
    ``shapes``, then the named rows at their own sizes."""
    configs = []
    for spec in specs:
        spec, _, suffix = spec.partition("/")
        kernels = suffix != "no_kernels"
        variant = suffix if suffix in VARIANTS and suffix != "no_kernels" else None
        if spec in NAMED_ROWS:
            config, m, aug, h, w = NAMED_ROWS[spec]
            configs.append((m, aug, h, w, kernels, config, variant, spec))
            continue
        m, _, aug = spec.partition("+")
        for shape in shapes:
            h, w = (int(v) for v in shape.split("x"))
            configs.append((int(m.lstrip("M")), aug == "aug", h, w, kernels, CONFIG, variant, None))
    return configs


def small_scale_summary(rows) -> list[str]:
    """The issue's two small-scale ratios where their rows ran: the demo's GFLOP/s against the
    paper networks' (M = 1) at 128x416, and the paper networks' time at 64x96 against 128x416."""
    by_key = {}
    for row in rows:
        if row.name.startswith("train_step/") and "/no_" not in row.name:
            by_key[row.name.removeprefix("train_step/"), row.shape] = row
    large = by_key.get(("M1@128x416", f"{BATCH}x128x416")) or by_key.get(("M1", f"{BATCH}x128x416"))
    small = by_key.get(("M1@64x96", f"{BATCH}x64x96")) or by_key.get(("M1", f"{BATCH}x64x96"))
    demo = by_key.get(("demo", f"{BATCH}x64x192"))
    lines = []

    def rate(row, key):
        return (row.extra.get(key) or math.nan) if row else math.nan

    if large and demo:
        lines.append(f"small scale: demo {rate(demo, 'achieved_gflops'):.1f} GFLOP/s = "
                     f"{rate(demo, 'achieved_gflops') / rate(large, 'achieved_gflops'):.2f} of M1 at 128x416 "
                     f"({rate(large, 'achieved_gflops'):.1f})")
        if "reference_gflops" in demo.extra and "reference_gflops" in large.extra:
            lines.append(f"  with the compared switch off: {rate(demo, 'reference_gflops'):.1f} against "
                         f"{rate(large, 'reference_gflops'):.1f} = "
                         f"{rate(demo, 'reference_gflops') / rate(large, 'reference_gflops'):.2f}")
    if large and small:
        lines.append(f"small scale: M1 at 64x96 takes {small.hrjax_ms / large.hrjax_ms:.2f}x its 128x416 time "
                     f"({small.hrjax_ms:.0f} / {large.hrjax_ms:.0f} ms)")
        if small.reference_ms > 0 and large.reference_ms > 0 and small.reference.startswith("/"):
            lines.append(f"  with the compared switch off: {small.reference_ms / large.reference_ms:.2f}x "
                         f"({small.reference_ms:.0f} / {large.reference_ms:.0f} ms)")
    return lines


def peak_rss(framework: str, num_pose_nets: int, augment: bool, height: int, width: int) -> dict:
    """Peak resident memory (VmHWM, GiB) of a fresh process that loads only ``framework``, builds
    the step and runs 3 steps (``maxrss_gib``); for JAX also the peak right after compiling and
    XLA's temp/argument sizes (``benchmarks.peak_memory_worker``, run from the repository root)."""
    cmd = [sys.executable, "-m", "benchmarks.peak_memory_worker", framework, str(num_pose_nets),
           str(int(augment)), str(height), str(width)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO_ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", nargs="+", default=["128x416"], help="HxW (add 256x832 for the paper size)")
    parser.add_argument("--rows", nargs="+", default=["M1", "M1/no_kernels", "M2", "M2+aug", "M2+aug/no_kernels",
                                                      "demo", "M1@64x96"],
                        help="M1, M2, M2+aug, ... at each of --shapes, or a name with its own size: "
                        f"{', '.join(NAMED_ROWS)}; a /no_kernels suffix traces that step with HRJAX_CPU_KERNELS=0 "
                        "(the payoff of the C++ kernels), /no_patches with HRJAX_CONV_PATCHES=0")
    parser.add_argument("--compare", choices=sorted(VARIANTS),
                        help="time each row against itself with that switch off (both built here, "
                        "interleaved) instead of against torch")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--min-time", type=float, default=0.0, help="seconds of timed rounds per row")
    parser.add_argument("--quick", action="store_true", help="128x416, M1 only, 3 rounds")
    parser.add_argument("--memory", action="store_true", help="peak RSS per configuration (subprocesses)")
    parser.add_argument("--scaling", action="store_true", help="M1 at 128x416/192x640/256x832, M=1..4 at 128x416")
    parser.add_argument("--torch-threads", type=int, default=0,
                        help="torch.set_num_threads (0: torch's default); for a 1-core comparison that a "
                        "loaded machine disturbs less, run under `taskset -c 0` with --torch-threads 1")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the PyTorch step (e.g. on an accelerator, where it would run on the CPU)")
    parser.add_argument("--separate", action="store_true",
                        help="time each framework in its own block instead of interleaved (the "
                        "alternating frameworks evict each other's caches)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="config overrides for the hrjax step, e.g. augment.filler=diffuse")
    parser.add_argument("--json", metavar="FILE", help="write the rows as a JSON list")
    args = parser.parse_args(argv)
    if args.set:
        os.environ[EXTRA_OVERRIDES_ENV] = json.dumps(args.set)
    if torch is not None and args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    if args.quick:
        args.shapes, args.rows, args.repeats = ["128x416"], ["M1"], 3
    print(machine(), f"| torch {torch.__version__ if torch else 'not installed'}"
          f" ({torch.get_num_threads() if torch else 0} threads) | XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
          + (f" | --set {' '.join(args.set)}" if args.set else ""))
    peaks = (matmul_gflops(), jax_copy_bandwidth_gbs())
    print(f"this machine: {peaks[0]:.0f} GFLOP/s on a 2048x2048 float32 matmul, {peaks[1]:.1f} GB/s "
          "copy bandwidth (jitted, all threads)")
    configs = parse_rows(args.rows, args.shapes)
    rows, notes = [], []
    for m, aug, h, w, kernels, config, variant, name in configs:
        row, note = measure(m, aug, h, w, args.repeats, args.min_time, reference=not args.no_reference,
                            separate=args.separate, kernels=kernels, peaks=peaks, config=config,
                            variant=variant, compare=args.compare, name=name)
        rows.append(row)
        notes.append(note)
        print(format_table([row]), "\n" + note, flush=True)
    notes += small_scale_summary(rows)
    print("\n".join(small_scale_summary(rows)), flush=True)
    if args.memory:
        print("\npeak RSS (GiB, fresh process, 3 steps):")
        for m, aug, h, w, *_ in configs:
            jax_rss = peak_rss("jax", m, aug, h, w)
            jax_gib = jax_rss["maxrss_gib"]
            torch_gib = (peak_rss("torch", m, aug, h, w)["maxrss_gib"]
                         if torch is not None and not aug and not args.no_reference else math.nan)
            print(f"  {row_name(m, aug)} {h}x{w}: hrjax {jax_gib:.2f} (after compile "
                  f"{jax_rss['maxrss_after_compile_gib']:.2f}, XLA temp {jax_rss.get('xla_temp_gib', math.nan):.2f}, "
                  f"args {jax_rss.get('xla_argument_gib', math.nan):.2f})  torch {torch_gib:.2f}  "
                  f"ratio {jax_gib / torch_gib:.2f}", flush=True)
            rows.append(Row(f"memory/{row_name(m, aug)}", f"{BATCH}x{h}x{w}", jax_gib, torch_gib,
                            reference="peak RSS GiB (not ms)"))
    if args.scaling:
        print("\nscaling (ms per step" + ("" if args.no_reference else ", hrjax and torch interleaved") + "):")
        scale_rows = []
        for m, h, w in [(1, 128, 416), (1, 192, 640), (1, 256, 832), (2, 128, 416), (3, 128, 416), (4, 128, 416)]:
            row, note = measure(m, False, h, w, max(3, args.repeats // 2), 0.0, reference=not args.no_reference)
            row.name = f"scaling/{row.name}"
            scale_rows.append((m, h * w, row))
            print("  " + note, flush=True)
        base_pixels = scale_rows[0][1]
        base = scale_rows[0][2]
        print(f"{'M':>2} {'pixels':>8} {'x pixels':>8} {'hrjax ms':>9} {'x':>5} {'torch ms':>9} {'x':>5}")
        for m, pixels, row in scale_rows:
            print(f"{m:2d} {pixels:8d} {pixels / base_pixels:8.2f} {row.hrjax_ms:9.0f} "
                  f"{row.hrjax_ms / base.hrjax_ms:5.2f} {row.reference_ms:9.0f} {row.reference_ms / base.reference_ms:5.2f}")
        rows += [r for _, _, r in scale_rows]
    return report(rows, args.json, notes=notes)


if __name__ == "__main__":
    sys.exit(main())

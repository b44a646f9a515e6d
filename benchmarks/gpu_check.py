"""On a machine with an accelerator: the warp kernels there against the same kernels on the CPU.

For a KITTI-sized batch (``bench_warp.make_inputs``, 4x256x832 by default) the inverse warp's
outputs, the gradients of a fixed linear functional of them (w.r.t. target depth, pose vector and
reference depth) and the forward warp are computed on the default device and on the CPU, and the
largest differences printed, relative to each quantity's scale. Non-zero exit if any exceeds its
tolerance or if no accelerator is present. Rows (``--json``): the accelerator's time for each kernel,
with the CPU's time as the reference, the two timed interleaved (``benchmarks.timing.interleaved``).

    python -m benchmarks.gpu_check [--shape 256x832] [--json FILE]
"""

from __future__ import annotations

import argparse
import functools
import sys

import jax
import numpy as np

import hrjax.kernels
from benchmarks.bench_warp import BATCH, _linear_loss, _warp_batch, make_inputs
from benchmarks.common import Row, report
from benchmarks.timing import interleaved, machine
from hrjax.geometry import forward_warp, pose_vec_to_mat

# Relative tolerances (max |a - b| / max |b|) for float32 kernels that differ only in summation
# order and fused multiply-adds, compared where both devices agree that the pixel projects inside.
# A point landing within rounding of the border, or two depths tying in the z-buffer, can flip a
# pixel: those are counted instead (MAX_FLIPPED, a fraction of the pixels).
TOLERANCE = {"warped": 1e-4, "projected": 1e-4, "sampled": 1e-4,
             "d tgt_depth": 1e-3, "d pose_vec": 1e-3, "d ref_depth": 1e-3}
PER_PIXEL = ("warped", "projected", "sampled", "d tgt_depth", "d ref_depth")
MAX_FLIPPED = 1e-4


def kernels():
    """The jitted kernels; each runs where its (committed) arguments are. With the C++ kernels
    built, the CPU side runs them and the accelerator the pure-JAX warps (platform_dependent)."""
    impl = "cpu_kernels" if hrjax.kernels.available() else None
    fwd = jax.jit(functools.partial(_warp_batch, implementation=impl))
    grad = jax.jit(jax.grad(functools.partial(_linear_loss, implementation=impl), argnums=(0, 1, 2)))
    splat = jax.jit(jax.vmap(functools.partial(forward_warp, implementation=impl)))
    return fwd, grad, splat


def device_calls(x: dict, device) -> dict:
    """{kernel name: zero-argument call} of the kernels on ``x`` placed on ``device``."""
    a = {k: jax.device_put(v, device) for k, v in x.items()}
    fwd, grad, splat = kernels()
    T = jax.jit(jax.vmap(pose_vec_to_mat))(a["pose_vec"])
    return {
        "inverse_warp/forward": lambda: fwd(a["image"], a["tgt_depth"], a["pose_vec"], a["K"], a["ref_depth"]),
        "inverse_warp/forward+backward": lambda: grad(a["tgt_depth"], a["pose_vec"], a["ref_depth"], a["image"],
                                                      a["K"], a["cot_image"], a["cot_proj"], a["cot_sampled"]),
        "forward_warp": lambda: splat(a["image"], a["tgt_depth"], T, a["K"]),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="256x832", help="HxW")
    parser.add_argument("--json", metavar="FILE")
    parser.add_argument("--allow-cpu", action="store_true", help="compare the CPU with itself (smoke test)")
    args = parser.parse_args(argv)
    print(machine())
    accelerator = jax.devices()[0]
    cpu = jax.devices("cpu")[0]
    print(f"accelerator: {accelerator.device_kind} ({accelerator.platform}); reference: CPU")
    if accelerator.platform == "cpu" and not args.allow_cpu:
        print("no accelerator found: nothing to check")
        return 2
    H, W = (int(v) for v in args.shape.split("x"))
    x = make_inputs(BATCH, H, W)
    results, calls_on = {}, {}
    for where, device in (("accelerator", accelerator), ("cpu", cpu)):
        calls = calls_on[where] = device_calls(x, device)
        out = {name: jax.tree.map(np.asarray, call()) for name, call in calls.items()}
        warped, valid, projected, sampled = out["inverse_warp/forward"]
        d_tgt, d_pose, d_ref = out["inverse_warp/forward+backward"]
        results[where] = {"warped": warped, "valid": valid.astype(np.float32), "projected": projected,
                          "sampled": sampled, "d tgt_depth": d_tgt, "d pose_vec": d_pose, "d ref_depth": d_ref,
                          "splat": out["forward_warp"]}
    times = {"accelerator": {}, "cpu": {}}
    for name in calls_on["accelerator"]:
        acc, ref = interleaved([calls_on["accelerator"][name], calls_on["cpu"][name]], warmup=3, repeats=20)
        times["accelerator"][name], times["cpu"][name] = acc.median_ms, ref.median_ms
    failures = 0
    valid_acc, valid_ref = results["accelerator"]["valid"], results["cpu"]["valid"]
    agree = valid_acc == valid_ref
    flipped = float(np.mean(~agree))
    failures += flipped > MAX_FLIPPED
    print(f"  valid mask: pixels that differ {flipped:.2e} (tolerance {MAX_FLIPPED:.0e}) "
          f"{'ok' if flipped <= MAX_FLIPPED else 'FAIL'}")
    for name, tol in TOLERANCE.items():
        acc, ref = results["accelerator"][name], results["cpu"][name]
        if name in PER_PIXEL:
            mask = agree.reshape(agree.shape + (1,) * (acc.ndim - agree.ndim))
            acc, ref = np.where(mask, acc, 0.0), np.where(mask, ref, 0.0)
        rel = float(np.max(np.abs(acc - ref)) / max(float(np.max(np.abs(ref))), 1e-30))
        ok = rel <= tol
        failures += not ok
        print(f"  {name:14s} max relative difference {rel:.2e} (tolerance {tol:.0e}) {'ok' if ok else 'FAIL'}")
    splat_acc, splat_ref = results["accelerator"]["splat"], results["cpu"]["splat"]
    mismatch = float(np.mean(~np.isclose(splat_acc[1], splat_ref[1], rtol=1e-5, atol=0)))
    ok = mismatch <= MAX_FLIPPED
    failures += not ok
    print(f"  forward_warp depth: pixels that differ {mismatch:.2e} (tolerance {MAX_FLIPPED:.0e}) "
          f"{'ok' if ok else 'FAIL'}")
    rows = [Row(f"gpu/{name}", f"{BATCH}x{H}x{W}", times["accelerator"][name], times["cpu"][name],
                reference="same kernel on the CPU") for name in times["accelerator"]]
    report(rows, args.json)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

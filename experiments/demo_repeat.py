"""``hrjax demo`` as a user runs it, several times: with the paper's augmentation and without it
(the demo's default since the augmentation study, docs/results.md section 4), one run per seed,
and the spread over seeds.

    python -m experiments.demo_repeat [--seeds 0 1 2] [--minutes 10] [--variants V ...] [--out DIR]

Each run is the real command (``hrjax demo --workdir OUT/runs/<variant>/seed<S> --minutes M
--set train.seed=S`` and the variant's overrides); a run whose report.json exists is skipped,
so an interrupted study resumes. ``OUT/summary.json`` holds every run's report (depth and pose
of the untrained, trained and baseline models, the held-out evaluations during training, the
steps trained), ``OUT/summary.md`` the table.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

# Every variant names augment.enabled, so that each means the same whatever the demo's default.
VARIANTS = {
    "augmentation_on": ["augment.enabled=true"],
    "augmentation_off": ["augment.enabled=false"],
    # further variants, run with --variants (not part of the default comparison)
    "augmentation_half": ["augment.enabled=true", "augment.probability=0.5"],  # the official --aug-prob 0.5
    "augmentation_bn_no_update": ["augment.enabled=true", "augment.posenet_batchnorm=batch_no_update"],
    # candidates for the demo's configuration by accuracy per wall-clock minute (issue 30), each
    # without augmentation (the study's control) and changing one thing of cpu_tiny
    "off_cosine": ["augment.enabled=false", "optim.schedule=cosine"],
    "off_width_0.125": ["augment.enabled=false", "model.width=0.125"],
    "off_32x96": ["augment.enabled=false", "data.height=32", "data.width=96"],
    "off_96x288": ["augment.enabled=false", "data.height=96", "data.width=288"],
}
DEFAULT_VARIANTS = ("augmentation_on", "augmentation_off")
KEYS = ("abs_rel", "a1", "rpe_trans", "rpe_rot", "snippet_ate")


def run_demo(out: Path, variant: str, seed: int, minutes: float) -> dict:
    workdir = out / "runs" / variant / f"seed{seed}"
    report = workdir / "report.json"
    if not report.exists():
        cmd = [sys.executable, "-m", "hrjax", "demo", "--workdir", str(workdir), "--minutes", str(minutes),
               "--no-progress", "--set", f"train.seed={seed}", *VARIANTS[variant]]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    return json.loads(report.read_text())


def _mean_std(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return math.nan, math.nan
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def summarize(runs: dict) -> str:
    lines = ["| demo | seeds | steps | " + " | ".join(KEYS) + " | lowest held-out abs_rel (step) |",
             "|---" * (len(KEYS) + 4) + "|"]
    baseline = None
    for variant, reports in runs.items():
        if not reports:
            continue
        cells = []
        for key in KEYS:
            source = "depth" if key in ("abs_rel", "a1") else "pose"
            mean, std = _mean_std([r[source]["trained"].get(key) for r in reports])
            cells.append(f"{mean:.4f} +- {std:.4f}" if not math.isnan(std) else f"{mean:.4f}")
        steps = "/".join(str(r["run"]["steps"]) for r in reports)
        # "lowest" (the report's key since 2026-12-21; "best" before): on the test drive, a diagnostic
        lowest = [r.get("lowest", r.get("best")) for r in reports]
        low = ", ".join(f"{r['eval/abs_rel']:.3f} ({r['step']})" for r in lowest if r)
        lines.append(f"| {variant} | {len(reports)} | {steps} | " + " | ".join(cells) + f" | {low} |")
        baseline = reports[0]
    if baseline is not None:
        cells = [f"{baseline['depth']['baseline'][k]:.4f}" if k in ("abs_rel", "a1")
                 else f"{baseline['pose']['baseline'][k]:.4f}" for k in KEYS]
        lines.append("| constant depth / zero motion | - | - | " + " | ".join(cells) + " | - |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(DEFAULT_VARIANTS))
    parser.add_argument("--out", default="docs/results/demo")
    args = parser.parse_args(argv)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    runs = {variant: [] for variant in args.variants}
    for seed in args.seeds:
        for variant in args.variants:
            runs[variant].append(run_demo(out, variant, seed, args.minutes))
            (out / "summary.json").write_text(json.dumps(runs, indent=1) + "\n")
            (out / "summary.md").write_text(
                f"# `hrjax demo --minutes {args.minutes:g}`, seeds {args.seeds}\n\n" + summarize(runs))
    print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
